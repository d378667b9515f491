"""Opening a trace file safely: every reader of a ``traces.h5`` (the trace reader, the lazy
signals of a :class:`~mmctl.trace.Trace`, the ensemble, ``--resume``'s verification) opens it
through :func:`open_checked`.

Before h5py sees the file it must be a regular file within :data:`MAX_TRACE_FILE`
(:func:`mmctl._io.check_regular`: a FIFO would hang the reader, ``/dev/zero`` never ends).
Once open, and before any data is read, the whole file is checked against the format of
:mod:`mmctl.trace.schema`:

* the tree: every member is reached by a hard link (a soft or external link is refused: an
  mmctl trace has none, and a soft link can loop), at most :data:`MAX_OBJECTS` objects;
* every dataset: stored in this file (HDF5 external storage and virtual datasets, which
  read other files, are refused), with no filter but Fletcher32, shuffle and deflate, and a
  declared size that the file can hold (the uncompressed datasets together at most the file's
  size, a deflated one at most :data:`MAX_DEFLATE_RATIO` times it): a 1.2 MB file that
  declares ``x`` as (10**11, 4) is refused before anything is allocated;
* every attribute: a declared size the file can hold;
* the schema: the groups ``mpc`` (and ``plant``), the fine-step signals with their dims,
  numeric dtypes and one row count, the mpc signals with theirs, the box attributes
  (``x_lower``: (models, states), ``u_lower``: (inputs,), ...), the text attributes, the
  format version, and ``alpha`` within 1..models.

Any failure, then or while the data is read (a Fletcher32 checksum that does not match: the
file was altered or damaged on disk), is a :class:`~mmctl.errors.TraceError` of one line
naming the file, the dataset or attribute, what was expected and what was found.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from mmctl._io import UnsafeFileError, check_regular
from mmctl.errors import TraceError
from mmctl.trace.schema import (
    BOX_ATTRS,
    FINE_SIGNALS,
    FORMAT_VERSION,
    MPC_SIGNALS,
    OPTIONAL_SIGNALS,
    PLANT_BOX_ATTRS,
    PLANTS,
    bool_fields,
    mpc_schema,
)

MAX_TRACE_FILE = 1 << 40  # 1 TiB: far beyond the 20 GB a run writes without --force
MAX_OBJECTS = 4096  # groups and datasets of one file (a trace has about 40)
MAX_ATTRS = 256  # attributes of one object (a dataset of a trace has about 6)
MAX_DEFLATE_RATIO = 64  # declared bytes per stored byte of a deflated dataset
MAX_CHUNK_BYTES = 256 << 20  # one chunk (HDF5 allocates a whole chunk to read part of it)
ALLOWED_FILTERS = {h5py.h5z.FILTER_FLETCHER32: "fletcher32", h5py.h5z.FILTER_SHUFFLE: "shuffle",
                   h5py.h5z.FILTER_DEFLATE: "deflate"}
TEXT_ATTRS = ("config", "status", "mmctl_version", "state_unit", "input_unit", "provenance",
              "controller_kind")
# the mpc datasets a trace of every format version has (later ones were added since)
MPC_REQUIRED = ("t", "x", "u0", "U", "mu", "J", "J_models", "V", "status")
ALPHA_ROWS = 1 << 20  # rows of alpha read at once when its values are checked
_NUMERIC = "fiub"  # float, signed and unsigned integers, bool


@dataclass
class Layout:
    """What :func:`check_file` found: the sizes of a valid trace.

    Attributes
    ----------
    rows, samples
        Recorded fine steps (rows of ``t``) and MPC samples (rows of ``mpc/t``).
    n, m, N
        States, inputs, models.
    where
        Fine-step signal name -> its path in the file (``"x"``, ``"plant/h"``).
    """

    rows: int
    samples: int
    n: int
    m: int
    N: int
    where: dict[str, str] = field(default_factory=dict)


def _fail(path: Path, what: str) -> TraceError:
    return TraceError(f"{path} is not a readable mmctl trace ({' '.join(what.split())})")


def _kind(dtype: np.dtype) -> str:
    if h5py.check_string_dtype(dtype) is not None or dtype.kind in "SU":
        return "strings"
    if dtype.kind == "V" and dtype.names:
        return "a compound type"
    if dtype.kind == "O" or h5py.check_vlen_dtype(dtype) is not None:
        return "variable-length values"
    return {"f": "floats", "i": "integers", "u": "integers", "b": "booleans",
            "c": "complex numbers"}.get(dtype.kind, f"values of type {dtype}")


# ---------------------------------------------------------------------------------------------
def _walk(path: Path, f: h5py.File) -> dict[str, h5py.Dataset | h5py.Group]:
    """Every object of the file by its path, reached through hard links only."""
    objects: dict[str, h5py.Dataset | h5py.Group] = {}
    seen: set[tuple[int, int]] = set()
    todo: list[tuple[str, h5py.Group]] = [("", f)]
    while todo:
        prefix, group = todo.pop()
        for name in group:
            where = f"{prefix}/{name}".lstrip("/")
            link = group.get(name, getlink=True)
            if isinstance(link, h5py.SoftLink):
                raise _fail(path, f"{where}: expected a dataset or group, got a soft link to "
                            f"{link.path!r} (an mmctl trace holds no links)")
            if isinstance(link, h5py.ExternalLink):
                raise _fail(path, f"{where}: expected a dataset or group, got an external link "
                            f"to {link.filename!r} (an mmctl trace reads no other file)")
            obj = group.get(name)
            if not isinstance(obj, (h5py.Dataset, h5py.Group)):
                raise _fail(path, f"{where}: expected a dataset or group, got "
                            f"{type(obj).__name__}")
            info = h5py.h5o.get_info(obj.id)
            if (info.fileno, info.addr) in seen:
                raise _fail(path, f"{where}: a second hard link to an object already linked "
                            "(an mmctl trace links each object once)")
            seen.add((info.fileno, info.addr))
            objects[where] = obj
            if len(objects) > MAX_OBJECTS:
                raise _fail(path, f"expected at most {MAX_OBJECTS} datasets and groups, got more")
            if isinstance(obj, h5py.Group):
                todo.append((where, obj))
    return objects


def _check_attrs(path: Path, where: str, obj: h5py.HLObject, size: int) -> None:
    names = list(obj.attrs)
    if len(names) > MAX_ATTRS:
        raise _fail(path, f"{where or '/'}: expected at most {MAX_ATTRS} attributes, got "
                    f"{len(names)}")
    for name in names:
        aid = obj.attrs.get_id(name)
        shape = aid.shape or ()
        declared = math.prod(shape) * max(aid.dtype.itemsize, 1)
        if declared > size:
            raise _fail(path, f"attribute {name!r} of {where or '/'}: declares shape {shape} "
                        f"({declared:,} bytes) in a file of {size:,} bytes")


def _check_storage(path: Path, where: str, ds: h5py.Dataset, size: int) -> int:
    """Refuse other files' data and impossible sizes; the bytes the dataset declares
    uncompressed (0 when it is deflated: its own bound is checked here)."""
    if ds.is_virtual:
        raise _fail(path, f"{where}: expected data stored in this file, got a virtual dataset "
                    "(it reads other files)")
    if ds.external:
        files = ", ".join(str(e[0]) for e in ds.external)[:80]
        raise _fail(path, f"{where}: expected data stored in this file, got HDF5 external "
                    f"storage in {files}")
    plist = ds.id.get_create_plist()
    deflated = False
    for i in range(plist.get_nfilters()):
        code = plist.get_filter(i)[0]
        if code not in ALLOWED_FILTERS:
            raise _fail(path, f"{where}: expected the filters {', '.join(ALLOWED_FILTERS.values())}"
                        f", got HDF5 filter {code}")
        deflated |= code == h5py.h5z.FILTER_DEFLATE
    declared = math.prod(ds.shape or ()) * max(ds.dtype.itemsize, 1)
    if ds.chunks is not None:
        chunk = math.prod(ds.chunks) * max(ds.dtype.itemsize, 1)
        if chunk > MAX_CHUNK_BYTES:
            raise _fail(path, f"{where}: expected chunks of at most {MAX_CHUNK_BYTES:,} bytes, "
                        f"got chunks {ds.chunks} ({chunk:,} bytes)")
    if deflated:
        if declared > MAX_DEFLATE_RATIO * size:
            raise _fail(path, f"{where}: declares shape {ds.shape} ({declared:,} bytes) in a "
                        f"file of {size:,} bytes (more than {MAX_DEFLATE_RATIO} times, even "
                        "deflated)")
        return 0
    if declared > size:
        raise _fail(path, f"{where}: declares shape {ds.shape} ({declared:,} bytes) in a file "
                    f"of {size:,} bytes")
    return declared


# ---------------------------------------------------------------------------------------------
def _signal(path: Path, objects: dict, where: str, dims: tuple[str, ...], sizes: dict,
            kinds: str = _NUMERIC, required: bool = True) -> h5py.Dataset | None:
    """The dataset ``where`` checked against its dims: its first dim's size and those of the
    others already known in ``sizes`` (the unknown ones are recorded)."""
    ds = objects.get(where)
    if ds is None:
        if required:
            raise _fail(path, f"{where}: expected a dataset of dims ({', '.join(dims)}), got "
                        "nothing")
        return None
    want = f"{'a text' if kinds == 'T' else 'a numeric'} dataset of dims ({', '.join(dims)})"
    if not isinstance(ds, h5py.Dataset):
        raise _fail(path, f"{where}: expected {want}, got a group")
    text = h5py.check_string_dtype(ds.dtype) is not None or ds.dtype.kind == "S"
    if (kinds == "T" and not text) or (kinds != "T" and (text or ds.dtype.kind not in kinds)):
        raise _fail(path, f"{where}: expected {want}, got {_kind(ds.dtype)}")
    if len(ds.shape or ()) != len(dims):
        raise _fail(path, f"{where}: expected {want}, got shape {ds.shape}")
    for d, got in zip(dims, ds.shape, strict=True):
        if d in sizes and sizes[d] != got:
            first = "rows" if d == dims[0] else f"{d} size"
            raise _fail(path, f"{where}: expected {sizes[d]} {first} ({d}) as the others, got "
                        f"shape {ds.shape}")
        sizes.setdefault(d, got)
    return ds


def _attr_array(path: Path, obj: h5py.HLObject, where: str, name: str, shape: tuple[int, ...]
                ) -> None:
    if name not in obj.attrs:
        return
    v = obj.attrs[name]
    a = np.asarray(v)
    label = f"attribute {name!r}" + (f" of {where}" if where else "")
    if a.dtype.kind not in "fiu" or a.shape != shape:
        got = _kind(a.dtype) if a.dtype.kind not in "fiu" else "numbers"
        raise _fail(path, f"{label}: expected numbers of shape {shape}, got {got} of shape "
                    f"{a.shape}")


def _text_attr(path: Path, obj: h5py.HLObject, name: str, label: str) -> None:
    if name in obj.attrs:
        v = obj.attrs[name]
        if not isinstance(v, (str, bytes)):
            raise _fail(path, f"{label}: expected a text, got {_kind(np.asarray(v).dtype)} of "
                        f"shape {np.shape(v)}")
        if isinstance(v, bytes):
            try:
                v.decode("utf-8")
            except UnicodeDecodeError:
                raise _fail(path, f"{label}: expected UTF-8 text, got other bytes") from None


def check_file(path: Path, f: h5py.File, size: int, signals: Sequence[str] | None = None
               ) -> Layout:
    """Check an open trace file against the format (see the module's docstring).

    Parameters
    ----------
    path
        The file (for the messages).
    f
        It, open for reading.
    size
        Its size in bytes.
    signals
        Check only these root fine-step signals of the schema (and the whole file's tree,
        storage and sizes), for a reader that reads nothing else (the ensemble: ``t, x, u0,
        s``); ``N`` of the layout is then 0. None: the whole schema.

    Returns
    -------
    Layout
        Its sizes.

    Raises
    ------
    TraceError
        The first thing that does not fit, in one line.
    """
    objects = _walk(path, f)
    _check_attrs(path, "", f, size)
    total = 0
    for where, obj in objects.items():
        _check_attrs(path, where, obj, size)
        if isinstance(obj, h5py.Dataset):
            total += _check_storage(path, where, obj, size)
    if total > size:
        raise _fail(path, f"its datasets declare {total:,} bytes in a file of {size:,} bytes")
    version = f.attrs.get("format_version", 1)
    if not isinstance(version, (int, np.integer)) or isinstance(version, (bool, np.bool_)) \
            or not 1 <= int(version) <= FORMAT_VERSION:
        raise _fail(path, f"attribute 'format_version': expected an integer in 1..{FORMAT_VERSION}"
                    f" (the formats this mmctl reads), got {np.asarray(version).tolist()!r}"[:200])
    for name in TEXT_ATTRS:
        _text_attr(path, f, name, f"attribute {name!r}")
    if signals is not None:
        return _check_signals(path, f, objects, signals)
    for name in ("mpc", "plant"):
        if name in objects and not isinstance(objects[name], h5py.Group):
            raise _fail(path, f"{name}: expected a group, got a dataset")
    if "mpc" not in objects:
        raise _fail(path, "mpc: expected the group of the MPC samples, got nothing (not an mmctl "
                    "trace?)")

    fine: dict[str, int] = {}
    where = {}
    for name, (dims, _, _) in FINE_SIGNALS.items():
        kinds = "iu" if name == "alpha" else _NUMERIC
        _signal(path, objects, name, dims, fine, kinds)
        where[name] = name
    for name, (dims, _, _) in OPTIONAL_SIGNALS.items():
        if _signal(path, objects, name, dims, fine, required=False) is not None:
            where[name] = name
    if "plant" in objects:
        known = {k: v for table in PLANTS.values() for k, v in table.items()}
        for name, obj in objects["plant"].items():
            dims = known[name][0] if name in known else (
                "t", *(f"plant/{name}_{i}" for i in range(1, len(obj.shape or ()))))
            _signal(path, objects, f"plant/{name}", dims, fine)
            where[name] = f"plant/{name}"
    mpc: dict[str, int] = {"state": fine["state"], "input": fine["input"]}
    bools = bool_fields()
    schema = mpc_schema()
    for name in objects["mpc"]:
        full = f"mpc/{name}"
        if name in schema:
            dims, dtype = schema[name][0], schema[name][1]
            kinds = "T" if h5py.check_string_dtype(np.dtype(dtype)) is not None else \
                ("iub" if name in bools else _NUMERIC)
        else:  # a dataset of a later version: one row per sample
            obj = objects[full]
            if not isinstance(obj, h5py.Dataset):
                raise _fail(path, f"{full}: expected a dataset, got a group")
            dims = ("t", *(f"{name}_{i}" for i in range(1, len(obj.shape or ()))))
            text = h5py.check_string_dtype(obj.dtype) is not None
            kinds = "T" if text else _NUMERIC
        _signal(path, objects, full, dims, mpc, kinds)
    for name in MPC_REQUIRED:
        if name not in objects["mpc"]:
            dims = MPC_SIGNALS[name][0]
            raise _fail(path, f"mpc/{name}: expected a dataset of dims ({', '.join(dims)}), got "
                        "nothing")
    n, m, N = fine["state"], fine["input"], mpc["model"]
    HU = mpc["horizon_input"]
    if n < 1 or m < 1 or N < 1 or HU % m:
        raise _fail(path, f"expected at least one state, input and model and mpc/U of Np*m "
                    f"columns, got x {objects['x'].shape}, u {objects['u'].shape}, mpc/mu "
                    f"{objects['mpc/mu'].shape}, mpc/U {objects['mpc/U'].shape}")
    for name, size_ in {"state": n, "input": m, "model": N, "horizon_input": HU}.items():
        if name in objects:
            _signal(path, objects, name, (name,), {name: size_}, "iu")
    sizes = {"model": N, "state": n, "input": m}
    for name, (dims, _, _) in BOX_ATTRS.items():
        _attr_array(path, f, "", name, tuple(sizes[d] for d in dims))
    for name in ("u0_lower", "u0_upper"):
        _attr_array(path, objects["mpc"], "mpc", name, (m,))
    if "plant" in objects:
        for name, (dims, _, _) in PLANT_BOX_ATTRS.items():
            _attr_array(path, objects["plant"], "plant", name, tuple(sizes[d] for d in dims))
        for name in ("flow_unit", "h_unit"):
            _text_attr(path, objects["plant"], name, f"attribute {name!r} of plant")
    for key, obj in objects.items():
        if isinstance(obj, h5py.Dataset):
            for name in ("units", "description"):
                _text_attr(path, obj, name, f"attribute {name!r} of {key}")
    _check_alpha(path, objects["alpha"], N)
    return Layout(fine["t"], mpc["t"], n, m, N, where)


def _check_signals(path: Path, f: h5py.File, objects: dict, signals: Sequence[str]) -> Layout:
    """The part of :func:`check_file` for a reader of ``signals`` only."""
    fine: dict[str, int] = {}
    for name in signals:
        table = FINE_SIGNALS if name in FINE_SIGNALS else OPTIONAL_SIGNALS
        obj = objects.get(name)
        dims = table[name][0] if name in table else (
            "t", *(f"{name}_{i}" for i in range(1, len(getattr(obj, "shape", ()) or ()))))
        _signal(path, objects, name, dims, fine, "iu" if name == "alpha" else _NUMERIC)
    if "u0" in signals:
        for name in ("u0_lower", "u0_upper"):
            _attr_array(path, f, "", name, (fine["input"],))
    return Layout(fine.get("t", 0), 0, fine.get("state", 0), fine.get("input", 0), 0,
                  {k: k for k in signals})


def _check_alpha(path: Path, ds: h5py.Dataset, N: int) -> None:
    """The active model of every row is one of the N models (the figures index the boxes
    with it); read in blocks."""
    rows = ds.shape[0]
    for i in range(0, rows, ALPHA_ROWS):
        block = ds[i:min(i + ALPHA_ROWS, rows)]
        bad = np.flatnonzero((block < 1) | (block > N))
        if len(bad):
            raise _fail(path, f"alpha: expected the active model in 1..{N}, got "
                        f"{int(block[bad[0]])} at row {i + int(bad[0])}")


# ---------------------------------------------------------------------------------------------
READ_ERRORS = (OSError, KeyError, ValueError, TypeError, RuntimeError, IndexError,
               AttributeError, OverflowError, MemoryError)


def read_error(path: Path, exc: BaseException) -> TraceError:
    """A failure of h5py while a checked trace is read, as one line (a Fletcher32 checksum
    that does not match says so)."""
    text = " ".join(str(exc).split())
    low = text.lower()
    if "fletcher32" in low or "checksum" in low or "filter returned failure" in low:
        return _fail(path, "a chunk fails its Fletcher32 checksum (or another filter) on read: "
                     "the file was altered or damaged on disk")
    return _fail(path, f"{type(exc).__name__}: {text[:160]}")


@contextlib.contextmanager
def open_checked(path: str | Path, *, check: bool = True, signals: Sequence[str] | None = None
                 ) -> Iterator[tuple[h5py.File, Layout | None]]:
    """A trace file opened for reading after :func:`check_file` (see the module docstring).

    Parameters
    ----------
    path
        The trace file.
    check
        Check the whole format (False: only the file itself and that it opens; for a trace
        already checked when it was first read, whose datasets are read again).
    signals
        With ``check``: of the schema, check only these root signals (see
        :func:`check_file`).

    Yields
    ------
    tuple of (h5py.File, Layout or None)
        The open file and its layout (None without ``check``).

    Raises
    ------
    TraceError
        When it is not a regular file within :data:`MAX_TRACE_FILE`, not HDF5, does not fit
        the format, or a read inside the block fails (a checksum, a truncated file).
    """
    path = Path(path)
    try:
        st = check_regular(path, MAX_TRACE_FILE)
    except UnsafeFileError as exc:
        raise _fail(path, f"expected a regular trace file, got {exc.reason}") from None
    try:
        f = h5py.File(path, "r")
    except READ_ERRORS as exc:
        text = " ".join(str(exc).split())[:160]
        raise _fail(path, f"not an HDF5 file ({text})") from None
    try:
        with f:
            try:
                layout = check_file(path, f, st.st_size, signals) if check else None
            except TraceError:
                raise
            except READ_ERRORS as exc:
                raise read_error(path, exc) from None
            try:
                yield f, layout
            except READ_ERRORS as exc:
                raise read_error(path, exc) from None
    except READ_ERRORS as exc:  # closing
        raise read_error(path, exc) from None


def reopened(path: Path, f: h5py.File, where: str, shape: tuple[int, ...]) -> h5py.Dataset:
    """The dataset ``where`` of a trace checked when it was first read, opened again (the
    lazy signals of a :class:`~mmctl.trace.Trace`): still a hard-linked dataset stored in this
    file, of the shape it had (a file swapped since cannot make the reader allocate more).

    Raises
    ------
    TraceError
        When it changed.
    """
    link = f.get(where, getlink=True)
    obj = f.get(where) if isinstance(link, h5py.HardLink) else None
    if not isinstance(obj, h5py.Dataset) or tuple(obj.shape or ()) != tuple(shape):
        raise _fail(path, f"{where}: expected the dataset of shape {tuple(shape)} it held when "
                    "it was opened, got another (the file changed)")
    _check_storage(path, where, obj, path.stat().st_size)
    return obj
