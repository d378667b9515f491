"""HDF5 traces: streamed in chunks to ``traces.h5.partial``, renamed to ``traces.h5`` when done.

Layout (a contract other tools rely on; every dataset, unit and attribute is listed in
docs/trace-format.md, and declared once, as data, in :mod:`mmctl.trace.schema`):

* root datasets ``t, x, u, u0, u1, s, phi, alpha`` - the recorded fine steps; ``d`` (the
  unmatched disturbance) only with ``disturbance.unmatched`` (:data:`OPTIONAL_SIGNALS`);
* group ``mpc`` - one row per sample: ``t, x`` and one dataset per field of
  :class:`~mmctl.core.controller.ControllerStep` (``u0, U, mu, J, J_models, V, gap, ...``);
  attributes ``u0_lower, u0_upper``;
* root attributes ``format_version`` (2; a trace without it is version 1), ``config``
  (resolved YAML), ``mmctl_version``, ``complete`` (true only once the run finished),
  ``status``, ``state_unit``, ``input_unit``, plus ``x_lower, x_upper`` (per-model boxes),
  ``u_lower, u_upper``, ``u0_lower, u0_upper``, ``seed`` ...;
* group ``plant``, only with a simulated plant (the nonlinear four-tank) - rows aligned with
  ``t``: the plant's own signals (:data:`~mmctl.trace.schema.PLANTS`; the four-tank's ``h``
  levels (m), ``q`` saturated pump flows and ``q_out`` tank outflows, in the input unit);
  attributes ``h_ref, q_ref, q_max, flow_unit, h_unit``.

Format 2 adds: ``units`` and ``description`` on every dataset, HDF5 dimension scales (``t`` is
the coordinate of the root signals and ``mpc/t`` of the mpc ones; index coordinates ``state``,
``input``, ``model`` (1-based) and ``horizon_input`` at the root), so that
``xarray.open_dataset(path, engine="h5netcdf"[, group="mpc"])`` reads it with coordinates.

Modules: :mod:`~mmctl.trace.schema` (the tables), :mod:`~mmctl.trace.writer`
(:class:`TraceWriter`), :mod:`~mmctl.trace.reader` (:func:`read_trace`, :func:`open_trace`),
:mod:`~mmctl.trace.model` (:class:`Trace`, the one in-memory form of a trace, read from a file
or built from an in-memory run by :meth:`Trace.from_memory`; the figures draw from it).
"""

from mmctl.trace.model import Trace, require_extra
from mmctl.trace.reader import open_trace, read_trace
from mmctl.trace.schema import (
    COORDS,
    FINE_SIGNALS,
    FORMAT_VERSION,
    MPC_SIGNALS,
    OPTIONAL_SIGNALS,
    PLANTS,
    config_attrs,
    config_plant_attrs,
    config_signals,
)
from mmctl.trace.writer import MPC_CHUNK, UNCLEAN, TraceWriter

__all__ = [
    "COORDS", "FINE_SIGNALS", "FORMAT_VERSION", "MPC_CHUNK", "MPC_SIGNALS", "OPTIONAL_SIGNALS",
    "PLANTS", "UNCLEAN", "Trace", "TraceWriter", "config_attrs", "config_plant_attrs",
    "config_signals", "open_trace", "read_trace", "require_extra",
]
