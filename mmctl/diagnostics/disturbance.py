"""The disturbance against Assumption A2 (||phi(t, x)|| <= gamma |x| + delta) and what the
configuration adds to the paper (a state-dependent or unmatched disturbance, noise, random
switching, model mismatch): ``disturbance-delta``, ``disturbance-gamma``,
``ism-gain-phi-state``, ``ism-gain-mismatch``, ``noise-unbounded``; and
``disturbance-nonfinite`` when phi is NaN or infinite where it is sampled (the other
disturbance findings are then not made: there is no bound to compare a NaN with).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mmctl.diagnostics.findings import Finding
from mmctl.diagnostics.info import UncertaintyInfo
from mmctl.diagnostics.proposition2 import prop2_gain_bounds

if TYPE_CHECKING:
    from mmctl.build import Experiment
    from mmctl.config import Config


def delta_findings(cfg: Config, exp: Experiment, sup: float | None, delta: float,
                   horizon: float) -> list[Finding]:
    """``disturbance-delta``: the sampled sup ||phi(t)|| above disturbance.delta.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    exp : Experiment
        What :func:`mmctl.build.build` made of it.
    sup : float or None
        The sampled sup ||phi(t)|| on [0, horizon] (None without a disturbance expression).
    delta : float
        disturbance.delta.
    horizon : float
        The sampled horizon [s].

    Returns
    -------
    list of Finding
        The warning, or nothing.
    """
    if not (sup is not None and np.isfinite(sup) and sup > delta):  # (not finite: see
        return []  # disturbance-nonfinite)
    at = " at x = 0" if exp.disturbance.uses_state else ""
    clip = cfg.noise is not None and cfg.noise.clip_to_delta
    tail = ("; disturbance.noise.clip_to_delta clips the applied phi (expression and noise) "
            "to the bound, so the run meets it" if clip else "")
    return [Finding(
        "disturbance-delta", "disturbance.delta",
        f"{delta:g} is below the sampled sup||phi(t)||_2{at} = {sup:.4g} on [0, {horizon:g}] "
        f"s: the bound ||phi|| <= gamma|x| + delta of Assumption A2 does not hold{tail}",
        "warning")]


STATE_GAIN_SAMPLES = 4000


def phi_state_ratios(exp: Experiment, horizon: float,
                     samples: int = STATE_GAIN_SAMPLES) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray] | None:
    """(ratios, times, radii) of :func:`phi_state_gain`'s samples: ||phi(t, x) - phi(t, 0)||
    / ||x|| at each sampled (t, x), NaN or infinite where phi is (None when phi uses t
    alone)."""
    dist = exp.disturbance
    if not dist.uses_state:
        return None
    rng = np.random.default_rng(0)
    n = exp.model.n
    scale = max(float(np.linalg.norm(exp.config.x0)), 1e-3)
    radii = scale * 10.0 ** rng.uniform(-2.0, 1.0, samples)
    V = rng.standard_normal((samples, n))
    X = V / np.linalg.norm(V, axis=1, keepdims=True) * radii[:, None]
    t = rng.uniform(0.0, horizon, samples)
    with np.errstate(all="ignore"):
        diff = dist(t, X) - dist(t, np.zeros_like(X))
        big = np.max(np.abs(diff), axis=1)  # the norm scaled: a huge finite phi keeps a norm
        scaled = diff / np.where(big > 0, big, 1.0)[:, None]
        norm = np.where(np.isfinite(big), big * np.sqrt((scaled * scaled).sum(axis=1)), big)
        ratio = norm / radii
    ratio[np.isnan(big)] = np.nan
    return ratio, t, radii


def phi_state_gain(exp: Experiment, horizon: float, samples: int = STATE_GAIN_SAMPLES) -> float | None:
    """max over sampled (t, x) of ||phi(t, x) - phi(t, 0)|| / ||x||: the state gain of a
    state-dependent phi (None when phi uses t alone). With the sampled sup ||phi(t, 0)|| as
    delta, ||phi(t, x)|| <= delta + (this gain) ||x||: the gamma of Assumption A2 must be at
    least this. States: random directions at log-uniform radii in [0.01, 10] max(|x0|, 1e-3),
    times uniform in [0, horizon]; a fixed generator, so the linter is deterministic. NaN when
    phi is NaN at a sampled point, infinite when it is infinite there (and not NaN anywhere):
    never a finite number that leaves such points out."""
    found = phi_state_ratios(exp, horizon, samples)
    if found is None:
        return None
    ratio = found[0]
    if np.isnan(ratio).any():
        return float("nan")
    return float(max(ratio.max(), 0.0)) if ratio.size else 0.0


def sampled_times(horizon: float, points: int = 200_001) -> np.ndarray:
    """The times :func:`mmctl.build.sup_disturbance_norm` samples phi at (its default grid)."""
    return np.linspace(0.0, horizon, points)


def nonfinite_findings(exp: Experiment, sup: float | None, state_gain: float | None,
                       horizon: float) -> list[Finding]:
    """``disturbance-nonfinite``: phi is NaN or infinite at sampled times (at x = 0) or
    sampled states: one finding, with the same numbers ``info`` prints (the sampled sup
    ||phi(t)|| and the state gain), where and how often.

    Parameters
    ----------
    exp : Experiment
        What :func:`mmctl.build.build` made of the configuration.
    sup : float or None
        The sampled sup ||phi(t)|| (None without a disturbance expression).
    state_gain : float or None
        :func:`phi_state_gain` (None when phi uses t alone).
    horizon : float
        The sampled horizon [s].

    Returns
    -------
    list of Finding
        The warning, or nothing when both are finite (or absent).
    """
    parts = []
    if sup is not None and not np.isfinite(sup):
        t = sampled_times(horizon)
        X = np.zeros((len(t), exp.model.n)) if exp.disturbance.uses_state else None
        with np.errstate(all="ignore"):
            bad = ~np.isfinite(exp.disturbance(t, X)).all(axis=1)
        first = f", first t = {t[bad][0]:g} s" if bad.any() else ""
        parts.append(f"sampled max ||phi(t)||_2 on [0, {horizon:g}] s = {sup:.4f} (not finite at "
                     f"{int(bad.sum())} of {len(t)} times{first}"
                     f"{', x = 0' if exp.disturbance.uses_state else ''})")
    if state_gain is not None and not np.isfinite(state_gain):
        ratio, t, radii = phi_state_ratios(exp, horizon)
        bad = ~np.isfinite(ratio)
        i = int(np.argmax(bad))
        parts.append(f"sampled state gain max ||phi(t, x) - phi(t, 0)||/||x|| = {state_gain:.4g} "
                     f"(not finite at {int(bad.sum())} of {len(ratio)} sampled states, first t = "
                     f"{t[i]:.4g} s, |x| = {radii[i]:.4g})")
    if not parts:
        return []
    return [Finding(
        "disturbance-nonfinite", "disturbance.expr",
        f"phi is not finite (NaN or infinite) where it was sampled: {'; '.join(parts)}: no "
        "bound ||phi|| <= gamma|x| + delta (Assumption A2) holds, and a run that meets such a "
        "point diverges (status reason phi_not_finite)", "warning")]


def uncertainty(cfg: Config, exp: Experiment, *, ism_active: bool, gamma: float,
                Bplus: np.ndarray, max_bpa: float,
                horizon: float) -> tuple[UncertaintyInfo, list[Finding]]:
    """The uncertainty of the configuration and its findings.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    exp : Experiment
        What :func:`mmctl.build.build` made of it.
    ism_active : bool
        ism.enabled and an ISM controller kind.
    gamma : float
        disturbance.gamma.
    Bplus : ndarray
        B+.
    max_bpa : float
        max_a ||B+ A^a|| of the controller's models.
    horizon : float
        The horizon [s] phi is sampled on.

    Returns
    -------
    info : UncertaintyInfo
        What ``info`` prints of it.
    findings : list of Finding
        ``disturbance-gamma``, ``ism-gain-phi-state``, ``ism-gain-mismatch``,
        ``noise-unbounded``, those that apply, in that order.
    """
    findings: list[Finding] = []
    c = cfg.cfg
    g = c.ism.gain
    state_gain = phi_state_gain(exp, horizon)
    if state_gain is not None and np.isfinite(state_gain):  # (not finite: nonfinite_findings)
        if state_gain > gamma * (1 + 1e-9) + 1e-12:
            findings.append(Finding(
                "disturbance-gamma", "disturbance.gamma",
                f"{gamma:g} is below the state gain of phi(t, x) at sampled states, "
                f"max ||phi(t, x) - phi(t, 0)||/||x|| = {state_gain:.4g}: the bound ||phi|| <= "
                "gamma|x| + delta of Assumption A2 does not hold at large |x|", "warning"))
        need = max_bpa + state_gain
        if ism_active and g < need:
            findings.append(Finding(
                "ism-gain-phi-state", "ism.gain",
                f"{g:g} is below max||B+ A^a|| + {state_gain:.4g} (the sampled state gain of "
                f"phi) = {need:.6g}: Proposition 2 fails where beta(x) is not capped, and the "
                "sliding mode can be lost", "warning"))
    prop2_true = None
    if exp.A_true is not None:
        prop2_true, _ = prop2_gain_bounds(exp.A_true, Bplus, gamma)
        if ism_active and g < prop2_true:
            findings.append(Finding(
                "ism-gain-mismatch", "ism.gain",
                f"{g:g} is below the Proposition 2 gain of the simulated models, "
                f"max||B+ A_true^a|| + gamma = {prop2_true:.6g} (max||B+ A_true^a|| = "
                f"{prop2_true - gamma:.4g}; the controller's models give {max_bpa + gamma:.6g})",
                "warning"))
    nz = cfg.noise
    if nz is not None and nz.kind in ("white", "band_limited") and not nz.clip_to_delta:
        findings.append(Finding(
            "noise-unbounded", "disturbance.noise.clip_to_delta",
            f"{nz.kind} noise is Gaussian (unbounded): ||phi|| <= gamma|x| + delta (A2) fails at "
            "some fine steps of a long run; clip_to_delta: true clips phi to the bound "
            "(summary.json a2_margin says how far it went)", "warning"))
    unmatched_state = bool(cfg.unmatched) and exp.unmatched is not None and exp.unmatched.uses_state
    info = UncertaintyInfo(
        seed=c.seed, random_elements=cfg.random_elements(), gamma=gamma,
        state_dependent=bool(exp.disturbance.uses_state), phi_state_gain=state_gain,
        unmatched=list(cfg.unmatched), unmatched_state_dependent=unmatched_state,
        noise=nz, noise_std=None if nz is None else nz.stationary_std(),
        switch_times=exp.schedule.times if exp.switching_random else None,
        switch_models=exp.schedule.models + 1 if exp.switching_random else None,
        mismatch_source=None if exp.A_true is None else (
            "plant.mismatch" if c.plant.mismatch is not None else "plant.true_A"),
        mismatch_relative=exp.mismatch_relative, prop2_gain_true=prop2_true,
    )
    return info, findings
