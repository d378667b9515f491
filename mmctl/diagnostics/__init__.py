"""Design linter: derived values and findings of a validated configuration (no I/O, no printing).

:func:`diagnose` returns the values ``mmctl info`` prints (:class:`Diagnostics`: dimensions,
Proposition 2, the disturbance bound, U and U0, x0 against the state boxes, time constants, the
nonlinear plant's drift) and a list of :class:`Finding` (codes in :data:`CODES`): ``error``
(``mmctl run`` would refuse the configuration) or ``warning`` (it runs, but an assumption of
the paper does not hold).

The checks by topic: :mod:`~mmctl.diagnostics.design` (the controller design, exactly as
``mmctl run`` does it with ``build(cfg).controller()``, so that ``mmctl validate`` refuses
exactly what ``run`` refuses, then names the model; identical prediction models),
:mod:`~mmctl.diagnostics.proposition2` (the ISM gain, offset and cap),
:mod:`~mmctl.diagnostics.disturbance` (Assumption A2 and the uncertainty),
:mod:`~mmctl.diagnostics.boxes` (U0, x0 and the unstable modes);
:mod:`~mmctl.diagnostics.findings` holds :class:`Finding` and :data:`CODES`,
:mod:`~mmctl.diagnostics.info` the derived values. The check of B
(:func:`mmctl.core.checks.input_matrix_problem`) is made by :func:`mmctl.config.validate`, when
any command loads the configuration, before any factorisation can fail.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mmctl.build import build, sup_disturbance_norm
from mmctl.config import uses_ism
from mmctl.core.ism import left_inverse
from mmctl.diagnostics.boxes import input_box_findings, mode_checks, unrecoverable_findings, x0_box_findings
from mmctl.diagnostics.design import design_findings, same_dynamics
from mmctl.diagnostics.disturbance import delta_findings, nonfinite_findings, uncertainty
from mmctl.diagnostics.findings import CODES, Finding, Severity
from mmctl.diagnostics.info import (
    Diagnostics,
    ModeCheck,
    TankInfo,
    UncertaintyInfo,
    info_record,
    plant_info,
)
from mmctl.diagnostics.proposition2 import (
    prop2_zero_verdict,
    proposition2,
    proposition2_findings,
    region_text,
)

if TYPE_CHECKING:
    from mmctl.config import Config

__all__ = ["CODES", "Diagnostics", "Finding", "ModeCheck", "Severity", "TankInfo",
           "UncertaintyInfo", "diagnose", "info_record", "prop2_zero_verdict", "region_text"]


def diagnose(cfg: Config) -> Diagnostics:
    """Derived values and findings of a configuration.

    Parameters
    ----------
    cfg : Config
        A configuration validated by :func:`mmctl.config.validate`.

    Returns
    -------
    Diagnostics
        The derived values ``mmctl info`` prints and the findings, in the order ``validate``
        prints them: the design, Proposition 2 (with an ISM in use), the disturbance, the
        input boxes, identical prediction models, x0 against the state boxes and the unstable
        modes.
    """
    c = cfg.cfg
    N, n, m = cfg.N, cfg.n, cfg.m
    kind = c.controller.kind
    ism_active = bool(c.ism.enabled and uses_ism(kind))

    sv = np.linalg.svd(cfg.B, compute_uv=False)
    Bplus = left_inverse(cfg.B)
    p2 = proposition2(cfg, Bplus)
    gamma, delta, g2, nx0 = p2.gamma, p2.delta, p2.tight, p2.norm_x0
    max_bpa = g2 - gamma

    exp = build(cfg)
    horizon = min(exp.sim.duration, 100.0)  # of the sampled phi
    sup = sup_disturbance_norm(exp, horizon) if c.disturbance and c.disturbance.expr else None

    design_ok, findings = design_findings(cfg, exp)
    if ism_active:  # (a sup that is not finite is said by disturbance-nonfinite)
        findings += proposition2_findings(p2, sup if sup is None or np.isfinite(sup) else None)
    findings += delta_findings(cfg, exp, sup, delta, horizon)
    unc, found = uncertainty(cfg, exp, ism_active=ism_active, gamma=gamma, Bplus=Bplus,
                             max_bpa=max_bpa, horizon=horizon)
    findings += nonfinite_findings(exp, sup, unc.phi_state_gain, horizon)
    findings += found
    u0_key, u0_inside, found = input_box_findings(cfg, ism_active=ism_active,
                                                  beta_max=p2.beta_max)
    findings += found
    same, found = same_dynamics(cfg, Bplus)
    findings += found
    outside, found = x0_box_findings(cfg)
    findings += found
    checks = mode_checks(cfg, exp, ism_active=ism_active, u0_key=u0_key)
    findings += unrecoverable_findings(checks)
    findings += [Finding(code, key, msg, "warning")  # the plant kind's own (equilibria)
                 for code, key, msg in cfg.plant_kind.findings(cfg.plant_spec)]

    tcs, eigs, tank = plant_info(cfg)
    K = exp.sim.steps_per_sample
    return Diagnostics(
        name=cfg.name, n=n, m=m, N=N, full_dim=n * N, reduced_dim=(n - m) * N + m,
        controller_kind=kind, ism_enabled=c.ism.enabled, ism_active=ism_active,
        gain=p2.gain, offset=p2.offset, beta_max=p2.beta_max, gamma=gamma, delta=delta,
        B_singular_values=sv, B_condition=float(sv[0] / sv[-1]),
        Bplus_norm=float(np.linalg.norm(Bplus, 2)),
        max_A_norm=float(max(np.linalg.norm(Ai, 2) for Ai in cfg.A)), max_BplusA_norm=max_bpa,
        prop2_gain=g2, prop2_gain_paper=p2.paper,
        norm_x0=nx0, beta_x0=p2.gain * nx0 + p2.offset,
        beta_required_x0=g2 * nx0 + delta, prop2_region=p2.region,
        prop2_at_zero=p2.zero != "fails", prop2_zero=p2.zero,
        sup_phi=sup, phi_horizon=None if sup is None else horizon,
        u_lower=cfg.u_lower, u_upper=cfg.u_upper, u0_lower=cfg.u0_lower, u0_upper=cfg.u0_upper,
        u0_source=cfg.u0_source, u0_key=u0_key, u0_plus_beta_inside_u=u0_inside,
        x0_outside=outside, time_constants=tcs, eigenvalues=eigs, tank=tank,
        Ts=exp.sim.Ts, step=exp.sim.step, steps_per_sample=K, total_steps=exp.sim.total_steps,
        samples=-(-exp.sim.total_steps // K), same_dynamics=same, design_ok=design_ok,
        findings=findings, uncertainty=unc, mode_checks=checks,
    )
