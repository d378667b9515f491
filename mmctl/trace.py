"""HDF5 traces: streamed in chunks to ``traces.h5.partial``, renamed to ``traces.h5`` when done.

Layout (a contract other tools rely on):

* root datasets ``t, x, u, u0, u1, s, phi, alpha`` - the recorded fine steps;
* group ``mpc`` - one row per sample: ``t, x, u0, mu, J, J_models, status, slack,
  iterations, solve_time`` and also ``U, V, gap, mu_iterations, mu_time, qp_time, qp_status``;
  attributes ``u0_lower, u0_upper``;
* root attributes ``config`` (resolved YAML), ``mmctl_version``, ``complete`` (true only once
  the run finished), plus ``x_lower, x_upper`` (per-model boxes) and ``status``;
* group ``plant``, only with the nonlinear four-tank plant - rows aligned with ``t``:
  ``h`` levels (m), ``q`` saturated pump flows and ``q_out`` tank outflows (input unit,
  attribute ``flow_unit``); attributes ``h_ref, q_ref, q_max``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from mmctl import __version__
from mmctl.core.controller import ControllerStep

FINE_FIELDS = ("t", "x", "u", "u0", "u1", "s", "phi", "alpha")
PLANT_FIELDS = ("h", "q", "q_out")
STR = h5py.string_dtype("utf-8")


class TraceWriter:
    """Implements the simulator's Recorder protocol on an HDF5 file.

    Rows are buffered and appended in chunks of ``chunk`` rows, so memory stays bounded
    whatever the duration.
    """

    def __init__(self, path: str | Path, *, n: int, m: int, N: int, Np: int, config_yaml: str,
                 attrs: dict | None = None, chunk: int = 8192, plant: dict | None = None) -> None:
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self._f = h5py.File(self.partial, "w")
        f = self._f
        f.attrs["config"] = config_yaml
        f.attrs["mmctl_version"] = __version__
        f.attrs["complete"] = False
        f.attrs["status"] = "running"
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
        self._chunk = chunk
        shapes = {"t": (), "x": (n,), "u": (m,), "u0": (m,), "u1": (m,), "s": (m,),
                  "phi": (m,), "alpha": ()}
        for name, shape in shapes.items():
            dtype = np.int16 if name == "alpha" else np.float64
            f.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                             chunks=(chunk, *shape))
        self._fields = {k: k for k in FINE_FIELDS}
        if plant is not None:  # physical levels and flows of the nonlinear plant
            gp = f.create_group("plant")
            for k, v in plant.items():
                gp.attrs[k] = v
            for name, shape in (("h", (n,)), ("q", (m,)), ("q_out", (n,))):
                gp.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape),
                                  dtype=np.float64, chunks=(chunk, *shape))
                self._fields[name] = f"plant/{name}"
        g = f.create_group("mpc")
        mshapes = {"t": ((), float), "x": ((n,), float), "u0": ((m,), float),
                   "U": ((m * Np,), float), "mu": ((N,), float), "J": ((), float),
                   "J_models": ((N,), float), "V": ((), float), "gap": ((), float),
                   "status": ((), STR), "qp_status": ((), STR), "rung": ((), STR),
                   "slack": ((), float),
                   "iterations": ((), np.int32), "mu_iterations": ((), np.int32),
                   "solve_time": ((), float), "mu_time": ((), float), "qp_time": ((), float)}
        for name, (shape, dtype) in mshapes.items():
            g.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                             chunks=(256, *shape))
        self._fine: dict[str, list[np.ndarray]] = {k: [] for k in self._fields}
        self._fine_rows = 0
        self._mpc: dict[str, list] = {k: [] for k in mshapes}

    # Recorder protocol ------------------------------------------------------------------
    def fine(self, block: dict[str, np.ndarray]) -> None:
        for k in self._fields:
            self._fine[k].append(np.asarray(block[k]))
        self._fine_rows += len(block["t"])
        if self._fine_rows >= self._chunk:
            self._flush_fine()

    def sample(self, t: float, x: np.ndarray, step: ControllerStep) -> None:
        row = {"t": t, "x": x, "u0": step.u0, "U": step.U, "mu": step.mu, "J": step.J,
               "J_models": step.J_models, "V": step.V, "gap": step.gap,
               "status": step.status, "qp_status": step.qp_status, "rung": step.rung,
               "slack": step.slack,
               "iterations": step.iterations, "mu_iterations": step.mu_iterations,
               "solve_time": step.solve_time, "mu_time": step.mu_time,
               "qp_time": step.qp_time}
        for k, v in row.items():
            self._mpc[k].append(v)
        if len(self._mpc["t"]) >= 256:
            self._flush_mpc()

    # ------------------------------------------------------------------------------------
    def set_attrs(self, **attrs: object) -> None:
        for k, v in attrs.items():
            self._f.attrs[k] = v
        g = self._f["mpc"]
        for k in ("u0_lower", "u0_upper"):
            if k in attrs:
                g.attrs[k] = attrs[k]

    def _append(self, ds: h5py.Dataset, data: np.ndarray) -> None:
        start = ds.shape[0]
        ds.resize(start + len(data), axis=0)
        ds[start:] = data

    def _flush_fine(self) -> None:
        if not self._fine_rows:
            return
        for k, where in self._fields.items():
            self._append(self._f[where], np.concatenate(self._fine[k]))
            self._fine[k] = []
        self._fine_rows = 0
        self._f.flush()  # what is on disk stays readable if the process is killed

    def _flush_mpc(self) -> None:
        if not self._mpc["t"]:
            return
        g = self._f["mpc"]
        for k, rows in self._mpc.items():
            if k in ("status", "qp_status", "rung"):
                data = np.array(rows, dtype=object)
            else:
                data = np.array(rows)
            self._append(g[k], data)
            self._mpc[k] = []

    def close(self, complete: bool, status: str = "complete") -> Path:
        """Flush, mark and close. Only a complete trace is renamed to its final name."""
        self._flush_fine()
        self._flush_mpc()
        self._f.attrs["complete"] = bool(complete)
        self._f.attrs["status"] = status
        self._f.flush()
        self._f.close()
        if complete:
            os.replace(self.partial, self.path)
            return self.path
        return self.partial


@dataclass
class Trace:
    """A trace read back into memory: what the figures and metrics are drawn from."""

    data: dict[str, np.ndarray]
    mpc: dict[str, np.ndarray]
    attrs: dict
    mpc_attrs: dict
    plant_attrs: dict = field(default_factory=dict)

    @property
    def nonlinear(self) -> bool:
        """Whether the trace holds the levels and flows of the nonlinear plant."""
        return "h" in self.data

    def __getitem__(self, key: str) -> np.ndarray:
        return self.data[key]


def read_trace(path: str | Path) -> Trace:
    path = Path(path)
    with h5py.File(path, "r") as f:
        data = {k: f[k][()] for k in FINE_FIELDS if k in f}
        plant_attrs = {}
        if "plant" in f:
            data.update({k: f["plant"][k][()] for k in PLANT_FIELDS if k in f["plant"]})
            plant_attrs = {k: _attr(v) for k, v in f["plant"].attrs.items()}
        mpc = {}
        for k, ds in f["mpc"].items():
            v = ds[()]
            if ds.dtype.kind == "O":
                v = np.array([x.decode() if isinstance(x, bytes) else x for x in v])
            mpc[k] = v
        attrs = {k: _attr(v) for k, v in f.attrs.items()}
        mpc_attrs = {k: _attr(v) for k, v in f["mpc"].attrs.items()}
    return Trace(data, mpc, attrs, mpc_attrs, plant_attrs)


def _attr(v: object) -> object:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.bool_):
        return bool(v)
    return v
