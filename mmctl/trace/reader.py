"""Reading a trace file of any format version into a :class:`~mmctl.trace.Trace`: eagerly,
or lazily (the fine-step signals read on first access, or in blocks by the figures)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from mmctl.trace.guard import open_checked
from mmctl.trace.model import LazyDatasets, Trace
from mmctl.trace.schema import (
    COORDS,
    DEFAULT_PLANT,
    FINE_FIELDS,
    OPTIONAL_FIELDS,
    PLANTS,
    bool_fields,
    config_plant,
    mpc_schema,
    plain_attr,
    units_from_config,
    variable_attrs,
)

_SCALE_ATTRS = ("CLASS", "NAME", "DIMENSION_LIST", "REFERENCE_LIST")  # HDF5's, not ours


def read_trace(path: str | Path, *, lazy: bool = False) -> Trace:
    """Read a trace file (any format version) into a :class:`~mmctl.trace.Trace`.

    Parameters
    ----------
    path
        A ``traces.h5`` (or a ``.partial`` one).
    lazy
        Read the attributes and the mpc rows, not the fine-step signals: ``data`` then
        reads a signal on its first access, and :meth:`~mmctl.trace.Trace.chunks` reads
        blocks of the file (the figures use it: a trace of any length plots in bounded
        memory).

    Returns
    -------
    Trace
        A version-1 trace gets its units from its ``config`` attribute and the
        descriptions of the current tables.

    Raises
    ------
    TraceError
        When the file is not a regular file, not HDF5 or not a valid trace (its groups,
        shapes, dtypes, declared sizes, links and storage are checked before anything is
        read: :mod:`mmctl.trace.guard`), or a read fails (a Fletcher32 checksum), in one
        line.
    """
    path = Path(path)
    with open_checked(path) as (f, _layout):
        attrs = {k: plain_attr(v) for k, v in f.attrs.items()}
        where = {k: k for k in (*FINE_FIELDS, *OPTIONAL_FIELDS) if k in f}
        plant_attrs: dict = {}
        plant = "plant" in f
        kind = _plant_kind(attrs.get("config", "")) if plant else None
        plant_keys: list[str] = []
        if plant:
            plant_keys = _plant_datasets(f["plant"], kind)
            where.update({k: f"plant/{k}" for k in plant_keys})
            plant_attrs = {k: plain_attr(v) for k, v in f["plant"].attrs.items()}
        shapes = {k: f[w].shape for k, w in where.items()}
        if lazy:
            data = LazyDatasets(path, where, shapes)
        else:
            data = {k: f[w][()] for k, w in where.items()}
        bools = bool_fields()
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
        for k in plant_keys:
            var_attrs[f"plant/{k}"] = _ds_attrs(f["plant"][k])
        mpc_attrs = {k: plain_attr(v) for k, v in f["mpc"].attrs.items()}
    order = list(mpc_schema())  # h5py lists a group alphabetically
    mpc = {k: mpc[k] for k in sorted(mpc, key=lambda k: order.index(k) if k in order else 999)}
    if "format_version" not in attrs:  # version 1: units from the config, the descriptions
        attrs_v1 = {**attrs, **units_from_config(attrs.get("config", ""))}
        m = shapes["u"][1] if len(shapes.get("u", ())) == 2 else None
        Np = mpc["U"].shape[1] // m if m and "U" in mpc and mpc["U"].ndim == 2 else None
        var_attrs = variable_attrs(attrs_v1, Np=Np, m=m, plant=kind)
    return Trace(data, mpc, attrs, mpc_attrs, plant_attrs, var_attrs, path if lazy else None)


def open_trace(path: str | Path) -> Trace:
    """Open a trace file (``traces.h5``, or a ``.partial`` one) as a :class:`~mmctl.trace.Trace`.

    Parameters
    ----------
    path
        The trace file.

    Returns
    -------
    Trace

    Raises
    ------
    TraceError
        As :func:`read_trace`.
    """
    return read_trace(path)


def _plant_kind(config_yaml: str) -> str:
    """The plant of a trace's group ``plant``: ``plant.kind`` of its config when a plant of
    that name declares signals (:data:`~mmctl.trace.schema.PLANTS`), else the four-tank."""
    kind = config_plant(config_yaml).get("kind")
    return kind if kind in PLANTS else DEFAULT_PLANT


def _plant_datasets(group: h5py.Group, kind: str) -> list[str]:
    """The datasets of the group ``plant``: the plant's declared signals in their order, then
    any other (a signal of a plant this version does not know) in the file's order."""
    declared = [k for k in PLANTS[kind] if k in group]
    return declared + [k for k, v in group.items()
                       if isinstance(v, h5py.Dataset) and k not in declared]


def _mpc_value(ds: h5py.Dataset, bools: set[str]) -> np.ndarray:
    if h5py.check_string_dtype(ds.dtype) is not None:
        return np.array(ds.asstr()[()].tolist(), dtype=str)
    v = ds[()]
    return v.astype(bool) if ds.name.rsplit("/", 1)[-1] in bools else v


def _ds_attrs(ds: h5py.Dataset) -> dict:
    return {k: plain_attr(v) for k, v in ds.attrs.items() if k not in _SCALE_ATTRS}
