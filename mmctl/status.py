"""The run status, owned here: the words, how a summary.csv cell is read back, and the
decision of a finished simulation's status and warnings (docs/status.md is the reference).

A run's status is one :class:`RunStatus`. summary.json holds its value; a summary.csv cell
may say more (``diverged at t = 25.3``, ``failed: ConfigError: ...``, ``not run``), and
:func:`classify` reads such a cell back. :func:`assess` decides the status of a finished (or
diverged) simulation from its metrics. This module imports only numpy and the core's settings:
any layer may use it (the figures mark runs by status too).
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from mmctl.core.settings import SLIDING_LOSS_RULE, RegulationSettings


class RunStatus(str, Enum):
    """The status of a run (the first word a user reads).

    ``ok``: it regulated, as the paper's assumptions promise; ``degraded``: it finished, but
    a :data:`DEGRADING` warning was raised; ``diverged``: the state or input left the
    divergence bound (the trace stops there); ``interrupted``: a signal stopped it;
    ``failed``: it could not run or stopped on an error; ``not_run``: a sweep's run that never
    started (summary.csv writes ``not run``).
    """

    OK = "ok"
    DEGRADED = "degraded"
    DIVERGED = "diverged"
    INTERRUPTED = "interrupted"
    FAILED = "failed"
    NOT_RUN = "not_run"

    def __str__(self) -> str:
        return self.value


#: the statuses of a run that ended with results (summary.json written, metrics defined)
FINISHED: tuple[RunStatus, ...] = (RunStatus.OK, RunStatus.DEGRADED, RunStatus.DIVERGED)
#: the classes summary.csv's statuses fall into (ensemble statistics, figures)
STATUS_CLASSES: tuple[str, ...] = ("ok", "degraded", "diverged", "failed", "not_run")


def classify(status: str) -> str:
    """The class of a summary.csv status: ``ok``, ``degraded``, ``diverged`` (``diverged at t =
    ...``), ``not_run`` (``not run``) or ``failed`` (``failed: ...``, ``interrupted``,
    ``invalid config: ...``)."""
    if status in ("ok", "degraded"):
        return status
    if status.startswith("diverged"):
        return "diverged"
    if status == "not run":
        return "not_run"
    return "failed"


def has_results(status: str) -> bool:
    """Whether a run of this summary.csv status produced metrics (ok, degraded, diverged)."""
    return classify(status) in FINISHED


INPUT_TOL = 1e-6  # u = u0 + u1 may leave U by this much (solver tolerance) before it counts


# the warning codes that make a finished run ``degraded`` (``diverged`` overrides them); every
# other code only warns (docs/status.md)
DEGRADING = ("phi_not_finite", "samples_failed", "samples_fallback", "input_left_U",
             "sliding_mode_lost", "state_constraints_violated", "not_regulated")
#: the codes that say why a run diverged, beside ``diverged`` (status_reasons lists them first)
DIVERGING = ("phi_not_finite",)


# (the MPC samples' status, the warning code, what those samples did), in the order they warn
SAMPLE_WARNINGS = (
    ("failed", "samples_failed",
     "failed (no plan: the last input was held; see mpc/status and mpc/rung in traces.h5)"),
    ("fallback", "samples_fallback",
     "used the fallback ladder (the shifted previous plan; see mpc/rung in traces.h5)"),
    ("retried", "samples_retried",
     "were solved by the retry after a failed first solve (mpc/rung = retry in traces.h5)"),
    ("softened", "samples_softened",
     "were softened (the state constraints were relaxed; the slack is in mpc/slack of traces.h5)"),
)


def status_reasons(status: str, warnings: list[dict]) -> list[str]:
    """The warning codes that made a run ``status`` (empty for ``ok``): ``diverged`` for a
    diverged run, else the :data:`DEGRADING` codes among ``warnings``, in their order; for a
    run that stopped (``interrupted``, ``failed``) its ``interrupted``/``run_failed`` code.
    A diverged run whose phi was not finite says so first: ``phi_not_finite, diverged``
    (the cause, then what followed). summary.csv's and compare's ``why`` column."""
    codes = [w.get("code", "") for w in warnings if isinstance(w, dict)]
    if status == "ok":
        return []
    if status == "diverged":
        return [c for c in codes if c in DIVERGING] + ["diverged"]
    if status == "degraded":
        return [c for c in codes if c in DEGRADING]
    return [c for c in codes if c in ("interrupted", "run_failed")] or [status]


def assess(result, *, sliding_threshold: float, input_tol: float = INPUT_TOL,
           regulation: RegulationSettings | None = None,
           bound: tuple[float, float] = (0.0, 0.0)) -> tuple[str, list[dict]]:
    """The truthful status of a finished (or diverged) simulation and its warnings.

    ``diverged`` when the state or input left the divergence bound; otherwise ``degraded``
    when any warning of :data:`DEGRADING` is raised: an MPC sample ``failed`` or ``fallback``;
    u = u0 + u1 left U by more than ``input_tol`` at some fine step; the sliding mode was lost
    (max |s_i| above ``sliding_threshold``); the state left the active model's box by more
    than ``regulation.box_tol`` beyond x0's own violation of that box
    (``state_constraints_violated``); ||x(T)|| > ``regulation.fraction`` ||x0||
    (``not_regulated``). Else ``ok``. ``softened`` and ``retried`` samples and a violated
    Assumption A2 (``bound`` = (gamma, delta) declared and a2_margin > 0) only warn. Each
    warning is {"code": ..., "message": ...}; docs/status.md is the reference.
    """
    reg = regulation or RegulationSettings()
    counts = result.status_counts
    k = result.samples
    warnings: list[dict] = []

    def warn(code: str, message: str) -> None:
        warnings.append({"code": code, "message": message})

    diverged = result.status == "diverged"
    bad_phi = int(getattr(result, "phi_nonfinite_steps", 0) or 0)
    if bad_phi:
        at = result.phi_nonfinite_at
        warn("phi_not_finite", f"the matched disturbance phi (disturbance.expr plus noise) was "
             f"not finite (NaN or infinite) at {bad_phi} fine step(s), first at t = {at:g} s: "
             "Assumption A2 cannot hold and max_norm_phi, a2_margin are undefined (null)")
    if diverged:
        warn("diverged", f"the run diverged at t = {result.diverged_at:g} s (state or input "
             "beyond simulation.divergence_bound or not finite); the trace stops there")
    for sample_status, code, what in SAMPLE_WARNINGS:
        if counts.get(sample_status, 0):
            warn(code, f"{counts[sample_status]} of {k} MPC samples {what}")
    viol = result.max_input_violation
    if not viol <= input_tol:  # also NaN
        warn("input_left_U", f"the applied input u = u0 + u1 left the box U (mpc.u_bounds) by "
             f"up to {viol:.3g} (tolerance {input_tol:g})")
    if result.sliding_lost_at is not None:
        warn("sliding_mode_lost", f"the sliding mode was lost at t = {result.sliding_lost_at:g} "
             f"s: max |s| = {result.max_abs_s:.3g} exceeds {SLIDING_LOSS_RULE} = "
             f"{sliding_threshold:.3g}")
    excess = result.max_box_excess
    if not excess <= reg.box_tol:  # also NaN
        at = result.box_excess_at
        when = f" at t = {at:g} s" if at is not None else ""
        warn("state_constraints_violated", f"the state left the active model's box "
             f"(mpc.x_bounds) by up to {excess:.3g}{when} beyond x0's own violation of that box "
             f"(max state violation {result.max_violation:.3g}; tolerance "
             f"simulation.regulation.box_tol = {reg.box_tol:g})")
    ratio = final_to_initial(result)
    if not diverged and ratio is not None and not ratio <= reg.fraction:
        warn("not_regulated", f"the state was not regulated: ||x(T)|| = "
             f"{norm(result.x_final):.3g} is {ratio:.3g} x ||x0|| = "
             f"{result.norm_x0:.3g}, above simulation.regulation.fraction = {reg.fraction:g}")
    gamma, delta = bound
    if (gamma > 0 or delta > 0) and not bad_phi and result.a2_margin > 0:
        warn("assumption_a2_violated", f"Assumption A2 did not hold: max over the fine steps of "
             f"||phi|| - (gamma ||x|| + delta) = {result.a2_margin:.3g} > 0 (max ||phi|| = "
             f"{result.max_norm_phi:.3g}; disturbance.gamma = {gamma:g}, disturbance.delta = "
             f"{delta:g}); the ISM's guarantees assume it")
    if diverged:
        return "diverged", warnings
    degraded = any(w["code"] in DEGRADING for w in warnings)
    return ("degraded" if degraded else "ok"), warnings


def final_to_initial(result) -> float | None:
    """||x(T)|| / ||x0|| of a simulation result (None when x0 = 0)."""
    if not result.norm_x0 > 0:
        return None
    return norm(result.x_final) / result.norm_x0


def norm(x) -> float:
    """||x||_2 without numpy's overflow warning: a diverged state (entries near 1e300) has an
    infinite norm (its ratio is then infinite, and the summary writes null), not a
    RuntimeWarning on stderr."""
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.linalg.norm(x))


