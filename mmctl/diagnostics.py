"""Design linter: derived values and findings of a validated configuration (no I/O, no printing).

:func:`diagnose` returns the values ``mmctl info`` prints (dimensions, Proposition 2, the
disturbance bound, U and U0, x0 against the state boxes, time constants, the nonlinear plant's
drift) and a list of :class:`Finding`: ``error`` (``mmctl run`` would refuse the
configuration) or ``warning`` (it runs, but an assumption of the paper does not hold).

The design check calls the same code ``mmctl run`` calls (``experiment.build(cfg).controller()``),
so ``mmctl validate`` refuses exactly what ``run`` refuses, then names the model.

The check of B (:func:`mmctl.core.checks.input_matrix_problem`) is also called by
:func:`mmctl.config.validate`, so that an unusable B is refused when any command loads the
configuration, before any factorisation can fail. This module imports numpy only at import
time; scipy and the solvers are imported by :func:`diagnose`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from mmctl.core.checks import B_MAX_CONDITION, B_MAX_SINGULAR, B_MIN_SINGULAR, input_matrix_problem
from mmctl.core.controllers import CONTROLLERS

if TYPE_CHECKING:
    from mmctl.config import Config

Severity = Literal["error", "warning"]

#: relative tolerance under which two prediction matrices count as equal
SAME_DYNAMICS_RTOL = 1e-9

CODES: dict[str, str] = {
    "b-rank": "error: plant.B is not of full column rank numerically",
    "b-condition": f"error: the condition number of plant.B exceeds {B_MAX_CONDITION:g}",
    "b-scale": f"error: a singular value of plant.B is outside [{B_MIN_SINGULAR:g}, "
               f"{B_MAX_SINGULAR:g}]",
    "care": "error: no stabilising solution of the CARE of one model (the prediction dynamics "
            "is not stabilisable from B, or not detectable from Q)",
    "dare": "error: no stabilising solution of the DARE of one model (mpc.terminal: dare)",
    "design": "error: the controller design fails for another reason (the message says which)",
    "ism-gain": "warning: ism.gain is below the Proposition 2 gain max||B+ A^a|| + gamma (the "
                "bound its proof uses; the paper's ||B+|| max||A^a|| + gamma is larger)",
    "ism-offset": "warning: beta(0) = min(ism.offset, ism.beta_max) is below disturbance.delta "
                  "(equality keeps the sliding mode, s(0) = 0)",
    "ism-beta-max-x0": "warning: beta_max caps beta at x0 (beta_max < gain |x0| + offset)",
    "ism-beta-max-phi": "warning: beta_max does not exceed the disturbance (sampled sup||phi||, "
                        "or delta): the sliding mode cannot be enforced",
    "disturbance-delta": "warning: the sampled sup||phi(t)|| exceeds disturbance.delta",
    "disturbance-gamma": "warning: a state-dependent phi(t, x) exceeds gamma ||x|| + delta at "
                         "sampled states (its state gain exceeds disturbance.gamma)",
    "ism-gain-phi-state": "warning: ism.gain is below max||B+ A^a|| + the state gain that "
                          "phi(t, x) shows at sampled states",
    "ism-gain-mismatch": "warning: ism.gain is below max||B+ A_true^a|| + gamma of the "
                         "simulated (mismatched) models",
    "noise-unbounded": "warning: Gaussian noise (white, band_limited) without clip_to_delta: "
                       "Assumption A2 cannot hold at every step",
    "u0-degenerate": "warning: U0 has zero width in an input (lower == upper)",
    "u0-outside-u": "warning: U0 widened by beta_max is not inside U (u = u0 + u1 can leave U)",
    "same-dynamics": "warning: all prediction models have the same dynamics (the min-max is "
                     "then trivial)",
    "x0-outside-box": "warning: x0 is outside the state box of a model (the first sample is "
                      "softened)",
    "x0-unrecoverable": "warning: an unstable mode of a model (of the sliding dynamics Abar^a "
                        "with U0, or of the plant with the inputs the run applies) cannot be "
                        "brought back from x0: |w'x0| >= max|w'B u| / Re lambda",
}


@dataclass(frozen=True)
class Finding:
    """One result of the linter: ``code`` (see :data:`CODES`), the config ``key`` it is about,
    a one-line ``message`` and its ``severity``."""

    code: str
    key: str
    message: str
    severity: Severity


@dataclass
class TankInfo:
    """The nonlinear four-tank plant around its reference point."""

    reference: int
    reference_levels: str
    h_ref: np.ndarray
    q_ref: np.ndarray
    q_max: np.ndarray
    drift_matched: np.ndarray
    drift_unmatched_norm: float


@dataclass
class UncertaintyInfo:
    """What the configuration adds to the paper's setting (docs/paper-notes.md, Uncertainty).

    ``phi_state_gain``: max over sampled (t, x) of ||phi(t, x) - phi(t, 0)|| / ||x|| (None
    when phi does not use the state); ``prop2_gain_true``: ||B+|| max||A_true^a|| + gamma of the
    simulated models (None without mismatch); ``switch_times``/``switch_models`` (1-based)
    the schedule drawn from the seed (None without switching.random).
    """

    seed: int | None
    random_elements: list[str]
    gamma: float
    state_dependent: bool
    phi_state_gain: float | None
    unmatched: list[str]
    unmatched_state_dependent: bool
    noise: object | None  # core.uncertainty.NoiseSpec
    noise_std: np.ndarray | None  # stationary std of each component
    switch_times: np.ndarray | None
    switch_models: np.ndarray | None
    mismatch_source: str | None
    mismatch_relative: np.ndarray | None
    prop2_gain_true: float | None


@dataclass(frozen=True)
class ModeCheck:
    """One unstable mode of the dynamics the loop meets, against x0 (``x0-unrecoverable``).

    ``model`` is 1-based; ``view`` is ``plant`` (A^a, or A_true^a, with the inputs the run
    applies) or ``sliding`` (Abar^a of (8) with U0: the ISM holds s = 0); ``dynamics`` and
    ``inputs`` name them in messages; ``coordinate`` = |w^T x0|, ``authority`` what the inputs
    can push the mode back with on x0's side (max -sign(w^T x0) w^T B u; a complex pair:
    max |w^T B u|), ``radius`` = authority / Re(lambda); ``recoverable`` =
    :meth:`mmctl.core.modes.UnstableMode.recoverable_from`.
    """

    model: int
    view: str
    dynamics: str
    inputs: str
    eigenvalue: complex
    coordinate: float
    authority: float
    radius: float
    recoverable: bool
    active_from: float | None  # first time the schedule activates the model (None: never)


@dataclass
class Diagnostics:
    """Derived values of a configuration and the findings of the linter.

    Model indices in lists are 0-based (model a + 1 in the paper's numbering); ``x0_outside``
    holds 1-based state components, as ``mmctl info`` prints them.
    """

    name: str
    n: int
    m: int
    N: int
    full_dim: int
    reduced_dim: int
    controller_kind: str
    ism_enabled: bool  # ism.enabled
    ism_active: bool  # ism.enabled and an ism_* controller
    gain: float
    offset: float
    beta_max: float
    gamma: float
    delta: float
    B_singular_values: np.ndarray
    B_condition: float
    Bplus_norm: float
    max_A_norm: float
    max_BplusA_norm: float  # max_a ||B+ A^a||
    prop2_gain: float  # max_a ||B+ A^a|| + gamma: the bound the proof uses (decides)
    prop2_gain_paper: float  # ||B+|| max_a ||A^a|| + gamma: the paper's bound (>= prop2_gain)
    norm_x0: float
    beta_x0: float  # gain |x0| + offset (uncapped)
    beta_required_x0: float  # prop2_gain |x0| + delta
    prop2_region: tuple[float, float] | None  # |x| in (lo, hi) where beta(x) > g|x| + delta
    prop2_at_zero: bool  # min(offset, beta_max) >= delta (prop2_zero is not "fails")
    prop2_zero: str  # prop2_zero_verdict(): "holds", "equality" or "fails"
    sup_phi: float | None
    phi_horizon: float | None
    u_lower: np.ndarray
    u_upper: np.ndarray
    u0_lower: np.ndarray
    u0_upper: np.ndarray
    u0_source: str
    u0_key: str
    u0_plus_beta_inside_u: bool
    x0_outside: list[list[int]]
    time_constants: list[np.ndarray] | None
    eigenvalues: list[np.ndarray] | None
    tank: TankInfo | None
    Ts: float
    step: float
    steps_per_sample: int
    total_steps: int
    samples: int
    same_dynamics: bool
    design_ok: bool
    findings: list[Finding] = field(default_factory=list)
    uncertainty: UncertaintyInfo | None = None
    mode_checks: list[ModeCheck] = field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "warning"]

    @property
    def prop2_at_x0(self) -> bool:
        """beta(x0) > prop2_gain |x0| + delta, cap included (Proposition 2 holds at x0).

        With a finite cap it never holds for every x: only for |x| < (beta_max - delta) / gain.
        """
        if self.norm_x0 == 0:
            return self.prop2_at_zero
        r = self.prop2_region
        return r is not None and r[0] < self.norm_x0 < r[1]


# ------------------------------------------------------------------------------------------
def input_matrix_finding(B: np.ndarray) -> Finding | None:
    """Rank, conditioning and scale of B (:func:`mmctl.core.checks.input_matrix_problem`): an
    error Finding on ``plant.B`` or None."""
    p = input_matrix_problem(B)
    return None if p is None else Finding(p.code, "plant.B", f"expected {p.expected}, got {p.got}",
                                          "error")


# ------------------------------------------------------------------------------------------
def _model_key(cfg: Config, a: int) -> str:
    """The config key that defines model a (0-based, as list items are named in messages)."""
    if cfg.cfg.plant.kind == "four_tank":
        return f"plant.operating_points[{a}]"
    return f"plant.A[{a}]" if cfg.N > 1 or _is_list_of_matrices(cfg.cfg.plant.A) else "plant.A"


def _is_list_of_matrices(value) -> bool:
    try:
        return np.ndim(np.array(value, dtype=float)) == 3
    except (ValueError, TypeError):
        return False


def _box_key(cfg: Config, a: int) -> str:
    xb = cfg.cfg.mpc.x_bounds
    return f"mpc.x_bounds[{a}]" if isinstance(xb, list) else "mpc.x_bounds"


def _prop2_region(g: float, o: float, bmax: float, g2: float, delta: float):
    """Radii r = |x| >= 0 where min(g r + o, bmax) > g2 r + delta, as an interval (lo, hi)."""
    lo, hi = 0.0, np.inf
    # the cap: bmax > g2 r + delta
    if bmax <= delta:
        return None
    if g2 > 0:
        hi = (bmax - delta) / g2
    # the affine part: (g - g2) r + (o - delta) > 0
    slope, icpt = g - g2, o - delta
    if slope >= 0 and icpt > 0:
        pass
    elif slope > 0:  # icpt <= 0: from r > -icpt / slope
        lo = max(lo, -icpt / slope)
    elif icpt > 0:  # slope < 0: up to icpt / -slope
        hi = min(hi, icpt / -slope)
    else:
        return None
    return (lo, hi) if lo < hi else None


ZeroVerdict = Literal["holds", "equality", "fails"]


def prop2_zero_verdict(offset: float, beta_max: float, delta: float) -> ZeroVerdict:
    """Proposition 2 at x = 0: beta(0) = min(offset, beta_max) against delta.

    ``holds`` (beta(0) > delta: the reaching condition with a margin), ``equality``
    (beta(0) = delta: V' <= 0 in the proof, and since s(0) = 0 the sliding mode is kept, with
    no margin to bring s back) or ``fails`` (beta(0) < delta). The one decision ``info``'s
    "at x = 0" and ``validate``'s ``ism-offset`` read.
    """
    b0 = min(offset, beta_max)
    if b0 > delta:
        return "holds"
    if b0 == delta:
        return "equality"
    return "fails"


def region_text(region: tuple[float, float] | None, at_zero: ZeroVerdict | bool, g2: float,
                delta: float) -> str:
    """Where beta(x) > g2 |x| + delta holds (Proposition 2), in words; ``at_zero`` is
    :func:`prop2_zero_verdict` (a bool: True for ``holds``, False for ``fails``)."""
    if isinstance(at_zero, bool):
        at_zero = "holds" if at_zero else "fails"
    eq = " (at x = 0 with equality, beta(0) = delta)" if at_zero == "equality" else ""
    text = f"beta(x) > {g2:.6g} |x| + {delta:g} holds "
    if region is None:
        if at_zero == "equality":
            return text + ("for no x (at x = 0 only with equality, beta(0) = delta): "
                           "Proposition 2 guarantees the sliding mode nowhere else")
        return text + "for no x" + ("" if at_zero == "holds" else ": Proposition 2 guarantees "
                                    "the sliding mode nowhere")
    lo, hi = region
    if lo == 0 and hi == np.inf:
        return text + "for every x" + (" except x = 0, where it holds with equality "
                                       "(beta(0) = delta)" if eq else "")
    if lo == 0 and at_zero != "fails":
        return text + f"only for |x| < {hi:.4g}{eq}"
    return text + f"only for {lo:.4g} < |x| < {hi:.4g}"


def prop2_gain_bounds(A: np.ndarray, Bplus: np.ndarray, gamma: float) -> tuple[float, float]:
    """The state gain of Proposition 2, (tight, paper): max_a ||B+ A^a||_2 + gamma, the bound
    the proof uses (V' = s^T (B+ A^a x + u1 + phi), ||B+ A^a x|| <= ||B+ A^a|| ||x||), and the
    paper's ||B+||_2 max_a ||A^a||_2 + gamma >= it (equal when B+ and A^a align; far apart on
    structured systems: B+ A^a = 0 when A^a maps into the complement of range B)."""
    tight = float(max(np.linalg.norm(Bplus @ Ai, 2) for Ai in A))
    paper = float(np.linalg.norm(Bplus, 2) * max(np.linalg.norm(Ai, 2) for Ai in A))
    return tight + gamma, paper + gamma


# ------------------------------------------------------------------------------------------
def diagnose(cfg: Config) -> Diagnostics:
    """Derived values and findings of a configuration validated by :func:`mmctl.config.validate`."""
    from mmctl.build import build, sup_disturbance_norm
    from mmctl.config import require_usable_input_matrix, uses_ism
    from mmctl.core.ism import left_inverse, projected_dynamics
    from mmctl.core.models import four_tank_time_constants

    require_usable_input_matrix(cfg.B)  # what validate refuses (a Config built by hand)
    c = cfg.cfg
    N, n, m = cfg.N, cfg.n, cfg.m
    kind = c.controller.kind
    ism_active = bool(c.ism.enabled and uses_ism(kind))
    gamma = c.disturbance.gamma if c.disturbance else 0.0
    delta = c.disturbance.delta if c.disturbance else 0.0
    findings: list[Finding] = []

    sv = np.linalg.svd(cfg.B, compute_uv=False)
    Bplus = left_inverse(cfg.B)
    bplus_norm = float(np.linalg.norm(Bplus, 2))
    max_a = float(max(np.linalg.norm(Ai, 2) for Ai in cfg.A))
    g2, g2_paper = prop2_gain_bounds(cfg.A, Bplus, gamma)  # paper: core.ism.proposition2_gain
    max_bpa = g2 - gamma
    nx0 = float(np.linalg.norm(cfg.x0))
    g, o, bmax = c.ism.gain, c.ism.offset, c.ism.beta_max
    region = _prop2_region(g, o, bmax, g2, delta)
    zero = prop2_zero_verdict(o, bmax, delta)

    exp = build(cfg)
    horizon = min(exp.sim.duration, 100.0)  # of the sampled phi
    sup = sup_disturbance_norm(exp, horizon) if c.disturbance and c.disturbance.expr else None

    # ---- the design, exactly as run does it ---------------------------------------------
    design_ok = _check_design(cfg, exp, findings)

    # ---- Proposition 2 --------------------------------------------------------------------
    if ism_active:
        if g < g2:
            findings.append(Finding(
                "ism-gain", "ism.gain",
                f"{g:g} is below the Proposition 2 gain max||B+ A^a|| + gamma = {g2:.6g} "
                f"(max||B+ A^a|| = {max_bpa:.4g}, gamma = {gamma:g}; the paper's bound "
                f"||B+|| max||A^a|| + gamma = {g2_paper:.6g}): "
                f"{region_text(region, zero, g2, delta)}", "warning"))
        if zero == "fails":
            which, val = ("ism.offset", o) if o < delta else ("ism.beta_max", bmax)
            findings.append(Finding(
                "ism-offset", which,
                f"{val:g} is below disturbance.delta = {delta:g}: at x = 0 beta(0) = "
                f"min(offset, beta_max) = {min(o, bmax):g} < delta, so near x = 0 "
                "beta(x) < ||phi|| can happen and the reaching condition of Proposition 2 "
                "fails", "warning"))
        bx0 = g * nx0 + o
        need_x0 = g2 * nx0 + delta
        if bmax < bx0:
            where = region_text(region, zero, g2, delta)
            side = "inside" if region and region[0] < nx0 < region[1] else "OUTSIDE"
            findings.append(Finding(
                "ism-beta-max-x0", "ism.beta_max",
                f"{bmax:g} < beta(x0) = gain |x0| + offset = {bx0:.4g} (|x0| = {nx0:.4g}): the "
                f"cap bites at x0, so beta(x0) = beta_max; {where} (x0 is {side}; at x0 it "
                f"needs beta > {need_x0:.4g})", "warning"))
        dist = max(delta, sup if sup is not None else 0.0)
        if bmax <= dist and dist > 0:
            what = (f"the sampled sup||phi(t)|| = {sup:.4g}" if sup is not None and sup >= delta
                    else f"disturbance.delta = {delta:g}")
            findings.append(Finding(
                "ism-beta-max-phi", "ism.beta_max",
                f"{bmax:g} does not exceed {what}: beta(x) <= beta_max cannot dominate the "
                "disturbance at any state, the sliding mode cannot be enforced", "warning"))
    if sup is not None and sup > delta:
        at = " at x = 0" if exp.disturbance.uses_state else ""
        clip = cfg.noise is not None and cfg.noise.clip_to_delta
        tail = ("; disturbance.noise.clip_to_delta clips the applied phi (expression and noise) "
                "to the bound, so the run meets it" if clip else "")
        findings.append(Finding(
            "disturbance-delta", "disturbance.delta",
            f"{delta:g} is below the sampled sup||phi(t)||_2{at} = {sup:.4g} on [0, {horizon:g}] "
            f"s: the bound ||phi|| <= gamma|x| + delta of Assumption A2 does not hold{tail}",
            "warning"))
    unc = _uncertainty(cfg, exp, findings, ism_active=ism_active, gamma=gamma,
                       Bplus=Bplus, max_bpa=max_bpa, horizon=horizon)

    # ---- input boxes -----------------------------------------------------------------------
    u0_key = "mpc.u0_bounds" if c.mpc.u0_bounds is not None else "mpc.u_bounds"
    width = cfg.u0_upper - cfg.u0_lower
    scale = np.maximum(1.0, np.maximum(abs(cfg.u0_lower), abs(cfg.u0_upper)))
    flat = [i for i in range(m) if np.isfinite(width[i]) and width[i] <= 1e-12 * scale[i]]
    if flat:
        if u0_key == "mpc.u0_bounds":
            how = "(the intersection of the boxes given)"
        else:
            how = ("(mpc.u_bounds shrunk by beta_max, (11))" if ism_active
                   else "(mpc.u_bounds itself: no ISM)")
        findings.append(Finding(
            "u0-degenerate", u0_key,
            f"U0 has zero width in input(s) {[i + 1 for i in flat]} {how} (lower "
            f"{cfg.u0_lower.tolist()}, upper {cfg.u0_upper.tolist()}): the MPC cannot move "
            "them", "warning"))
    shrink = bmax if ism_active else 0.0
    lo_ok = bool(np.all(cfg.u0_lower - shrink >= cfg.u_lower - 1e-12))
    hi_ok = bool(np.all(cfg.u0_upper + shrink <= cfg.u_upper + 1e-12))
    if not (lo_ok and hi_ok):
        over = np.maximum(cfg.u_lower - (cfg.u0_lower - shrink), (cfg.u0_upper + shrink) -
                          cfg.u_upper)
        findings.append(Finding(
            "u0-outside-u", u0_key,
            f"U0 widened by beta_max = {shrink:g} is not inside U (mpc.u_bounds): u = u0 + u1 "
            f"can leave U by up to {np.round(np.maximum(over, 0), 6).tolist()}", "warning"))

    # ---- identical prediction dynamics ------------------------------------------------------
    Apred = projected_dynamics(cfg.A, cfg.B, Bplus) if uses_ism(kind) else cfg.A
    ref = float(max(np.linalg.norm(Ai) for Ai in Apred))
    spread = float(max(np.linalg.norm(Ai - Apred[0]) for Ai in Apred))
    same = N > 1 and spread <= SAME_DYNAMICS_RTOL * ref
    if same and "nominal_model" not in CONTROLLERS[kind].options:  # (one model: none to compare)
        what = "Abar^a = (I - B B+) A^a" if uses_ism(kind) else "A^a"
        weights_same = (np.allclose(cfg.Q, cfg.Q[0]) and np.allclose(cfg.R, cfg.R[0])
                        and np.array_equal(cfg.x_lower, cfg.x_lower[[0] * N])
                        and np.array_equal(cfg.x_upper, cfg.x_upper[[0] * N]))
        tail = ("and the weights and boxes too: the min-max is trivial (every model predicts "
                "the same)" if weights_same else "the min-max only weighs the per-model "
                "weights and boxes")
        findings.append(Finding(
            "same-dynamics", "plant.A" if c.plant.kind == "linear" else "plant.operating_points",
            f"the {N} prediction models {what} are equal (relative spread {spread / max(ref, 1e-300):.2g}); "
            f"{tail}", "warning"))

    # ---- x0 in the state boxes ------------------------------------------------------------
    outside = []
    for a in range(N):
        lo, hi = cfg.x_lower[a], cfg.x_upper[a]
        bad = [i + 1 for i in range(n) if not lo[i] <= cfg.x0[i] <= hi[i]]
        outside.append(bad)
        if bad:
            findings.append(Finding(
                "x0-outside-box", _box_key(cfg, a),
                f"x0 is outside the state box of model {a + 1} (components {bad}, 1-based): the "
                "first sample is softened (slack recorded)", "warning"))

    # ---- x0 against the unstable modes the loop meets --------------------------------------
    checks = mode_checks(cfg, ism_active=ism_active, u0_key=u0_key)
    findings.extend(unrecoverable_findings(checks))

    # ---- the plant ----------------------------------------------------------------------
    tcs = eigs = None
    if c.plant.kind == "four_tank":
        p = cfg.four_tank_parameters()
        tcs = [four_tank_time_constants(p, op.h_s) for op in cfg.four_tank_points()]
    else:
        eigs = [np.linalg.eigvals(Ai) for Ai in cfg.A]
    tank = None
    if cfg.tank is not None:
        tk = cfg.tank
        matched, unmatched = tk.drift()
        tank = TankInfo(c.plant.reference, c.plant.reference_levels or "table", tk.h_ref,
                        tk.q_ref, tk.q_max, matched, float(np.linalg.norm(unmatched)))
    K = exp.sim.steps_per_sample
    return Diagnostics(
        name=cfg.name, n=n, m=m, N=N, full_dim=n * N, reduced_dim=(n - m) * N + m,
        controller_kind=kind, ism_enabled=c.ism.enabled, ism_active=ism_active,
        gain=g, offset=o, beta_max=bmax, gamma=gamma, delta=delta,
        B_singular_values=sv, B_condition=float(sv[0] / sv[-1]), Bplus_norm=bplus_norm,
        max_A_norm=max_a, max_BplusA_norm=max_bpa, prop2_gain=g2, prop2_gain_paper=g2_paper,
        norm_x0=nx0, beta_x0=g * nx0 + o,
        beta_required_x0=g2 * nx0 + delta, prop2_region=region,
        prop2_at_zero=zero != "fails", prop2_zero=zero,
        sup_phi=sup, phi_horizon=None if sup is None else horizon,
        u_lower=cfg.u_lower, u_upper=cfg.u_upper, u0_lower=cfg.u0_lower, u0_upper=cfg.u0_upper,
        u0_source=cfg.u0_source, u0_key=u0_key, u0_plus_beta_inside_u=lo_ok and hi_ok,
        x0_outside=outside, time_constants=tcs, eigenvalues=eigs, tank=tank,
        Ts=exp.sim.Ts, step=exp.sim.step, steps_per_sample=K, total_steps=exp.sim.total_steps,
        samples=-(-exp.sim.total_steps // K), same_dynamics=bool(same), design_ok=design_ok,
        findings=findings, uncertainty=unc, mode_checks=checks,
    )


def mode_checks(cfg: Config, *, ism_active: bool, u0_key: str) -> list[ModeCheck]:
    """Every unstable mode of the dynamics the run meets, for each model, against x0.

    Without an ISM in use the loop is x' = A^a x + B u0 with u0 in U0 (= U unless
    ``mpc.u0_bounds``): the plant's modes with U0. With it, while s = 0 the loop is the
    sliding dynamics x' = Abar^a x + B u0 of (8): u1 is spent on the equivalent control
    -(B+ A^a x + phi), so only u0 in U0 moves the modes of Abar^a (``sliding``); and no input
    the run applies, u0 + u1 with ||u1|| <= beta_max, can stop a mode of A^a beyond its region
    (``plant``: then the ISM cannot hold the sliding mode either). The simulated models
    (``plant.mismatch``/``true_A``) are the ones checked. The ZOH of u0 over Ts gives the same
    region for a real mode (docs/paper-notes.md), so the discrete-time design sees the same.
    """
    from mmctl.core.ism import left_inverse, projected_dynamics
    from mmctl.core.modes import design_dynamics_name, unstable_modes

    c = cfg.cfg
    A = cfg.A_true if cfg.A_true is not None else cfg.A
    true = "_true" if cfg.A_true is not None else ""
    lo, hi = cfg.u0_lower, cfg.u0_upper
    if ism_active or c.mpc.u0_bounds is not None:
        box = f"U0 ({u0_key})"
    else:
        box = "U (mpc.u_bounds)"
    views: list[tuple[str, np.ndarray, str, str, float]] = []
    if ism_active:
        Abar = projected_dynamics(A, cfg.B, left_inverse(cfg.B))
        bmax = float(c.ism.beta_max)
        views.append(("sliding", Abar, "Abar{t}^{a} = (I - B B+) A{t}^{a} (the sliding "
                      "dynamics)", box, 0.0))
        views.append(("plant", A, "A{t}^{a} (the plant)", f"u = u0 + u1, u0 in {box}, "
                      f"||u1|| <= beta_max = {bmax:g}", bmax))
    else:
        views.append(("plant", A, "", box, 0.0))
    if cfg.tank is not None:  # one physical plant around plant.reference
        times, models = np.array([0.0]), np.array([c.plant.reference - 1])
    else:
        times, models = np.asarray(cfg.switch_times), np.asarray(cfg.switch_models)
    active_from: dict[int, float] = {}
    for t, a in zip(times, models, strict=True):
        if t < c.simulation.duration or t == 0:
            active_from.setdefault(int(a), float(t))
    out = []
    for a in range(cfg.N):
        for view, M, what, inputs, ball in views:
            name = (what.format(t=true, a=a + 1) if what else
                    design_dynamics_name(a + 1, False).replace("A^", f"A{true}^"))
            with np.errstate(all="ignore"):
                modes = unstable_modes(M[a], cfg.B, lo, hi, ball)
            for md in modes:
                if not (np.any(cfg.B.T @ md.w != 0)):
                    continue  # B does not reach it: the design refuses it (care)
                out.append(ModeCheck(a + 1, view, name, inputs, md.eigenvalue,
                                     md.coordinate(cfg.x0), md.authority_at(cfg.x0),
                                     md.radius_at(cfg.x0), md.recoverable_from(cfg.x0),
                                     active_from.get(a)))
    return out


_AUTH_REAL = "max_u(-sign(w'x0) w'B u) / lambda"
_AUTH_PAIR = "max_u |w'B u| / Re lambda"


def unrecoverable_findings(checks: list[ModeCheck]) -> list[Finding]:
    """One ``x0-unrecoverable`` warning per view of the model active at t = 0 with a mode x0
    cannot bring back (a model activated later meets x(t), not x0: ``info`` shows its region;
    so a warning is never a false alarm)."""
    from mmctl.core.modes import format_eigenvalue

    groups: dict[tuple[int, str], list[ModeCheck]] = {}
    for ck in checks:
        if not ck.recoverable and ck.active_from == 0:
            groups.setdefault((ck.model, ck.view), []).append(ck)
    out = []
    for (a, view), cks in groups.items():
        modes = "; ".join(
            f"lambda = {format_eigenvalue(ck.eigenvalue)}: |w'x0| = {ck.coordinate:.4g} >= "
            f"{_AUTH_REAL if ck.eigenvalue.imag == 0 else _AUTH_PAIR} = "
            f"{ck.authority:.4g} / {ck.eigenvalue.real:.4g} = {ck.radius:.4g}" for ck in cks)
        tail = ("the ISM cannot hold the sliding mode there either" if view == "plant"
                and "u1" in cks[0].inputs else "the state grows whatever the controller does")
        out.append(Finding(
            "x0-unrecoverable", "x0",
            f"x0 cannot be brought back under model {a}: unstable mode(s) of "
            f"{cks[0].dynamics} with inputs {cks[0].inputs} ({modes}; z = w'x, w the unit left "
            f"eigenvector, obeys z' = lambda z + w'B u, so |z| never decreases): model {a} is "
            f"active from t = 0 and {tail}", "warning"))
    return out


STATE_GAIN_SAMPLES = 4000


def phi_state_gain(exp, horizon: float, samples: int = STATE_GAIN_SAMPLES) -> float | None:
    """max over sampled (t, x) of ||phi(t, x) - phi(t, 0)|| / ||x||: the state gain of a
    state-dependent phi (None when phi uses t alone). With the sampled sup ||phi(t, 0)|| as
    delta, ||phi(t, x)|| <= delta + (this gain) ||x||: the gamma of Assumption A2 must be at
    least this. States: random directions at log-uniform radii in [0.01, 10] max(|x0|, 1e-3),
    times uniform in [0, horizon]; a fixed generator, so the linter is deterministic."""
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
        ratio = np.linalg.norm(diff, axis=1) / np.linalg.norm(X, axis=1)
    ratio = ratio[np.isfinite(ratio)]
    return float(max(ratio.max(), 0.0)) if ratio.size else None


def _uncertainty(cfg: Config, exp, findings: list[Finding], *, ism_active: bool, gamma: float,
                 Bplus: np.ndarray, max_bpa: float, horizon: float) -> UncertaintyInfo:
    """The uncertainty of the configuration and its findings (disturbance-gamma,
    ism-gain-phi-state, ism-gain-mismatch, noise-unbounded)."""
    c = cfg.cfg
    g = c.ism.gain
    state_gain = phi_state_gain(exp, horizon)
    if state_gain is not None:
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
    if cfg.A_true is not None:
        prop2_true, _ = prop2_gain_bounds(cfg.A_true, Bplus, gamma)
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
    return UncertaintyInfo(
        seed=c.seed, random_elements=cfg.random_elements(), gamma=gamma,
        state_dependent=bool(exp.disturbance.uses_state), phi_state_gain=state_gain,
        unmatched=list(cfg.unmatched), unmatched_state_dependent=unmatched_state,
        noise=nz, noise_std=None if nz is None else nz.stationary_std(),
        switch_times=cfg.switch_times if cfg.switching_random else None,
        switch_models=cfg.switch_models + 1 if cfg.switching_random else None,
        mismatch_source=None if cfg.A_true is None else (
            "plant.mismatch" if c.plant.mismatch is not None else "plant.true_A"),
        mismatch_relative=cfg.mismatch_relative, prop2_gain_true=prop2_true,
    )


_NUMERIC = (np.linalg.LinAlgError, ValueError, ArithmeticError)


def _check_design(cfg: Config, exp, findings: list[Finding]) -> bool:
    """Design the controller as ``run`` does; on failure, name the model(s) that fail."""
    from mmctl.errors import DesignError

    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            exp.controller()
    except (DesignError, *_NUMERIC) as exc:
        whole = f"{type(exc).__name__}: {exc}" if not isinstance(exc, DesignError) else str(exc)
    else:
        return True
    per_model = _per_model_design(cfg, exp)
    if per_model:
        findings.extend(per_model)
    else:
        findings.append(Finding("design", "mpc", f"expected a controller mmctl run can "
                                f"design, got {whole}", "error"))
    return False


def _per_model_design(cfg: Config, exp) -> list[Finding]:
    """One error per model whose own design fails (CARE, then the rest: DARE, ...)."""
    from dataclasses import replace

    from mmctl.core.controller import cost_weights, design
    from mmctl.core.ism import left_inverse, projected_dynamics
    from mmctl.core.models import MultiModel
    from mmctl.core.riccati import care_of_model
    from mmctl.errors import DesignError

    c = cfg.cfg
    st = exp.mpc
    B = cfg.B
    Bplus = left_inverse(B)
    sliding = st.dynamics == "sliding"
    if "nominal_model" in CONTROLLERS[c.controller.kind].options:  # one model of the N
        models = [c.controller.nominal_model - 1]
    else:
        models = list(range(cfg.N))
    out = []
    for a in models:
        Aa = cfg.A[a : a + 1]
        if sliding:
            Abar = projected_dynamics(Aa, B, Bplus)
            Qbar, S = cost_weights(Abar, Bplus, st.Q[a : a + 1], st.R[a : a + 1])
        else:
            Abar, Qbar, S = Aa, st.Q[a : a + 1], np.zeros((1, cfg.n, cfg.m))
        key = _model_key(cfg, a)
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore", RuntimeWarning)
                care_of_model(Abar[0], B, Qbar[0], S[0], st.R[a], a + 1, sliding)
        except DesignError as exc:
            if getattr(exc, "code", None) != "care":
                raise
            out.append(Finding("care", key, f"expected model {a + 1} with a stabilising CARE "
                               f"solution for {exc.what}, got none{exc.detail}", "error"))
            continue
        sub = MultiModel(cfg.A[a : a + 1], B)
        one = replace(st, Q=st.Q[a : a + 1], R=st.R[a : a + 1],
                      x_lower=st.x_lower[a : a + 1], x_upper=st.x_upper[a : a + 1])
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore", RuntimeWarning)
                design(sub, one)
        except (DesignError, *_NUMERIC) as exc:
            code = "dare" if st.terminal == "dare" and "discrete" in str(exc) else "design"
            out.append(Finding(code, key, f"expected model {a + 1} that mmctl can design "
                               f"(mpc.terminal: {st.terminal}), got {exc}", "error"))
    return out
