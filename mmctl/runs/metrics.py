"""The run metrics, defined once: summary.json keys, summary.csv columns, the compare table and
the line ``mmctl run`` prints are all derived from :data:`RUN_METRICS` (in this order)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from mmctl.status import final_to_initial, norm

if TYPE_CHECKING:  # kept light: sweep and the CLI import this module at start-up
    from mmctl.core.simulate import SimulationResult


def _norm(x) -> float:

    return norm(x)


def _ratio(r: SimulationResult) -> float | None:
    """||x(T)|| / ||x0|| (None when x0 = 0): :func:`mmctl.status.final_to_initial`, which the
    status decides ``not_regulated`` on."""

    return final_to_initial(r)


def _max_abs_s(r: SimulationResult) -> float | None:
    """max |s_i|: only with an ISM (without one s is no sliding variable: None)."""
    return r.max_abs_s if r.ism_enabled else None


@dataclass(frozen=True)
class Metric:
    """One metric of a run.

    name: key in summary.json and column of summary.csv; description: what it measures (and
    its unit); value: its value from the :class:`SimulationResult`; label, fmt: header and
    format in compare's table (None: not in the table); cli, cli_fmt: label and format in the
    line ``mmctl run`` prints (None: not printed).
    """

    name: str
    description: str
    value: Callable[[SimulationResult], float | None]
    label: str | None = None
    fmt: str = "{:.4g}"
    cli: str | None = None
    cli_fmt: str = ".3g"


RUN_METRICS: tuple[Metric, ...] = (
    Metric("ise", "int ||x||^2 dt over every fine step", lambda r: r.ise,
           "ISE", "{:.4g}", "ISE", ".4e"),
    Metric("max_state_violation", "max violation of the active model's state box",
           lambda r: r.max_violation, "max violation", "{:.3g}", "max state violation", ".2e"),
    Metric("max_state_violation_all_models", "max violation of every model's box (intersection)",
           lambda r: r.max_violation_all, "max violation (all boxes)", "{:.3g}"),
    Metric("max_state_excess", "max over every fine step of the active model's box violation "
           "beyond x0's own violation of that box (per component; 0: never further out)",
           lambda r: r.max_box_excess),
    Metric("state_excess_at", "time (s) of that maximum (None: x never went further out)",
           lambda r: r.box_excess_at),
    Metric("max_abs_s", "max |s_i| over every fine step (None without an ISM: no sliding "
           "variable)", _max_abs_s, "max abs(s)", "{:.3g}", "max |s|", ".2e"),
    Metric("max_input_violation", "max violation of the input box U by u = u0 + u1",
           lambda r: r.max_input_violation, "max input violation", "{:.3g}",
           "max input violation", ".2e"),
    Metric("input_effort", "int ||u0 + u1||^2 dt", lambda r: r.input_effort,
           "input effort", "{:.4g}"),
    Metric("input_effort_u0", "int ||u0||^2 dt (the MPC's share)", lambda r: r.input_effort_u0,
           "effort of u0", "{:.4g}"),
    Metric("final_norm_x", "||x|| at the end of the run",
           lambda r: _norm(r.x_final), "final norm(x)", "{:.3g}",
           "final |x|", ".3e"),
    Metric("final_to_initial", "||x(T)|| / ||x0|| (None when x0 = 0)", _ratio,
           "final/initial", "{:.3g}", "final/initial", ".3g"),
    Metric("settling_time", "first time (s) after which ||x|| <= simulation.regulation.settle "
           "||x0|| up to the end, over every fine step (None: not settled, or x0 = 0)",
           lambda r: r.settling_time, "settling time [s]", "{:.4g}"),
    Metric("sliding_mode_lost_at", "time (s) the sliding mode was lost (None: never)",
           lambda r: r.sliding_lost_at),
    Metric("max_norm_phi", "max ||phi||_2 of the applied matched disturbance over every fine "
           "step (input unit)", lambda r: r.max_norm_phi),
    Metric("a2_margin", "max over every fine step of ||phi|| - (gamma ||x|| + delta): "
           "Assumption A2 held iff <= 0", lambda r: r.a2_margin),
)


def metric_values(result: SimulationResult) -> dict[str, float | None]:
    """{name: value} of every run metric, in :data:`RUN_METRICS` order."""
    return {m.name: m.value(result) for m in RUN_METRICS}
