"""The boxes: U0 against U (``u0-degenerate``, ``u0-outside-u``), x0 against the state boxes
(``x0-outside-box``) and against the unstable modes the loop meets (``x0-unrecoverable``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mmctl.core.ism import left_inverse, projected_dynamics
from mmctl.core.modes import design_dynamics_name, format_eigenvalue, unstable_modes
from mmctl.diagnostics.findings import Finding
from mmctl.diagnostics.info import ModeCheck

if TYPE_CHECKING:
    from mmctl.build import Experiment
    from mmctl.config import Config


def input_box_findings(cfg: Config, *, ism_active: bool,
                       beta_max: float) -> tuple[str, bool, list[Finding]]:
    """U0 against U: a zero width, and U0 widened by beta_max (the ISM's u1) inside U.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    ism_active : bool
        ism.enabled and an ISM controller kind (u = u0 + u1, ||u1|| <= beta_max).
    beta_max : float
        ism.beta_max.

    Returns
    -------
    u0_key : str
        The config key U0 comes from (``mpc.u0_bounds`` or ``mpc.u_bounds``).
    inside : bool
        U0 widened by beta_max (by 0 without an ISM in use) is inside U.
    findings : list of Finding
        ``u0-degenerate``, ``u0-outside-u``, those that apply, in that order.
    """
    c = cfg.cfg
    m = cfg.m
    findings: list[Finding] = []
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
    shrink = beta_max if ism_active else 0.0
    lo_ok = bool(np.all(cfg.u0_lower - shrink >= cfg.u_lower - 1e-12))
    hi_ok = bool(np.all(cfg.u0_upper + shrink <= cfg.u_upper + 1e-12))
    if not (lo_ok and hi_ok):
        over = np.maximum(cfg.u_lower - (cfg.u0_lower - shrink), (cfg.u0_upper + shrink) -
                          cfg.u_upper)
        findings.append(Finding(
            "u0-outside-u", u0_key,
            f"U0 widened by beta_max = {shrink:g} is not inside U (mpc.u_bounds): u = u0 + u1 "
            f"can leave U by up to {np.round(np.maximum(over, 0), 6).tolist()}", "warning"))
    return u0_key, lo_ok and hi_ok, findings


def _box_key(cfg: Config, a: int) -> str:
    xb = cfg.cfg.mpc.x_bounds
    return f"mpc.x_bounds[{a}]" if isinstance(xb, list) else "mpc.x_bounds"


def x0_box_findings(cfg: Config) -> tuple[list[list[int]], list[Finding]]:
    """x0 against the state box of each model (the first sample is then softened).

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    outside : list of list of int
        Per model, the 1-based components of x0 outside its box.
    findings : list of Finding
        One ``x0-outside-box`` warning per model whose box x0 leaves.
    """
    n = cfg.n
    findings = []
    outside = []
    for a in range(cfg.N):
        lo, hi = cfg.x_lower[a], cfg.x_upper[a]
        bad = [i + 1 for i in range(n) if not lo[i] <= cfg.x0[i] <= hi[i]]
        outside.append(bad)
        if bad:
            findings.append(Finding(
                "x0-outside-box", _box_key(cfg, a),
                f"x0 is outside the state box of model {a + 1} (components {bad}, 1-based): the "
                "first sample is softened (slack recorded)", "warning"))
    return outside, findings


def mode_checks(cfg: Config, exp: Experiment, *, ism_active: bool,
                u0_key: str) -> list[ModeCheck]:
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
    c = cfg.cfg
    A = exp.A_true if exp.A_true is not None else cfg.A
    true = "_true" if exp.A_true is not None else ""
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
    times, models = exp.schedule.times, exp.schedule.models  # (the tank: its reference)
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

