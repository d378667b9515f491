"""What a run says about itself: summary.json (:func:`build_summary`) and its typed view
(:class:`RunRecord`: status, warnings, metrics). No I/O: ``mmctl.simulate`` returns a summary,
the run pipeline writes it (:func:`mmctl._io.write_json`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from mmctl._version import __version__
from mmctl.config import Config
from mmctl.core.settings import sliding_loss_threshold
from mmctl.errors import Interrupted, signal_name
from mmctl.runs.metrics import RUN_METRICS, metric_values
from mmctl.status import RunStatus, assess, status_reasons

if TYPE_CHECKING:  # pragma: no cover
    from mmctl.build import Experiment
    from mmctl.core.simulate import SimulationResult


@dataclass
class RunRecord:
    """The outcome of one run: its status, its warnings, its metrics and the whole summary.

    Attributes
    ----------
    status
        The run's :class:`~mmctl.status.RunStatus`.
    warnings
        ``{"code", "message"}`` each, in the order they were raised (docs/status.md).
    metrics
        {name: value} of every metric of :data:`~mmctl.runs.metrics.RUN_METRICS`, in that
        order (None where undefined).
    summary
        The mapping summary.json holds (status, warnings, metrics, timings, provenance); the
        lists of ``warnings`` and ``summary["warnings"]`` are one list.
    """

    status: RunStatus
    warnings: list[dict]
    metrics: dict[str, float | None]
    summary: dict

    @classmethod
    def from_summary(cls, summary: dict) -> RunRecord:
        """The record of a summary (as :func:`build_summary` made it, or summary.json held).

        Parameters
        ----------
        summary
            A finished run's summary (metrics present), or a stopped run's (metrics None).

        Returns
        -------
        RunRecord
            A view of ``summary``, not a copy.
        """
        warnings = summary.setdefault("warnings", [])
        return cls(RunStatus(summary["status"]), warnings,
                   {m.name: summary.get(m.name) for m in RUN_METRICS}, summary)


def build_summary(cfg: Config, exp: Experiment, result: SimulationResult, *, prov: dict,
                  import_time: float = 0.0, design_time: float = 0.0,
                  write_time: float = 0.0) -> dict:
    """The summary of a finished (or diverged) run, as summary.json holds it.

    Parameters
    ----------
    cfg
        The configuration that ran.
    exp
        Its experiment (:func:`mmctl.build.build`): the ISM, the fine step, the regulation
        settings and the bound of Assumption A2 that the status is decided with.
    result
        The simulation's result.
    prov
        The provenance (:func:`mmctl.runs.provenance.provenance`).
    import_time, design_time, write_time
        Timings (s): loading the numerical stack, designing the controller, closing the trace.

    Returns
    -------
    dict
        The status and warnings (:func:`mmctl.status.assess`), the metrics of the closed loop,
        the sample counts, the timings, the uncertainty realised and the provenance.
    """
    threshold = sliding_loss_threshold(exp.ism, exp.sim.step)
    status, warnings = assess(result, sliding_threshold=threshold,
                              regulation=exp.sim.regulation, bound=exp.bound)
    return {
        "name": cfg.name,
        "status": status,
        "status_reasons": status_reasons(status, warnings),
        "mmctl_version": __version__,
        "controller": cfg.cfg.controller.kind,
        "plant": "nonlinear" if cfg.simulated_plant is not None else "linear",
        **metric_values(result),
        "sliding_loss_threshold": threshold,
        "status_counts": result.status_counts,
        "samples": result.samples,
        "failed_samples": result.status_counts.get("failed", 0),
        "fallback_samples": result.status_counts.get("fallback", 0),
        "retried_samples": result.status_counts.get("retried", 0),
        "fine_steps": result.fine_steps,
        "diverged_at": result.diverged_at,
        "warnings": warnings,
        "import_time": import_time,
        "design_time": design_time,
        "controller_time": result.controller_time,
        "fine_time": result.fine_time,
        "time_per_sample": result.controller_time / max(result.samples, 1),
        "time_per_fine_step": result.fine_time / max(result.fine_steps, 1),
        "write_time": write_time,
        "kernel": result.extra.get("kernel"),
        "jit_time": result.extra.get("jit_time"),
        "uncertainty": uncertainty_summary(cfg, exp, result),
        "provenance": prov,
    }


def stopped_summary(cfg: Config, exc: BaseException, prov: dict) -> dict:
    """The summary of a run that stopped before its end.

    Parameters
    ----------
    cfg
        The configuration that ran.
    exc
        What stopped it: a signal (:class:`~mmctl.errors.Interrupted`, KeyboardInterrupt:
        status ``interrupted``, a sweep's ``--resume`` reruns it) or an error (``failed``).
    prov
        The provenance.

    Returns
    -------
    dict
        ``name``, ``status``, ``error`` (the signal's name or the error's message), one
        ``interrupted``/``run_failed`` warning, ``provenance``, ``mmctl_version``.
    """
    interrupted = isinstance(exc, (KeyboardInterrupt, Interrupted))
    status = RunStatus.INTERRUPTED if interrupted else RunStatus.FAILED
    error = signal_name(exc) if interrupted else \
        (str(exc) or type(exc).__name__)
    return {"name": cfg.name, "status": status.value, "error": error,
            "warnings": [{"code": "interrupted" if interrupted else "run_failed",
                          "message": f"the run stopped before its end: {error}"}],
            "provenance": prov, "mmctl_version": __version__}


def uncertainty_summary(cfg: Config, exp: Experiment, result: SimulationResult) -> dict:
    """summary.json's ``uncertainty``.

    Parameters
    ----------
    cfg
        The configuration that ran.
    exp
        What was built of it (the drawn schedule and mismatch).
    result
        The simulation's result.

    Returns
    -------
    dict
        The seed the random elements were drawn from, the bound of Assumption A2 and how the
        applied phi met it (over every fine step), and what was realised of each element (the
        noise, the switching signal, the mismatch norms).
    """
    c = cfg.cfg
    d = c.disturbance
    out: dict = {
        "seed": c.seed,
        "random_elements": cfg.random_elements(),
        "gamma": d.gamma if d is not None else 0.0,
        "delta": d.delta if d is not None else 0.0,
        "max_norm_phi": result.max_norm_phi,
        "a2_margin": result.a2_margin,
        "a2_holds": bool(result.a2_margin <= 0.0),  # False for a NaN margin (phi not finite)
        "phi_nonfinite_steps": result.phi_nonfinite_steps,
        "state_dependent": cfg.state_dependent,
        "unmatched": bool(cfg.unmatched),
    }
    if cfg.noise is not None:
        nz = cfg.noise
        out["noise"] = {"kind": nz.kind, "std": nz.std, "amplitude": nz.amplitude,
                        "bandwidth": nz.bandwidth, "dwell": nz.dwell,
                        "clip_to_delta": nz.clip_to_delta,
                        "clipped_steps": result.clipped_steps}
    if exp.switching_random:
        out["switching"] = {"times": exp.schedule.times.tolist(),
                            "models": (exp.schedule.models + 1).tolist()}
    if exp.A_true is not None:
        out["mismatch"] = {"source": "plant.mismatch" if c.plant.mismatch is not None
                           else "plant.true_A",
                           "relative": c.plant.mismatch.relative if c.plant.mismatch else None,
                           "realised_relative": exp.mismatch_relative.tolist()}
    return out
