"""Streamed HDF5 writing: :class:`TraceWriter` appends the rows of a run in chunks to
``traces.h5.partial`` (memory stays bounded whatever the duration), checks free space before
every write, and renames the closed, complete file to ``traces.h5`` (:meth:`TraceWriter.commit`).
"""

from __future__ import annotations

import contextlib
import errno as errno_mod
import gc
import os
import re
import sys
from pathlib import Path

import h5py
import numpy as np

from mmctl.core.controller import ControllerStep
from mmctl.errors import StorageError, quiet_h5py_unraisable
from mmctl.trace.schema import (
    DEFAULT_PLANT,
    FINE_FIELDS,
    FINE_SIGNALS,
    MPC_GROUP_ATTRS,
    OPTIONAL_SIGNALS,
    STR,
    column,
    fine_dtype,
    mpc_schema,
    plant_signals,
    root_attrs,
    step_fields,
    variable_attrs,
)

MPC_CHUNK = 256  # rows per chunk (and per append) of the mpc datasets
# free space the writer keeps for closing the trace (its status) and writing summary.json: a
# write that would leave less is refused before HDF5 sees it (an HDF5 write that fails for
# lack of space leaves the library unable to close the file, and the process crashes at exit)
SPACE_MARGIN = 256 * 1024
# every dataset carries an HDF5 Fletcher32 checksum per chunk: bytes altered or damaged on
# disk make its read fail (a TraceError on read, a damaged run for --resume); the values are
# the same, only the chunks' storage grows by 4 bytes each. HDF5 filters no variable-length
# data: the text columns of mpc (status, rung, qp_status) have none
CHECKSUM = {"fletcher32": True}
UNCLEAN: list[Path] = []  # traces whose HDF5 file could not be closed after a write error


def _os_reason(exc: BaseException) -> tuple[str, int | None]:
    """A short reason and the errno of an exception of h5py or the OS."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if not isinstance(code, int):
        m = re.search(r"errno = (\d+)", text)
        code = int(m.group(1)) if m else None
    if isinstance(code, int) and code in errno_mod.errorcode:
        return f"{os.strerror(code)} ({errno_mod.errorcode[code]})", code
    return " ".join(text.split())[:200] or type(exc).__name__, code


class TraceWriter:
    """Implements the simulator's Recorder protocol on an HDF5 file.

    Rows are buffered and appended in chunks of ``chunk`` rows, so memory stays bounded
    whatever the duration.

    Parameters
    ----------
    path
        The final name of the trace (``traces.h5``); rows go to ``<path>.partial``.
    n, m, N, Np
        States, inputs, models and horizon: the sizes of the dimension scales.
    config_yaml
        The resolved configuration (root attribute ``config``).
    attrs
        Further root attributes (``state_unit``/``input_unit`` set the units of the datasets:
        see :func:`~mmctl.trace.schema.plant_units`).
    chunk
        Rows per chunk of the fine-step datasets.
    plant
        The attributes of the group ``plant`` (None: no plant group), whose datasets are the
        signals of ``plant_kind`` (:data:`~mmctl.trace.schema.PLANTS`).
    signals
        The optional root signals (:data:`~mmctl.trace.schema.OPTIONAL_SIGNALS`, e.g.
        ``("d",)``) to record as well.
    plant_kind
        The simulated plant's name, the key of its signals in
        :data:`~mmctl.trace.schema.PLANTS`.

    Raises
    ------
    KeyError
        An unknown optional signal or plant.
    StorageError
        When the file cannot be created (no space, permissions).
    """

    def __init__(self, path: str | Path, *, n: int, m: int, N: int, Np: int, config_yaml: str,
                 attrs: dict | None = None, chunk: int = 8192, plant: dict | None = None,
                 signals: tuple[str, ...] = (), plant_kind: str = DEFAULT_PLANT) -> None:
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        root = root_attrs(config_yaml, attrs)
        unknown = [k for k in signals if k not in OPTIONAL_SIGNALS]
        if unknown:
            raise KeyError(f"no optional signal {unknown[0]!r} (known: {list(OPTIONAL_SIGNALS)})")
        self._signals = tuple(signals)
        kind = plant_kind if plant is not None else None
        self._plant_signals = plant_signals(kind)
        vattrs = variable_attrs(root, Np=Np, m=m, plant=kind, signals=self._signals)
        self._failed: StorageError | None = None
        self._f = None
        self._ensure_space(0)
        try:
            # "w-": created exclusively (O_CREAT | O_EXCL): a file or a symbolic link planted
            # under this name is an error, never written through (the final name is reached by
            # a rename, which replaces a link there instead of following it)
            self._f = h5py.File(self.partial, "w-")
            self._create(root, vattrs, n=n, m=m, N=N, Np=Np, chunk=chunk, plant=plant)
        except Exception as exc:
            in_way = self._f is None and (self.partial.is_symlink() or self.partial.exists())
            err = self._fail(exc, "create", "; a file or symbolic link is in the way there (mmctl "
                             "never writes through one): remove it" if in_way else "")
            self._abandon()
            raise err from None

    def _create(self, root: dict, vattrs: dict, *, n: int, m: int, N: int, Np: int, chunk: int,
                plant: dict | None) -> None:
        f = self._f
        for k, v in root.items():
            f.attrs[k] = v
        self._chunk = chunk
        sizes = {"state": n, "input": m, "model": N, "horizon_input": m * Np}
        scales = {}
        for name, size in sizes.items():  # index coordinates (1-based but horizon_input)
            base = 0 if name == "horizon_input" else 1
            ds = f.create_dataset(name, data=np.arange(base, base + size, dtype=np.int32),
                                  **CHECKSUM)
            ds.make_scale(name)
            ds.attrs.update(vattrs[name])
            scales[name] = ds

        def create(where: h5py.Group, path: str, name: str, dims: tuple[str, ...], dtype,
                   rows: int) -> h5py.Dataset:
            shape = tuple(sizes[d] for d in dims[1:])
            ds = where.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape),
                                      dtype=dtype, chunks=(rows, *shape),
                                      **({} if dtype is STR else CHECKSUM))
            ds.attrs.update(vattrs[path])
            if name == "t":
                ds.make_scale("t")
            else:
                ds.dims[0].attach_scale(where["t"] if "t" in where else f["t"])
            for i, d in enumerate(dims[1:], start=1):
                ds.dims[i].attach_scale(scales[d])
            return ds

        for name, (dims, _, _) in FINE_SIGNALS.items():
            create(f, name, name, dims, fine_dtype(name), chunk)
        for name in self._signals:
            create(f, name, name, OPTIONAL_SIGNALS[name][0], fine_dtype(name), chunk)
        self._fields = {k: k for k in (*FINE_FIELDS, *self._signals)}
        if plant is not None:  # the plant's own signals (the nonlinear tanks' levels, flows)
            gp = f.create_group("plant")
            for k, v in plant.items():
                gp.attrs[k] = v
            for name, (dims, _, _) in self._plant_signals.items():
                create(gp, f"plant/{name}", name, dims, fine_dtype(name), chunk)
                self._fields[name] = f"plant/{name}"
        g = f.create_group("mpc")
        for k in MPC_GROUP_ATTRS:
            if k in root:
                g.attrs[k] = root[k]
        schema = mpc_schema()
        for name, (dims, dtype, _, _) in schema.items():
            create(g, f"mpc/{name}", name, dims, dtype, MPC_CHUNK)
        self._steps = tuple(f.name for f in step_fields())
        self._dtypes = {k: v[1] for k, v in schema.items()}
        self._fine: dict[str, list[np.ndarray]] = {k: [] for k in self._fields}
        self._fine_rows = 0
        self._mpc: dict[str, list] = {k: [] for k in schema}

    # Recorder protocol ------------------------------------------------------------------
    def fine(self, block: dict[str, np.ndarray]) -> None:
        """Buffer recorded fine steps (the Recorder protocol); written every ``chunk`` rows."""
        for k in self._fields:
            self._fine[k].append(np.asarray(block[k]))
        self._fine_rows += len(block["t"])
        if self._fine_rows >= self._chunk:
            self._flush_fine()

    def sample(self, t: float, x: np.ndarray, step: ControllerStep) -> None:
        """Buffer one controller sample (the Recorder protocol); written every MPC_CHUNK."""
        mpc = self._mpc
        mpc["t"].append(t)
        mpc["x"].append(x)
        for k in self._steps:
            mpc[k].append(getattr(step, k))
        if len(mpc["t"]) >= MPC_CHUNK:
            self._flush_mpc()

    # ------------------------------------------------------------------------------------
    def _append(self, ds: h5py.Dataset, data: np.ndarray) -> None:
        start = ds.shape[0]
        ds.resize(start + len(data), axis=0)
        ds[start:] = data

    # errors: every HDF5 write is checked for space first and guarded --------------------
    def _ensure_space(self, nbytes: int) -> None:
        """Refuse (ENOSPC) a write of ``nbytes`` that would leave less than SPACE_MARGIN free."""
        try:
            st = os.statvfs(self.partial.parent)
        except (OSError, AttributeError):  # no statvfs: rely on the guard
            return
        free = st.f_bavail * st.f_frsize
        if free < nbytes + SPACE_MARGIN:
            raise self._fail(OSError(errno_mod.ENOSPC, os.strerror(errno_mod.ENOSPC)), "write",
                             f"; {free / 1e6:.2f} MB free, {(nbytes + SPACE_MARGIN) / 1e6:.2f} "
                             "MB needed")

    def _fail(self, exc: BaseException, what: str, note: str = "") -> StorageError:
        """Record the first write error and return it as a one-line StorageError."""
        if self._failed is None:
            quiet_h5py_unraisable()
            reason, code = _os_reason(exc)
            self._failed = StorageError(f"cannot {what} the trace {self.partial}: {reason}{note}",
                                        code)
            self._failed.reason = reason
        return self._failed

    def _abandon(self) -> None:
        """Close the HDF5 file after an error, whatever state it is in."""
        f, self._f = self._f, None
        if f is None:
            return
        # h5py prints a traceback for every object it cannot release after a write error:
        # the error is reported once by the caller, so stderr is muted while they go
        saved = None
        with contextlib.suppress(OSError, ValueError, AttributeError):
            sys.stderr.flush()
            saved = os.dup(2)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
        try:
            f.close()
        except Exception:
            UNCLEAN.append(self.partial)
        finally:
            del f
            self._fine = {k: [] for k in getattr(self, "_fine", {})}
            gc.collect()
            if saved is not None:
                with contextlib.suppress(OSError, ValueError):
                    sys.stderr.flush()
                    os.dup2(saved, 2)
                    os.close(saved)

    def _flush_fine(self) -> None:
        if not self._fine_rows:
            return
        blocks = {k: np.concatenate(self._fine[k]) for k in self._fields}
        self._ensure_space(_append_bytes(self._f, self._fields, blocks, self._chunk))
        try:
            for k, where in self._fields.items():
                self._append(self._f[where], blocks[k])
            self._f.flush()  # what is on disk stays readable if the process is killed
        except Exception as exc:
            raise self._fail(exc, "write") from None
        self._fine = {k: [] for k in self._fields}
        self._fine_rows = 0

    def _flush_mpc(self) -> None:
        if not self._mpc["t"]:
            return
        g = self._f["mpc"]
        cols = {k: column(rows, self._dtypes[k], file=True) for k, rows in self._mpc.items()}
        self._ensure_space(_append_bytes(g, {k: k for k in cols}, cols, MPC_CHUNK))
        try:
            for k, col in cols.items():
                self._append(g[k], col)
            self._f.flush()
        except Exception as exc:
            raise self._fail(exc, "write") from None
        self._mpc = {k: [] for k in self._mpc}

    @property
    def failed(self) -> StorageError | None:
        """The write error that stopped this trace, if any."""
        return self._failed

    def close(self, complete: bool, status: str = "complete", rename: bool = True) -> Path:
        """Flush, mark and close the trace.

        After a write error (the disk is full, an I/O error) the rows not yet written are
        dropped, the trace is marked ``complete = False`` and ``status = "failed: <why>"`` and
        closed, and the error is raised. Closing again does nothing.

        Parameters
        ----------
        complete
            Whether the run has ended (root attribute ``complete``).
        status
            The root attribute ``status`` (``complete``, ``diverged``, ``interrupted: ...``).
        rename
            Rename a complete trace to its final name now; with False it stays ``.partial``
            until :meth:`commit`.

        Returns
        -------
        Path
            Where the trace is: ``traces.h5`` once committed, else ``traces.h5.partial``.

        Raises
        ------
        StorageError
            The write error that stopped the trace, if any.
        """
        if self._f is None:
            return self.partial
        if self._failed is None:
            try:
                self._flush_fine()
                self._flush_mpc()
            except StorageError:
                pass
        if self._failed is not None:
            complete = False
            if not status.startswith("failed"):
                status = f"failed: {self._failed.reason}"
        try:
            self._f.attrs["complete"] = bool(complete)
            self._f.attrs["status"] = status
            self._f.flush()
            self._f.close()
            self._f = None
        except Exception as exc:
            err = self._fail(exc, "close")
            self._abandon()
            raise err from None
        if self._failed is not None:
            raise self._failed
        if complete and rename:
            return self.commit()
        return self.partial

    def commit(self) -> Path:
        """Rename the closed, complete ``traces.h5.partial`` to ``traces.h5`` (atomic).

        Returns
        -------
        Path
            The final name of the trace.
        """
        os.replace(self.partial, self.path)
        return self.path


def _append_bytes(where, fields: dict, blocks: dict, rows_per_chunk: int) -> int:
    """The bytes that appending ``blocks`` allocates: the new whole chunks of each dataset
    (a partly filled chunk is already allocated), variable-length strings counted generously."""
    total = 0
    for k, path in fields.items():
        data = blocks[k]
        start = where[path].shape[0]
        new_chunks = -(-(start + len(data)) // rows_per_chunk) - -(-start // rows_per_chunk)
        row = data[:1].nbytes if len(data) else 0
        if data.dtype.kind == "O":  # strings: the heap grows with every row
            total += 64 * data.size
        total += new_chunks * rows_per_chunk * row
    return total
