"""HDF5 traces: streamed in chunks to ``traces.h5.partial``, renamed to ``traces.h5`` when done.

Layout (a contract other tools rely on; every dataset, unit and attribute is listed in
docs/trace-format.md):

* root datasets ``t, x, u, u0, u1, s, phi, alpha`` - the recorded fine steps; ``d`` (the
  unmatched disturbance) only with ``disturbance.unmatched`` (:data:`OPTIONAL_SIGNALS`);
* group ``mpc`` - one row per sample: ``t, x`` and one dataset per field of
  :class:`~mmctl.core.controller.ControllerStep` (``u0, U, mu, J, J_models, V, gap, ...``);
  attributes ``u0_lower, u0_upper``;
* root attributes ``format_version`` (2; a trace without it is version 1), ``config``
  (resolved YAML), ``mmctl_version``, ``complete`` (true only once the run finished),
  ``status``, ``state_unit``, ``input_unit``, plus ``x_lower, x_upper`` (per-model boxes),
  ``u_lower, u_upper``, ``u0_lower, u0_upper``, ``seed`` ...;
* group ``plant``, only with the nonlinear four-tank plant - rows aligned with ``t``:
  ``h`` levels (m), ``q`` saturated pump flows and ``q_out`` tank outflows (input unit,
  attribute ``flow_unit``); attributes ``h_ref, q_ref, q_max``.

Format 2 adds: ``units`` and ``description`` on every dataset, HDF5 dimension scales (``t`` is
the coordinate of the root signals and ``mpc/t`` of the mpc ones; index coordinates ``state``,
``input``, ``model`` (1-based) and ``horizon_input`` at the root), so that
``xarray.open_dataset(path, engine="h5netcdf"[, group="mpc"])`` reads it with coordinates.

:class:`Trace` is the one in-memory form of a trace, read from a file (:func:`open_trace`)
or built from an in-memory run (:meth:`Trace.from_memory`); the figures draw from it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from mmctl._version import __version__
from mmctl.core.controller import ControllerStep
from mmctl.errors import MissingExtra, StorageError

if TYPE_CHECKING:  # pragma: no cover
    import pandas
    import xarray

FORMAT_VERSION = 2
FINE_FIELDS = ("t", "x", "u", "u0", "u1", "s", "phi", "alpha")
OPTIONAL_FIELDS = ("d",)  # root signals of some runs only (see OPTIONAL_SIGNALS)
PLANT_FIELDS = ("h", "q", "q_out")
STR = h5py.string_dtype("utf-8")
STATE_UNIT = "state unit"  # what a plant without declared units gets
INPUT_UNIT = "input unit"
MPC_CHUNK = 256
READ_ROWS = 1 << 16  # rows per block of Trace.chunks: a few MB per signal, whatever the trace

# Units are templates: {x} is the state unit, {u} the input unit of the run ("1": a number
# without unit, "": a text label). Dims name the HDF5 dimension scales.
#                name: (dims, units, description)
FINE_SIGNALS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "t": (("t",), "s", "time of the recorded fine step (one in simulation.record_every)"),
    "x": (("t", "state"), "{x}", "state x(t): deviation from the operating point"),
    "u": (("t", "input"), "{u}", "applied input u = u0 + u1"),
    "u0": (("t", "input"), "{u}", "MPC input u0 (the first move, held over each sample)"),
    "u1": (("t", "input"), "{u}", "ISM input u1 = -beta(x) s/||s|| (6)"),
    "s": (("t", "input"), "({u}) s", "sliding variable s = B+(x - x0) - int u0 dt (5)"),
    "phi": (("t", "input"), "{u}", "matched disturbance phi(t, x) as applied (expression plus "
            "noise, clipped to gamma ||x|| + delta with disturbance.noise.clip_to_delta)"),
    "alpha": (("t",), "1", "active model alpha(t), 1-based (1..N): model alpha is row "
              "alpha - 1 of the per-model arrays (x_lower, mu, J_models, ...)"),
}
# root signals written only by the runs that have them (a reader must not expect them)
OPTIONAL_SIGNALS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "d": (("t", "state"), "{x}/s", "unmatched disturbance d(t, x) as applied: x' = A x + "
          "B (u + phi) + d (disturbance.unmatched)"),
}
PLANT_SIGNALS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "h": (("t", "state"), "m", "tank levels h (absolute, >= 0) of the nonlinear plant"),
    "q": (("t", "input"), "{u}", "pump flows q, saturated to [0, q_max] (absolute)"),
    "q_out": (("t", "state"), "{u}", "tank outflows a_i sqrt(2 g h_i) (absolute)"),
}
# the mpc group: t, x and one dataset per ControllerStep field (a test checks the table)
MPC_SIGNALS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "t": (("t",), "s", "sample time t_k"),
    "x": (("t", "state"), "{x}", "state x(t_k) the controller saw"),
    "u0": (("t", "input"), "{u}", "first move u0 applied over [t_k, t_k + Ts), (29)"),
    "U": (("t", "horizon_input"), "{u}", "planned input sequence, Np*m entries "
          "[u_0; u_1; ...; u_{Np-1}], each u_k of m entries: U[k*m + j] = u_{k,j+1}"),
    "mu": (("t", "model"), "1", "optimal model weights mu° of (27) (on the simplex)"),
    "J": (("t",), "1", "cost (24) of the applied plan with the mu° weights: sum mu_a J_a"),
    "J_models": (("t", "model"), "1", "cost J_alpha(U) of each model for the applied plan"),
    "V": (("t",), "1", "value V(mu°) of the dual problem (27)"),
    "gap": (("t",), "1", "duality gap certificate of mu° (relative)"),
    "mu_iterations": (("t",), "1", "iterations of the mu° solver"),
    "mu_converged": (("t",), "1", "1 if mu° met its certificate within its cap, else 0"),
    "status": (("t",), "", "sample status: solved, softened, retried, fallback or failed"),
    "slack": (("t",), "{x}", "largest state-constraint slack"),
    "iterations": (("t",), "1", "QP iterations"),
    "rung": (("t",), "", "rung of the fallback ladder that gave the move: '' (none), "
             "retry, shifted_plan or hold"),
    "qp_status": (("t",), "", "the QP solver's status, or unconstrained (no solver call)"),
    "solve_time": (("t",), "s", "wall time of the whole controller step"),
    "mu_time": (("t",), "s", "wall time of mu° (27)"),
    "qp_time": (("t",), "s", "wall time of the QP"),
}
COORDS: dict[str, tuple[str, str]] = {  # index coordinates at the root: (units, description)
    "state": ("1", "state component i of x_i, 1-based"),
    "input": ("1", "input component j of u_j, 1-based"),
    "model": ("1", "model index alpha, 1-based (as in the alpha dataset)"),
    "horizon_input": ("1", "flat index k*m + j (0-based) of mpc/U: stage k = 0..Np-1, "
                      "input j = 0..m-1"),
}
_TYPES = {"float": np.float64, "int": np.int32, "bool": np.int8, "str": STR,
          "np.ndarray": np.float64}


def step_fields() -> tuple[dataclasses.Field, ...]:
    """The fields of :class:`ControllerStep`, each a dataset of the mpc group."""
    return dataclasses.fields(ControllerStep)


def _type_name(f: dataclasses.Field) -> str:
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


def mpc_schema() -> dict[str, tuple[tuple[str, ...], object, str, str]]:
    """name -> (dims, dtype, units template, description) of every mpc dataset, derived from
    the fields of :class:`ControllerStep` (plus ``t`` and ``x``)."""
    out = {"t": (*MPC_SIGNALS["t"][:1], np.float64, *MPC_SIGNALS["t"][1:]),
           "x": (*MPC_SIGNALS["x"][:1], np.float64, *MPC_SIGNALS["x"][1:])}
    for f in step_fields():
        if f.name not in MPC_SIGNALS:
            raise KeyError(f"ControllerStep.{f.name} has no entry in mmctl.trace.MPC_SIGNALS "
                           "(its dims, units and description)")
        dims, units, desc = MPC_SIGNALS[f.name]
        out[f.name] = (dims, _TYPES.get(_type_name(f), np.float64), units, desc)
    return out


def _bool_fields() -> set[str]:
    return {f.name for f in step_fields() if _type_name(f) == "bool"}


def plant_units(plant: object) -> dict[str, str]:
    """``state_unit`` and ``input_unit`` of a plant config (a :class:`PlantCfg` or its mapping):
    the four-tank one is in m and ``flow_unit``; a linear plant declares none."""
    get = plant.get if isinstance(plant, dict) else lambda k, d=None: getattr(plant, k, d)
    if get("kind") == "four_tank":
        return {"state_unit": "m", "input_unit": str(get("flow_unit", "m3/h") or "m3/h")}
    return {"state_unit": STATE_UNIT, "input_unit": INPUT_UNIT}


def config_attrs(cfg) -> dict:
    """The root attributes a run of ``cfg`` (a :class:`mmctl.config.Config`) writes besides
    ``config``/``provenance``: its boxes, seed, controller kind and units."""
    return {"x_lower": cfg.x_lower, "x_upper": cfg.x_upper, "u_lower": cfg.u_lower,
            "u_upper": cfg.u_upper, "u0_lower": cfg.u0_lower, "u0_upper": cfg.u0_upper,
            "seed": -1 if cfg.cfg.seed is None else cfg.cfg.seed,
            "controller_kind": cfg.cfg.controller.kind, **plant_units(cfg.cfg.plant)}


def config_signals(cfg) -> tuple[str, ...]:
    """The optional root signals (:data:`OPTIONAL_SIGNALS`) a run of ``cfg`` records."""
    return ("d",) if getattr(cfg, "unmatched", None) else ()


def config_plant_attrs(cfg) -> dict | None:
    """The ``plant`` group's attributes of a run of ``cfg`` (None: a linear plant)."""
    if cfg.tank is None:
        return None
    return {"h_ref": cfg.tank.h_ref, "q_ref": cfg.tank.q_ref, "q_max": cfg.tank.q_max,
            "flow_unit": cfg.cfg.plant.flow_unit, "h_unit": "m"}


def _units_from_config(config_yaml: str) -> dict[str, str]:
    import yaml

    try:
        cfg = yaml.safe_load(config_yaml or "") or {}
        return plant_units(cfg.get("plant") or {})
    except (yaml.YAMLError, AttributeError):
        return {"state_unit": STATE_UNIT, "input_unit": INPUT_UNIT}


def _fmt(units: str, state_unit: str, input_unit: str) -> str:
    return units.format(x=state_unit, u=input_unit)


def variable_attrs(attrs: dict, *, Np: int | None = None, m: int | None = None,
                   plant: bool = False, signals: tuple[str, ...] = ()) -> dict[str, dict]:
    """Path -> {units, description, ...} of every dataset of a trace with root ``attrs``
    (``signals``: the optional root signals it has)."""
    xu = attrs.get("state_unit") or STATE_UNIT
    uu = attrs.get("input_unit") or INPUT_UNIT
    out: dict[str, dict] = {}
    for name, (_, units, desc) in FINE_SIGNALS.items():
        out[name] = {"units": _fmt(units, xu, uu), "description": desc}
    for name in signals:
        _, units, desc = OPTIONAL_SIGNALS[name]
        out[name] = {"units": _fmt(units, xu, uu), "description": desc}
    for name, (units, desc) in COORDS.items():
        out[name] = {"units": units, "description": desc}
    if plant:
        for name, (_, units, desc) in PLANT_SIGNALS.items():
            out[f"plant/{name}"] = {"units": _fmt(units, xu, uu), "description": desc}
    for name, (_, _, units, desc) in mpc_schema().items():
        out[f"mpc/{name}"] = {"units": _fmt(units, xu, uu), "description": desc}
    if Np is not None and m is not None:
        out["mpc/U"].update(layout="[u_0; u_1; ...; u_{Np-1}], u_k of m entries: "
                            "U[k*m + j] = u_{k,j+1}", Np=int(Np), m=int(m))
    return out


def _root_attrs(config_yaml: str, attrs: dict | None) -> dict:
    out = {"format_version": FORMAT_VERSION, "config": config_yaml,
           "mmctl_version": __version__, "complete": False, "status": "running"}
    out.update(plant_units({}))
    out.update(attrs or {})
    return out


MPC_GROUP_ATTRS = ("u0_lower", "u0_upper")  # root attributes repeated on the mpc group
# free space the writer keeps for closing the trace (its status) and writing summary.json: a
# write that would leave less is refused before HDF5 sees it (an HDF5 write that fails for
# lack of space leaves the library unable to close the file, and the process crashes at exit)
SPACE_MARGIN = 256 * 1024
UNCLEAN: list[Path] = []  # traces whose HDF5 file could not be closed after a write error


def _quiet_h5py_dealloc() -> None:
    """After a write error h5py reports every object it fails to release ("Exception ignored
    in ObjectID.__dealloc__", hundreds of lines): drop those, the error is reported once."""
    import sys

    previous = sys.unraisablehook
    if getattr(previous, "_mmctl", False):
        return

    def hook(unraisable) -> None:
        if "h5py" in repr(getattr(unraisable, "object", "")) or \
                "h5py" in str(getattr(unraisable, "err_msg", "") or ""):
            return
        previous(unraisable)

    hook._mmctl = True
    sys.unraisablehook = hook


def _os_reason(exc: BaseException) -> tuple[str, int | None]:
    """A short reason and the errno of an exception of h5py or the OS."""
    import errno as errno_mod
    import re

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
    whatever the duration. ``attrs`` become root attributes (``state_unit``/``input_unit``
    set the units of the datasets: see :func:`plant_units`). ``signals``: the optional root
    signals (:data:`OPTIONAL_SIGNALS`, e.g. ``("d",)``) to record as well.
    """

    def __init__(self, path: str | Path, *, n: int, m: int, N: int, Np: int, config_yaml: str,
                 attrs: dict | None = None, chunk: int = 8192, plant: dict | None = None,
                 signals: tuple[str, ...] = ()) -> None:
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        root = _root_attrs(config_yaml, attrs)
        unknown = [k for k in signals if k not in OPTIONAL_SIGNALS]
        if unknown:
            raise KeyError(f"no optional signal {unknown[0]!r} (known: {list(OPTIONAL_SIGNALS)})")
        self._signals = tuple(signals)
        vattrs = variable_attrs(root, Np=Np, m=m, plant=plant is not None, signals=self._signals)
        self._failed: StorageError | None = None
        self._f = None
        self._ensure_space(0)
        try:
            self._f = h5py.File(self.partial, "w")
            self._create(root, vattrs, n=n, m=m, N=N, Np=Np, chunk=chunk, plant=plant)
        except Exception as exc:
            err = self._fail(exc, "create")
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
            ds = f.create_dataset(name, data=np.arange(base, base + size, dtype=np.int32))
            ds.make_scale(name)
            ds.attrs.update(vattrs[name])
            scales[name] = ds

        def create(where: h5py.Group, path: str, name: str, dims: tuple[str, ...], dtype,
                   rows: int) -> h5py.Dataset:
            shape = tuple(sizes[d] for d in dims[1:])
            ds = where.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape),
                                      dtype=dtype, chunks=(rows, *shape))
            ds.attrs.update(vattrs[path])
            if name == "t":
                ds.make_scale("t")
            else:
                ds.dims[0].attach_scale(where["t"] if "t" in where else f["t"])
            for i, d in enumerate(dims[1:], start=1):
                ds.dims[i].attach_scale(scales[d])
            return ds

        for name, (dims, _, _) in FINE_SIGNALS.items():
            create(f, name, name, dims, np.int16 if name == "alpha" else np.float64, chunk)
        for name in self._signals:
            create(f, name, name, OPTIONAL_SIGNALS[name][0], np.float64, chunk)
        self._fields = {k: k for k in (*FINE_FIELDS, *self._signals)}
        if plant is not None:  # physical levels and flows of the nonlinear plant
            gp = f.create_group("plant")
            for k, v in plant.items():
                gp.attrs[k] = v
            for name, (dims, _, _) in PLANT_SIGNALS.items():
                create(gp, f"plant/{name}", name, dims, np.float64, chunk)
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
        for k in self._fields:
            self._fine[k].append(np.asarray(block[k]))
        self._fine_rows += len(block["t"])
        if self._fine_rows >= self._chunk:
            self._flush_fine()

    def sample(self, t: float, x: np.ndarray, step: ControllerStep) -> None:
        mpc = self._mpc
        mpc["t"].append(t)
        mpc["x"].append(x)
        for k in self._steps:
            mpc[k].append(getattr(step, k))
        if len(mpc["t"]) >= MPC_CHUNK:
            self._flush_mpc()

    # ------------------------------------------------------------------------------------
    def set_attrs(self, **attrs: object) -> None:
        try:
            for k, v in attrs.items():
                self._f.attrs[k] = v
            g = self._f["mpc"]
            for k in MPC_GROUP_ATTRS:
                if k in attrs:
                    g.attrs[k] = attrs[k]
        except Exception as exc:
            raise self._fail(exc, "write") from None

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
            import errno

            raise self._fail(OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)), "write",
                             f"; {free / 1e6:.2f} MB free, {(nbytes + SPACE_MARGIN) / 1e6:.2f} "
                             "MB needed")

    def _fail(self, exc: BaseException, what: str, note: str = "") -> StorageError:
        """Record the first write error and return it as a one-line StorageError."""
        if self._failed is None:
            _quiet_h5py_dealloc()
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
        import gc
        import sys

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
        cols = {k: _column(rows, self._dtypes[k], file=True) for k, rows in self._mpc.items()}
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
        """Flush, mark and close. Only a complete trace is renamed to its final name (with
        ``rename=False`` it stays ``.partial`` until :meth:`commit`).

        After a write error (the disk is full, an I/O error) the rows not yet written are
        dropped, the trace is marked ``complete = False`` and ``status = "failed: <why>"`` and
        closed, and the error is raised (a :class:`~mmctl.errors.StorageError`). Closing again
        does nothing."""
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
        """Rename the closed, complete ``traces.h5.partial`` to ``traces.h5`` (atomic)."""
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


def _column(rows: list, dtype: object, file: bool) -> np.ndarray:
    """One mpc dataset from its rows and its file dtype: text as str (object arrays for
    h5py), flags (int8 in the file) as bool in memory."""
    if dtype is STR:
        return np.array(rows, dtype=object) if file else np.array(rows, dtype=str)
    if dtype is np.int8 and not file:
        return np.array(rows, dtype=bool)
    return np.array(rows, dtype=dtype)


@dataclass
class Trace:
    """One run's trace in memory: what the figures and metrics are drawn from.

    The same type whether it was read from ``traces.h5`` (:func:`open_trace`) or built from
    an in-memory run (:meth:`from_memory`). ``data`` holds the fine-step signals (root
    datasets, and ``h, q, q_out`` of the nonlinear plant), ``mpc`` one row per sample;
    ``var_attrs`` maps a dataset's path (``"x"``, ``"mpc/U"``, ``"plant/h"``) to its
    ``units`` and ``description``.
    """

    data: dict[str, np.ndarray]
    mpc: dict[str, np.ndarray]
    attrs: dict
    mpc_attrs: dict
    plant_attrs: dict = field(default_factory=dict)
    var_attrs: dict[str, dict] = field(default_factory=dict)
    path: Path | None = None  # the file of a trace opened lazily (read_trace(..., lazy=True))

    @property
    def nonlinear(self) -> bool:
        """Whether the trace holds the levels and flows of the nonlinear plant."""
        return "h" in self.data

    @property
    def format_version(self) -> int:
        """2 for traces written since the format was versioned, 1 before."""
        return int(self.attrs.get("format_version", 1))

    @property
    def samples(self) -> int:
        return len(self.mpc.get("t", ()))

    def __getitem__(self, key: str) -> np.ndarray:
        return self.data[key]

    def units(self, path: str) -> str:
        """The unit of a dataset, e.g. ``trace.units("mpc/U")``."""
        return self.var_attrs[path]["units"]

    @property
    def rows(self) -> int:
        """The number of recorded fine steps (without reading them)."""
        d = self.data
        return d.rows("t") if isinstance(d, _LazyDatasets) else len(d.get("t", ()))

    def shape(self, key: str) -> tuple[int, ...]:
        """The shape of the fine-step signal ``key`` (without reading it)."""
        d = self.data
        return tuple(d.shapes[key]) if isinstance(d, _LazyDatasets) else np.shape(d[key])

    def has(self, key: str) -> bool:
        """Whether the fine-step signal ``key`` (``x``, ``h`` ...) is in the trace."""
        return key in self.data

    def time_span(self) -> tuple[float, float] | None:
        """(first, last) recorded time, read without the whole ``t``; None when empty."""
        n = self.rows
        if not n:
            return None
        d = self.data
        if isinstance(d, _LazyDatasets) and "t" not in d.cache:
            with h5py.File(d.path, "r") as f:
                return float(f["t"][0]), float(f["t"][n - 1])
        t = d["t"]
        return float(t[0]), float(t[-1])

    def chunks(self, *keys: str, rows: int = READ_ROWS) -> Iterator[dict[str, np.ndarray]]:
        """The fine-step signals ``keys`` in aligned blocks of at most ``rows`` rows (a dict
        per block), in time order: from the file of a lazily opened trace (so that memory
        stays O(rows) whatever the trace's length), else slices of the arrays in memory."""
        d = self.data
        n = self.rows
        lazy = isinstance(d, _LazyDatasets)
        missing = [k for k in keys if k not in d]
        if missing:
            raise KeyError(f"no fine-step signal {missing[0]!r} in the trace")
        if lazy and not all(k in d.cache for k in keys):
            with h5py.File(d.path, "r") as f:
                sets = {k: f[d.where[k]] for k in keys}
                for i in range(0, n, rows):
                    yield {k: ds[i:min(i + rows, n)] for k, ds in sets.items()}
            return
        arrays = {k: d[k] for k in keys}
        for i in range(0, n, rows):
            yield {k: a[i:i + rows] for k, a in arrays.items()}

    # ------------------------------------------------------------------------------------
    @classmethod
    def from_memory(cls, recorder, attrs: dict | None = None, *, config=None,
                    config_yaml: str = "", plant: dict | None = None, status: str = "complete",
                    complete: bool = True, Np: int | None = None) -> Trace:
        """The trace of an in-memory run (a :class:`~mmctl.core.simulate.MemoryRecorder`),
        with the attributes a :class:`TraceWriter` given the same ``config_yaml``, ``attrs``
        and ``plant`` would write (``status`` and ``complete`` as after ``close``).

        ``config``: a :class:`mmctl.config.Config`; it supplies what ``mmctl run`` writes
        (the resolved YAML, :func:`config_attrs`, :func:`config_plant_attrs`), ``attrs``
        then adds to or overrides those (e.g. ``provenance``).
        """
        if config is not None:
            config_yaml = config_yaml or config.yaml
            attrs = {**config_attrs(config), **(attrs or {})}
            plant = plant if plant is not None else config_plant_attrs(config)
        root = _root_attrs(config_yaml, attrs)
        root["complete"] = bool(complete)
        root["status"] = status
        blocks = getattr(recorder, "_fine", None)
        if blocks is None:
            raise TypeError("Trace.from_memory needs a MemoryRecorder")
        keys = list(FINE_FIELDS) + (list(PLANT_FIELDS) if plant is not None else [])
        signals = tuple(k for k in OPTIONAL_FIELDS if blocks and k in blocks[0])
        keys += list(signals)
        data = {}
        for k in keys:
            if blocks:
                v = np.concatenate([b[k] for b in blocks])
            else:
                v = np.zeros(0)
            data[k] = v.astype(np.int16 if k == "alpha" else np.float64)
        samples = recorder.samples
        mpc = {"t": np.array([s[0] for s in samples], dtype=np.float64),
               "x": np.array([s[1] for s in samples], dtype=np.float64)}
        for name, (_, dtype, _, _) in mpc_schema().items():
            if name not in mpc:
                mpc[name] = _column([getattr(s[2], name) for s in samples], dtype, file=False)
        mpc_attrs = {k: root[k] for k in MPC_GROUP_ATTRS if k in root}
        if Np is None and samples:
            m = np.size(samples[0][2].u0)
            Np = np.size(samples[0][2].U) // max(m, 1)
        m = data["u"].shape[1] if data["u"].ndim == 2 else None
        return cls(data, mpc, {k: _attr(v) for k, v in root.items()}, mpc_attrs,
                   dict(plant or {}), variable_attrs(root, Np=Np, m=m, plant=plant is not None,
                                                     signals=signals))

    # ------------------------------------------------------------------------------------
    def to_xarray(self) -> xarray.Dataset:
        """Root and mpc signals in one :class:`xarray.Dataset`.

        Dims: ``t`` (recorded fine steps, coordinate ``t`` in s), ``sample`` (MPC samples,
        coordinate ``sample`` = k = 0, 1, ... and ``sample_t`` = t_k in s), ``state``,
        ``input``, ``model`` (1-based index coordinates), ``horizon_input`` (Np*m, the layout
        of ``mpc_U``). The fine-step signals keep their names (``x, u, u0, u1, s, phi, alpha``
        and ``h, q, q_out`` of the nonlinear plant), the mpc ones are prefixed ``mpc_``
        (``mpc_x, mpc_u0, mpc_U, mpc_mu, mpc_status, ...``). The per-model and input boxes
        (``x_lower, x_upper, u_lower, u_upper, u0_lower, u0_upper``, and ``h_ref, q_ref,
        q_max`` of the plant) are variables; every variable has ``units`` and
        ``description``; the other root attributes are carried.
        """
        xr = require_extra("xarray", "Trace.to_xarray")
        t = self.data["t"]
        n = self.data["x"].shape[1] if self.data["x"].ndim == 2 else 0
        m = self.data["u"].shape[1] if self.data["u"].ndim == 2 else 0
        N = _n_models(self)
        HU = self.mpc["U"].shape[1] if "U" in self.mpc and self.mpc["U"].ndim == 2 else 0
        va = self.var_attrs or variable_attrs(self.attrs, plant=self.nonlinear)
        coords = {
            "t": ("t", t, va["t"]),
            "sample": ("sample", np.arange(self.samples), {
                "units": "1", "description": "MPC sample number k (0-based)"}),
            "sample_t": ("sample", self.mpc.get("t", np.zeros(0)), va["mpc/t"]),
            "state": ("state", np.arange(1, n + 1), va["state"]),
            "input": ("input", np.arange(1, m + 1), va["input"]),
            "model": ("model", np.arange(1, N + 1), va["model"]),
            "horizon_input": ("horizon_input", np.arange(HU), va["horizon_input"]),
        }
        dims = {**{k: v[0] for k, v in FINE_SIGNALS.items()},
                **{k: v[0] for k, v in OPTIONAL_SIGNALS.items()},
                **{k: v[0] for k, v in PLANT_SIGNALS.items()}}
        variables = {}
        for k, v in self.data.items():
            if k == "t":
                continue
            path = k if k in FINE_SIGNALS or k in OPTIONAL_SIGNALS else f"plant/{k}"
            variables[k] = (dims[k][: v.ndim], v, dict(va.get(path, {})))
        mdims = {k: v[0] for k, v in MPC_SIGNALS.items()}
        for k, v in self.mpc.items():
            if k == "t":
                continue
            extra = tuple(f"mpc_{k}_{i}" for i in range(1, v.ndim))  # a dataset not in the table
            d = ("sample", *mdims.get(k, ("t", *extra))[1:])
            variables[f"mpc_{k}"] = (d[: v.ndim], v, dict(va.get(f"mpc/{k}", {})))
        xu, uu = self.attrs.get("state_unit", STATE_UNIT), self.attrs.get("input_unit", INPUT_UNIT)
        boxes = {"x_lower": (("model", "state"), xu, "lower state bound of each model's box"),
                 "x_upper": (("model", "state"), xu, "upper state bound of each model's box"),
                 "u_lower": (("input",), uu, "lower bound of the input box U (u = u0 + u1)"),
                 "u_upper": (("input",), uu, "upper bound of the input box U (u = u0 + u1)"),
                 "u0_lower": (("input",), uu, "lower bound of the MPC input box U0"),
                 "u0_upper": (("input",), uu, "upper bound of the MPC input box U0")}
        pboxes = {"h_ref": (("state",), "m", "reference levels of the nonlinear plant"),
                  "q_ref": (("input",), uu, "reference pump flows of the nonlinear plant"),
                  "q_max": (("input",), uu, "pump flow limits of the nonlinear plant")}
        attrs = {}
        for k, v in self.attrs.items():
            if k in boxes:
                d, u, desc = boxes[k]
                variables[k] = (d, np.asarray(v, dtype=float), {"units": u, "description": desc})
            else:
                attrs[k] = _nc_attr(v)
        for k, v in self.plant_attrs.items():
            if k in pboxes:
                d, u, desc = pboxes[k]
                variables[k] = (d, np.asarray(v, dtype=float), {"units": u, "description": desc})
            else:
                attrs[f"plant_{k}"] = _nc_attr(v)
        attrs.setdefault("format_version", 1)
        return xr.Dataset(variables, coords=coords, attrs=attrs)

    def samples_frame(self) -> pandas.DataFrame:
        """One row per MPC sample (index ``sample`` = k): ``t`` and every mpc signal, the
        vectors expanded into columns ``x_1..x_n``, ``u0_1..u0_m``, ``mu_1..mu_N``,
        ``J_models_1..J_models_N`` and ``U_{k}_{j}`` (stage k = 0..Np-1, input j = 1..m)."""
        pd = require_extra("pandas", "Trace.samples_frame")
        cols: dict[str, np.ndarray] = {}
        m = int(np.size(self.mpc["u0"][0])) if self.samples and "u0" in self.mpc else 1
        for k, v in self.mpc.items():
            if v.ndim == 1:
                cols[k] = v
            elif k == "U":
                for i in range(v.shape[1]):
                    cols[f"U_{i // m}_{i % m + 1}"] = v[:, i]
            else:
                for i in range(v.shape[1]):
                    cols[f"{k}_{i + 1}"] = v[:, i]
        return pd.DataFrame(cols, index=pd.RangeIndex(self.samples, name="sample"))


def _n_models(trace: Trace) -> int:
    for k in ("mu", "J_models"):
        v = trace.mpc.get(k)
        if v is not None and v.ndim == 2:
            return v.shape[1]
    b = trace.attrs.get("x_lower")
    return int(np.shape(b)[0]) if b is not None and np.ndim(b) == 2 else 0


def require_extra(module: str, what: str):
    """``module`` imported, or :class:`~mmctl.errors.MissingExtra` naming the extra for ``what``."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtra(what, module) from None


def _nc_attr(v: object) -> object:
    """An attribute netCDF can store: bools become 0/1."""
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    return v


class _LazyDatasets(Mapping):
    """The fine-step signals of a trace file, each read on its first access (and kept): a
    mapping like ``Trace.data``, for a :class:`Trace` whose figures read it in blocks
    (:meth:`Trace.chunks`) and never hold a whole signal."""

    def __init__(self, path: Path, where: dict[str, str], shapes: dict[str, tuple]) -> None:
        self.path, self.where, self.shapes = path, where, shapes
        self.cache: dict[str, np.ndarray] = {}

    def rows(self, key: str) -> int:
        return self.shapes[key][0]

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.where:
            raise KeyError(key)
        if key not in self.cache:
            with h5py.File(self.path, "r") as f:
                self.cache[key] = f[self.where[key]][()]
        return self.cache[key]

    def __iter__(self):
        return iter(self.where)

    def __len__(self) -> int:
        return len(self.where)

    def __contains__(self, key: object) -> bool:
        return key in self.where


def _mpc_value(ds: h5py.Dataset, bools: set[str]) -> np.ndarray:
    if h5py.check_string_dtype(ds.dtype) is not None:
        return np.array(ds.asstr()[()].tolist(), dtype=str)
    v = ds[()]
    return v.astype(bool) if ds.name.rsplit("/", 1)[-1] in bools else v


def read_trace(path: str | Path, *, lazy: bool = False) -> Trace:
    """Read a trace file (any format version) into a :class:`Trace`.

    ``lazy``: read the attributes and the mpc rows, not the fine-step signals: ``data`` then
    reads a signal on its first access, and :meth:`Trace.chunks` reads blocks of the file
    (the figures use it: a trace of any length plots in bounded memory)."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        attrs = {k: _attr(v) for k, v in f.attrs.items()}
        where = {k: k for k in (*FINE_FIELDS, *OPTIONAL_FIELDS) if k in f}
        plant_attrs = {}
        plant = "plant" in f
        if plant:
            where.update({k: f"plant/{k}" for k in PLANT_FIELDS if k in f["plant"]})
            plant_attrs = {k: _attr(v) for k, v in f["plant"].attrs.items()}
        shapes = {k: f[w].shape for k, w in where.items()}
        if lazy:
            data = _LazyDatasets(path, where, shapes)
        else:
            data = {k: f[w][()] for k, w in where.items()}
        bools = _bool_fields()
        mpc = {}
        var_attrs: dict[str, dict] = {}
        for k, ds in f["mpc"].items():
            if not isinstance(ds, h5py.Dataset):
                continue
            mpc[k] = _mpc_value(ds, bools)
            var_attrs[f"mpc/{k}"] = _ds_attrs(ds)
        for k in (*FINE_FIELDS, *OPTIONAL_FIELDS, *COORDS):
            if k in f:
                var_attrs[k] = _ds_attrs(f[k])
        if plant:
            for k in PLANT_FIELDS:
                if k in f["plant"]:
                    var_attrs[f"plant/{k}"] = _ds_attrs(f["plant"][k])
        mpc_attrs = {k: _attr(v) for k, v in f["mpc"].attrs.items()}
    order = list(mpc_schema())  # h5py lists a group alphabetically
    mpc = {k: mpc[k] for k in sorted(mpc, key=lambda k: order.index(k) if k in order else 999)}
    if "format_version" not in attrs:  # version 1: units from the config, the descriptions
        attrs_v1 = {**attrs, **_units_from_config(attrs.get("config", ""))}
        m = shapes["u"][1] if len(shapes.get("u", ())) == 2 else None
        Np = mpc["U"].shape[1] // m if m and "U" in mpc and mpc["U"].ndim == 2 else None
        var_attrs = variable_attrs(attrs_v1, Np=Np, m=m, plant=plant)
    return Trace(data, mpc, attrs, mpc_attrs, plant_attrs, var_attrs, path if lazy else None)


def open_trace(path: str | Path) -> Trace:
    """Open a trace file (``traces.h5``, or a ``.partial`` one) as a :class:`Trace`."""
    return read_trace(path)


def _ds_attrs(ds: h5py.Dataset) -> dict:
    return {k: _attr(v) for k, v in ds.attrs.items()
            if k not in ("CLASS", "NAME", "DIMENSION_LIST", "REFERENCE_LIST")}


def _attr(v: object) -> object:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.ndarray) and v.dtype.kind == "O":
        return np.array([x.decode() if isinstance(x, bytes) else x for x in v.ravel()],
                        dtype=str).reshape(v.shape)
    if isinstance(v, np.integer):
        return int(v)
    return v
