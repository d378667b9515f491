"""The :class:`Trace` type: one run's trace in memory, read from a file
(:func:`~mmctl.trace.open_trace`) or built from an in-memory run (:meth:`Trace.from_memory`);
the figures draw from it. Views: :meth:`Trace.to_xarray`, :meth:`Trace.samples_frame`.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mmctl.errors import MissingExtra
from mmctl.trace.guard import open_checked, reopened
from mmctl.trace.schema import (
    BOX_ATTRS,
    DEFAULT_PLANT,
    FINE_FIELDS,
    FINE_SIGNALS,
    INPUT_UNIT,
    MPC_GROUP_ATTRS,
    MPC_SIGNALS,
    OPTIONAL_FIELDS,
    OPTIONAL_SIGNALS,
    PLANT_BOX_ATTRS,
    STATE_UNIT,
    column,
    config_attrs,
    config_plant_attrs,
    fmt_units,
    mpc_schema,
    plain_attr,
    plant_signals,
    root_attrs,
    signal_dims,
    variable_attrs,
)

if TYPE_CHECKING:  # pragma: no cover
    import pandas
    import xarray

READ_ROWS = 1 << 16  # rows per block of Trace.chunks: a few MB per signal, whatever the trace


@dataclass
class Trace:
    """One run's trace in memory: what the figures and metrics are drawn from.

    The same type whether it was read from ``traces.h5`` (:func:`~mmctl.trace.open_trace`)
    or built from an in-memory run (:meth:`from_memory`). ``data`` holds the fine-step
    signals (root datasets, and those of the plant group: ``h, q, q_out`` of the nonlinear
    plant), ``mpc`` one row per sample; ``var_attrs`` maps a dataset's path (``"x"``,
    ``"mpc/U"``, ``"plant/h"``) to its ``units`` and ``description``.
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
        """The number of MPC samples."""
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
        return d.rows("t") if isinstance(d, LazyDatasets) else len(d.get("t", ()))

    def shape(self, key: str) -> tuple[int, ...]:
        """The shape of the fine-step signal ``key`` (without reading it)."""
        d = self.data
        return tuple(d.shapes[key]) if isinstance(d, LazyDatasets) else np.shape(d[key])

    def time_span(self) -> tuple[float, float] | None:
        """(first, last) recorded time, read without the whole ``t``; None when empty."""
        n = self.rows
        if not n:
            return None
        d = self.data
        if isinstance(d, LazyDatasets) and "t" not in d.cache:
            with open_checked(d.path, check=False) as (f, _):
                t = reopened(d.path, f, d.where["t"], d.shapes["t"])
                return float(t[0]), float(t[n - 1])
        t = d["t"]
        return float(t[0]), float(t[-1])

    def chunks(self, *keys: str, rows: int = READ_ROWS) -> Iterator[dict[str, np.ndarray]]:
        """The fine-step signals ``keys`` in aligned blocks, in time order.

        From the file of a lazily opened trace (memory stays O(rows) whatever the trace's
        length), else slices of the arrays in memory.

        Parameters
        ----------
        *keys
            Names of fine-step signals (``"t"``, ``"x"``, ``"h"``, ...).
        rows
            At most this many rows per block.

        Yields
        ------
        dict
            name -> the block's rows of that signal.

        Raises
        ------
        KeyError
            A signal the trace does not have.
        """
        d = self.data
        n = self.rows
        lazy = isinstance(d, LazyDatasets)
        missing = [k for k in keys if k not in d]
        if missing:
            raise KeyError(f"no fine-step signal {missing[0]!r} in the trace")
        if lazy and not all(k in d.cache for k in keys):
            with open_checked(d.path, check=False) as (f, _):
                sets = {k: reopened(d.path, f, d.where[k], d.shapes[k]) for k in keys}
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
                    complete: bool = True, Np: int | None = None,
                    plant_kind: str | None = None) -> Trace:
        """The trace of an in-memory run, with the attributes a
        :class:`~mmctl.trace.TraceWriter` given the same ``config_yaml``, ``attrs`` and
        ``plant`` would write (``status`` and ``complete`` as after ``close``).

        Parameters
        ----------
        recorder
            A :class:`~mmctl.core.simulate.MemoryRecorder` that recorded the run.
        attrs
            Root attributes; with ``config`` they add to or override its own (e.g.
            ``provenance``).
        config
            A :class:`mmctl.config.Config`: it supplies what ``mmctl run`` writes (the
            resolved YAML, :func:`~mmctl.trace.schema.config_attrs`,
            :func:`~mmctl.trace.schema.config_plant_attrs`).
        config_yaml, plant, status, complete
            As for :class:`~mmctl.trace.TraceWriter` and its ``close``.
        Np
            The horizon (for the layout attributes of ``mpc/U``); from the samples if None.
        plant_kind
            The plant whose signals ``plant`` goes with (:data:`~mmctl.trace.schema.PLANTS`);
            None: ``config``'s plant kind, else the four-tank.

        Returns
        -------
        Trace

        Raises
        ------
        TypeError
            When ``recorder`` is not a MemoryRecorder.
        """
        if config is not None:
            config_yaml = config_yaml or config.yaml
            attrs = {**config_attrs(config), **(attrs or {})}
            plant = plant if plant is not None else config_plant_attrs(config)
            plant_kind = plant_kind or config.plant_spec.kind
        plant_kind = plant_kind or DEFAULT_PLANT
        root = root_attrs(config_yaml, attrs)
        root["complete"] = bool(complete)
        root["status"] = status
        blocks = getattr(recorder, "_fine", None)
        if blocks is None:
            raise TypeError("Trace.from_memory needs a MemoryRecorder")
        kind = plant_kind if plant is not None else None
        keys = list(FINE_FIELDS) + list(plant_signals(kind))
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
                mpc[name] = column([getattr(s[2], name) for s in samples], dtype, file=False)
        mpc_attrs = {k: root[k] for k in MPC_GROUP_ATTRS if k in root}
        if Np is None and samples:
            m = np.size(samples[0][2].u0)
            Np = np.size(samples[0][2].U) // max(m, 1)
        m = data["u"].shape[1] if data["u"].ndim == 2 else None
        return cls(data, mpc, {k: plain_attr(v) for k, v in root.items()}, mpc_attrs,
                   dict(plant or {}), variable_attrs(root, Np=Np, m=m, plant=kind,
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

        Returns
        -------
        xarray.Dataset
            It can be written with ``to_netcdf``.

        Raises
        ------
        MissingExtra
            Without xarray (the ``analysis`` extra).
        """
        xr = require_extra("xarray", "Trace.to_xarray")
        t = self.data["t"]
        n = self.data["x"].shape[1] if self.data["x"].ndim == 2 else 0
        m = self.data["u"].shape[1] if self.data["u"].ndim == 2 else 0
        N = _n_models(self)
        HU = self.mpc["U"].shape[1] if "U" in self.mpc and self.mpc["U"].ndim == 2 else 0
        va = self.var_attrs or variable_attrs(
            self.attrs, plant=DEFAULT_PLANT if self.nonlinear else None)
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
        variables = {}
        for k, v in self.data.items():
            if k == "t":
                continue
            path = k if k in FINE_SIGNALS or k in OPTIONAL_SIGNALS else f"plant/{k}"
            dims = signal_dims(k) or ("t", *(f"{k}_{i}" for i in range(1, v.ndim)))
            variables[k] = (dims[: v.ndim], v, dict(va.get(path, {})))
        mdims = {k: v[0] for k, v in MPC_SIGNALS.items()}
        for k, v in self.mpc.items():
            if k == "t":
                continue
            extra = tuple(f"mpc_{k}_{i}" for i in range(1, v.ndim))  # a dataset not in the table
            d = ("sample", *mdims.get(k, ("t", *extra))[1:])
            variables[f"mpc_{k}"] = (d[: v.ndim], v, dict(va.get(f"mpc/{k}", {})))
        xu, uu = self.attrs.get("state_unit", STATE_UNIT), self.attrs.get("input_unit", INPUT_UNIT)
        attrs = {}
        for source, boxes, prefix in ((self.attrs, BOX_ATTRS, ""),
                                      (self.plant_attrs, PLANT_BOX_ATTRS, "plant_")):
            for k, v in source.items():
                if k in boxes:
                    d, u, desc = boxes[k]
                    variables[k] = (d, np.asarray(v, dtype=float),
                                    {"units": fmt_units(u, xu, uu), "description": desc})
                else:
                    attrs[f"{prefix}{k}"] = _nc_attr(v)
        attrs.setdefault("format_version", 1)
        return xr.Dataset(variables, coords=coords, attrs=attrs)

    def samples_frame(self) -> pandas.DataFrame:
        """One row per MPC sample (index ``sample`` = k): ``t`` and every mpc signal, the
        vectors expanded into columns ``x_1..x_n``, ``u0_1..u0_m``, ``mu_1..mu_N``,
        ``J_models_1..J_models_N`` and ``U_{k}_{j}`` (stage k = 0..Np-1, input j = 1..m).

        Needs pandas (the ``analysis`` extra): without it, raises
        :class:`~mmctl.errors.MissingExtra`.

        Returns
        -------
        pandas.DataFrame
        """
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
    """An optional dependency, imported.

    Parameters
    ----------
    module
        The module's name (``"xarray"``).
    what
        What needs it, for the message.

    Returns
    -------
    module

    Raises
    ------
    MissingExtra
        When it is not installed; the message names the extra that brings it.
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtra(what, module) from None


def _nc_attr(v: object) -> object:
    """An attribute netCDF can store: bools become 0/1."""
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    return v


class LazyDatasets(Mapping):
    """The fine-step signals of a trace file, each read on its first access (and kept): a
    mapping like ``Trace.data``, for a :class:`Trace` whose figures read it in blocks
    (:meth:`Trace.chunks`) and never hold a whole signal."""

    def __init__(self, path: Path, where: dict[str, str], shapes: dict[str, tuple]) -> None:
        self.path, self.where, self.shapes = path, where, shapes
        self.cache: dict[str, np.ndarray] = {}

    def rows(self, key: str) -> int:
        """The rows of the signal ``key`` (without reading it)."""
        return self.shapes[key][0]

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.where:
            raise KeyError(key)
        if key not in self.cache:
            with open_checked(self.path, check=False) as (f, _):
                self.cache[key] = reopened(self.path, f, self.where[key], self.shapes[key])[()]
        return self.cache[key]

    def __iter__(self):
        return iter(self.where)

    def __len__(self) -> int:
        return len(self.where)

    def __contains__(self, key: object) -> bool:
        return key in self.where
