"""Design linter: derived values and findings of a validated configuration (no I/O, no printing).

:func:`diagnose` returns the values ``mmctl info`` prints (dimensions, Proposition 2, the
disturbance bound, U and U0, x0 against the state boxes, time constants, the nonlinear plant's
drift) and a list of :class:`Finding`: ``error`` (``mmctl run`` would refuse the
configuration) or ``warning`` (it runs, but an assumption of the paper does not hold).

The design check calls the same code ``mmctl run`` calls (``experiment.build(cfg).controller()``),
so ``mmctl validate`` refuses exactly what ``run`` refuses, then names the model.

:func:`input_matrix_finding` (numpy only) is also called by :func:`mmctl.config.validate`, so
that an unusable B is refused when any command loads the configuration, before any
factorisation can fail. This module imports numpy only at import time; scipy and the solvers
are imported by :func:`diagnose`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    from mmctl.config import Config

Severity = Literal["error", "warning"]

#: largest accepted condition number of B: B+ = (B^T B)^{-1} B^T squares it (1e16 ~ 1/eps)
B_MAX_CONDITION = 1e8
#: singular values of B outside [B_MIN_SINGULAR, B_MAX_SINGULAR] make B^T B under/overflow
B_MIN_SINGULAR = 1e-150
B_MAX_SINGULAR = 1e150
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
    "ism-gain": "warning: ism.gain is below the Proposition 2 gain ||B+|| max||A^a|| + gamma",
    "ism-offset": "warning: ism.offset is below disturbance.delta",
    "ism-beta-max-x0": "warning: beta_max caps beta at x0 (beta_max < gain |x0| + offset)",
    "ism-beta-max-phi": "warning: beta_max does not exceed the disturbance (sampled sup||phi||, "
                        "or delta): the sliding mode cannot be enforced",
    "disturbance-delta": "warning: the sampled sup||phi(t)|| exceeds disturbance.delta",
    "disturbance-gamma": "warning: a state-dependent phi(t, x) exceeds gamma ||x|| + delta at "
                         "sampled states (its state gain exceeds disturbance.gamma)",
    "ism-gain-phi-state": "warning: ism.gain is below ||B+|| max||A^a|| + the state gain that "
                          "phi(t, x) shows at sampled states",
    "ism-gain-mismatch": "warning: ism.gain is below ||B+|| max||A_true^a|| + gamma of the "
                         "simulated (mismatched) models",
    "noise-unbounded": "warning: Gaussian noise (white, band_limited) without clip_to_delta: "
                       "Assumption A2 cannot hold at every step",
    "u0-degenerate": "warning: U0 has zero width in an input (lower == upper)",
    "u0-outside-u": "warning: U0 widened by beta_max is not inside U (u = u0 + u1 can leave U)",
    "same-dynamics": "warning: all prediction models have the same dynamics (the min-max is "
                     "then trivial)",
    "x0-outside-box": "warning: x0 is outside the state box of a model (the first sample is "
                      "softened)",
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
    prop2_gain: float
    norm_x0: float
    beta_x0: float  # gain |x0| + offset (uncapped)
    beta_required_x0: float  # prop2_gain |x0| + delta
    prop2_region: tuple[float, float] | None  # |x| in (lo, hi) where beta(x) > g|x| + delta
    prop2_at_zero: bool  # min(offset, beta_max) > delta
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
    """Rank, conditioning and scale of B (numpy only): an error Finding on ``plant.B`` or None.

    B+ = (B^T B)^{-1} B^T squares the condition number of B and its singular values, so a
    condition number above :data:`B_MAX_CONDITION`, or singular values outside
    [:data:`B_MIN_SINGULAR`, :data:`B_MAX_SINGULAR`], leave no usable left inverse.
    """
    n, m = B.shape
    with np.errstate(all="ignore"):
        try:
            sv = np.linalg.svd(B, compute_uv=False)
        except np.linalg.LinAlgError:
            return Finding("b-rank", "plant.B", "expected a matrix whose singular values can be "
                           "computed, got an SVD that does not converge", "error")
    shown = np.array2string(sv, precision=3)
    if m > n or sv.size < m or sv[-1] == 0 or not np.all(np.isfinite(sv)) or \
            sv[-1] <= sv[0] * max(n, m) * np.finfo(float).eps:
        return Finding("b-rank", "plant.B", f"expected full column rank m = {m} (Assumption A3), "
                       f"got singular values {shown}", "error")
    cond = float(sv[0] / sv[-1])
    if cond > B_MAX_CONDITION:
        return Finding("b-condition", "plant.B", f"expected a condition number <= "
                       f"{B_MAX_CONDITION:g} (B+ = (B^T B)^-1 B^T squares it), got {cond:.3g} "
                       f"(singular values {shown})", "error")
    if sv[-1] < B_MIN_SINGULAR or sv[0] > B_MAX_SINGULAR:
        return Finding("b-scale", "plant.B", f"expected singular values in [{B_MIN_SINGULAR:g}, "
                       f"{B_MAX_SINGULAR:g}] (B^T B must not under- or overflow), got {shown}",
                       "error")
    return None


def require_usable_input_matrix(B: np.ndarray) -> None:
    """Raise :class:`~mmctl.errors.ConfigError` on ``plant.B`` when B has no usable left inverse."""
    f = input_matrix_finding(B)
    if f is not None:
        from mmctl.errors import ConfigError

        expected, _, got = f.message.removeprefix("expected ").partition(", got ")
        raise ConfigError(f.key, f"{expected} [{f.code}]", got or None)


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


def _unreachable_modes(A: np.ndarray, B: np.ndarray, Q: np.ndarray) -> tuple[list, list]:
    """Eigenvalues of A with Re >= 0 that B cannot reach (PBH) and that Q does not see."""
    n = A.shape[0]
    scale = max(1.0, float(np.linalg.norm(A, 2)))
    ev = np.linalg.eigvals(A)
    Qh = _psd_sqrt(Q)
    unreach, unobs = [], []
    for lam in ev:
        if lam.real < -1e-9 * scale:
            continue
        M = lam * np.eye(n) - A
        sv = np.linalg.svd(np.hstack([M, B.astype(complex)]), compute_uv=False)
        if sv[n - 1] <= 1e-8 * max(1.0, sv[0]):
            unreach.append(lam)
        sv = np.linalg.svd(np.vstack([M, Qh.astype(complex)]), compute_uv=False)
        if sv[n - 1] <= 1e-8 * max(1.0, sv[0]):
            unobs.append(lam)
    return _dedupe(unreach), _dedupe(unobs)


def _psd_sqrt(Q: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (Q + Q.T))
    return (V * np.sqrt(np.clip(w, 0, None))).T


def _dedupe(vals: list) -> list:
    out: list = []
    for v in vals:
        if not any(abs(v - u) <= 1e-9 * max(1.0, abs(v)) for u in out):
            out.append(v)
    return out


def _fmt_eigs(vals: list) -> str:
    def one(v: complex) -> str:
        return f"{v.real:.4g}" if abs(v.imag) < 1e-12 else f"{v.real:.4g}{v.imag:+.4g}j"

    return ", ".join(one(v) for v in vals)


def region_text(region: tuple[float, float] | None, at_zero: bool, g2: float,
                delta: float) -> str:
    """Where beta(x) > g2 |x| + delta holds (Proposition 2), in words."""
    text = f"beta(x) > {g2:.6g} |x| + {delta:g} holds "
    if region is None:
        return text + "for no x" + ("" if at_zero else ": Proposition 2 guarantees the sliding "
                                    "mode nowhere")
    lo, hi = region
    if lo == 0 and hi == np.inf:
        return text + "for every x" + ("" if at_zero else " except x = 0 (offset = delta: "
                                       "equality there)")
    if lo == 0 and at_zero:
        return text + f"only for |x| < {hi:.4g}"
    return text + f"only for {lo:.4g} < |x| < {hi:.4g}"


# ------------------------------------------------------------------------------------------
def diagnose(cfg: Config) -> Diagnostics:
    """Derived values and findings of a configuration validated by :func:`mmctl.config.validate`."""
    from mmctl.config import uses_ism
    from mmctl.core.ism import left_inverse, projected_dynamics
    from mmctl.core.models import four_tank_time_constants
    from mmctl.experiment import build, sup_disturbance_norm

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
    g2 = bplus_norm * max_a + gamma  # = core.ism.proposition2_gain
    nx0 = float(np.linalg.norm(cfg.x0))
    g, o, bmax = c.ism.gain, c.ism.offset, c.ism.beta_max
    region = _prop2_region(g, o, bmax, g2, delta)
    at_zero = min(o, bmax) > delta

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
                f"{g:g} is below the Proposition 2 gain ||B+|| max||A^a|| + gamma = {g2:.6g} "
                f"(||B+|| = {bplus_norm:.4g}, max||A^a|| = {max_a:.4g}, gamma = {gamma:g}): "
                f"{region_text(region, at_zero, g2, delta)}", "warning"))
        if o < delta:
            findings.append(Finding(
                "ism-offset", "ism.offset",
                f"{o:g} is below disturbance.delta = {delta:g}: near x = 0 beta(x) < ||phi|| "
                "can happen and the reaching condition of Proposition 2 fails", "warning"))
        bx0 = g * nx0 + o
        need_x0 = g2 * nx0 + delta
        if bmax < bx0:
            where = region_text(region, at_zero, g2, delta)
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
                       bplus_norm=bplus_norm, max_a=max_a, horizon=horizon)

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
    if same and kind not in ("ism_nominal", "nominal"):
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
        max_A_norm=max_a, prop2_gain=g2, norm_x0=nx0, beta_x0=g * nx0 + o,
        beta_required_x0=g2 * nx0 + delta, prop2_region=region, prop2_at_zero=at_zero,
        sup_phi=sup, phi_horizon=None if sup is None else horizon,
        u_lower=cfg.u_lower, u_upper=cfg.u_upper, u0_lower=cfg.u0_lower, u0_upper=cfg.u0_upper,
        u0_source=cfg.u0_source, u0_key=u0_key, u0_plus_beta_inside_u=lo_ok and hi_ok,
        x0_outside=outside, time_constants=tcs, eigenvalues=eigs, tank=tank,
        Ts=exp.sim.Ts, step=exp.sim.step, steps_per_sample=K, total_steps=exp.sim.total_steps,
        samples=-(-exp.sim.total_steps // K), same_dynamics=bool(same), design_ok=design_ok,
        findings=findings, uncertainty=unc,
    )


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
                 bplus_norm: float, max_a: float, horizon: float) -> UncertaintyInfo:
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
        need = bplus_norm * max_a + state_gain
        if ism_active and g < need:
            findings.append(Finding(
                "ism-gain-phi-state", "ism.gain",
                f"{g:g} is below ||B+|| max||A^a|| + {state_gain:.4g} (the sampled state gain of "
                f"phi) = {need:.6g}: Proposition 2 fails where beta(x) is not capped, and the "
                "sliding mode can be lost", "warning"))
    prop2_true = None
    if cfg.A_true is not None:
        a_true = float(max(np.linalg.norm(Ai, 2) for Ai in cfg.A_true))
        prop2_true = bplus_norm * a_true + gamma
        if ism_active and g < prop2_true:
            findings.append(Finding(
                "ism-gain-mismatch", "ism.gain",
                f"{g:g} is below the Proposition 2 gain of the simulated models, ||B+|| "
                f"max||A_true^a|| + gamma = {prop2_true:.6g} (max||A_true^a|| = {a_true:.4g}; "
                f"the controller's models give {bplus_norm * max_a + gamma:.6g})", "warning"))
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
    from mmctl.core.riccati import care
    from mmctl.errors import DesignError

    c = cfg.cfg
    st = exp.mpc
    B = cfg.B
    Bplus = left_inverse(B)
    sliding = st.dynamics == "sliding"
    if c.controller.kind in ("ism_nominal", "nominal"):
        models = [c.controller.nominal_model - 1]
    else:
        models = list(range(cfg.N))
    out = []
    for a in models:
        Aa = cfg.A[a : a + 1]
        if sliding:
            Abar = projected_dynamics(Aa, B, Bplus)
            Qbar, S = cost_weights(Abar, Bplus, st.Q[a : a + 1], st.R[a : a + 1])
            what = f"Abar^{a + 1} = (I - B B+) A^{a + 1}"
        else:
            Abar, Qbar, S = Aa, st.Q[a : a + 1], np.zeros((1, cfg.n, cfg.m))
            what = f"A^{a + 1} (no ISM: the plant dynamics)"
        key = _model_key(cfg, a)
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore", RuntimeWarning)
                care(Abar[0], B, Qbar[0], S[0], st.R[a])
        except (DesignError, *_NUMERIC) as exc:
            detail = ""
            try:
                unreach, unobs = _unreachable_modes(Abar[0], B, Qbar[0])
            except _NUMERIC:
                unreach, unobs = [], []
            if unreach:
                detail += f"; eigenvalue(s) {_fmt_eigs(unreach)} of {what} not reachable from B"
            if unobs:
                detail += (f"; eigenvalue(s) {_fmt_eigs(unobs)} on or right of the imaginary axis "
                           f"not seen by mpc.Q of model {a + 1}")
            if not detail:
                detail = f" ({exc})"
            out.append(Finding("care", key, f"expected model {a + 1} with a stabilising CARE "
                               f"solution for {what}, got none{detail}", "error"))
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
