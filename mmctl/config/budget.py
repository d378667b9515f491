"""The cost of a configuration's controller design, estimated before anything is built, and
its budget (:data:`~mmctl.config.schema.MAX_DESIGN_BYTES`,
:data:`~mmctl.config.schema.MAX_DESIGN_FLOPS`): :func:`mmctl.config.validate` refuses a
configuration beyond it, so ``validate``, ``run``, ``info``, a sweep and ``mmctl.simulate``
never start a design that would take gigabytes or hours (issue 20, item 11).

The design (:func:`mmctl.core.controller.design`) condenses each of the N models over the
horizon: with nu = m Np moves and ne extended states ((n - m) N + m reduced, n N full) it
holds, per model, the Hessian H (nu x nu) and the stacked predictions Gam, Phi (Np n rows),
and the controller stacks the N models' constraints; each of the Np steps of condensing
multiplies nu x ne and nu x m blocks into nu x nu ones. Measured (n = m = 50, N = 4, Np =
10, 20, 30: 130, 507, 1131 MB above the interpreter) the peak memory is 8 times the bytes
of H and of the stacked predictions, 8 N nu (Np n + nu); the multiply-adds are about
N Np nu^2 (2 ne + 6 m) (docs/performance.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from mmctl.config.schema import MAX_DESIGN_BYTES, MAX_DESIGN_FLOPS
from mmctl.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from mmctl.config.resolved import Config

MEMORY_FACTOR = 8  # the measured peak / the bytes of H and the stacked predictions


@dataclass(frozen=True)
class DesignEstimate:
    """The estimated peak memory (bytes) and multiply-adds (flops) of a controller design."""

    bytes: int
    flops: int


def design_estimate(cfg: Config) -> DesignEstimate:
    """The cost of designing ``cfg``'s controller (see the module's docstring).

    Parameters
    ----------
    cfg
        A configuration (its dimensions n, m, N and its ``mpc`` section).

    Returns
    -------
    DesignEstimate
        Peak memory and multiply-adds, from the dimensions alone (nothing is built).
    """
    n, m, N = cfg.n, cfg.m, cfg.N
    Np = cfg.cfg.mpc.Np
    nu = m * Np
    ne = n * N if cfg.cfg.mpc.formulation == "full" else (n - m) * N + m
    size = MEMORY_FACTOR * 8 * N * nu * (Np * n + nu)
    flops = N * Np * nu * nu * (2 * ne + 6 * m)
    return DesignEstimate(int(size), int(flops))


def check_design_budget(cfg: Config) -> DesignEstimate:
    """Refuse a configuration whose design exceeds the budget, before it is built.

    Raises
    ------
    ConfigError
        On ``mpc.Np`` (the key that sets nu and the horizon), with the estimate, the
        dimensions and the budget.
    """
    est = design_estimate(cfg)
    if est.bytes > MAX_DESIGN_BYTES or est.flops > MAX_DESIGN_FLOPS:
        raise ConfigError(
            "mpc.Np", f"a controller design within MAX_DESIGN_BYTES = {MAX_DESIGN_BYTES / 1e9:g} "
            f"GB of memory and MAX_DESIGN_FLOPS = {MAX_DESIGN_FLOPS:.0e} multiply-adds (about a "
            f"minute; n = {cfg.n}, m = {cfg.m}, N = {cfg.N}: lower mpc.Np, or use fewer models "
            "or states)", f"mpc.Np = {cfg.cfg.mpc.Np}: an estimated design of "
            f"{est.bytes / 1e9:.3g} GB and {est.flops:.2e} multiply-adds")
    return est
