"""Proposition 2 and the ISM gain: where beta(x) = min(gain |x| + offset, beta_max) exceeds
the bound g |x| + delta the proof needs (g = max||B+ A^a|| + gamma), and the findings
``ism-gain``, ``ism-offset``, ``ism-beta-max-x0``, ``ism-beta-max-phi``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from mmctl.diagnostics.findings import Finding

if TYPE_CHECKING:
    from mmctl.config import Config

def prop2_region(g: float, o: float, bmax: float, g2: float,
                 delta: float) -> tuple[float, float] | None:
    """Where beta(x) = min(g |x| + o, bmax) exceeds the bound g2 |x| + delta of Proposition 2.

    Parameters
    ----------
    g, o, bmax : float
        ism.gain, ism.offset, ism.beta_max.
    g2 : float
        The state gain of the bound (:func:`prop2_gain_bounds`).
    delta : float
        disturbance.delta.

    Returns
    -------
    tuple of float or None
        The radii r = |x| >= 0 where it holds, as an open interval (lo, hi) (hi may be inf);
        None where it holds for no r.
    """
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


@dataclass(frozen=True)
class Proposition2:
    """The values of Proposition 2 for a configuration (:func:`proposition2`).

    ``gain``, ``offset``, ``beta_max``: the ISM's beta(x) = min(gain |x| + offset, beta_max);
    ``gamma``, ``delta``: the disturbance bound ||phi|| <= gamma |x| + delta (A2); ``tight``
    and ``paper``: :func:`prop2_gain_bounds`; ``norm_x0`` = |x0|; ``region``:
    :func:`prop2_region`; ``zero``: :func:`prop2_zero_verdict`.
    """

    gain: float
    offset: float
    beta_max: float
    gamma: float
    delta: float
    tight: float
    paper: float
    norm_x0: float
    region: tuple[float, float] | None
    zero: ZeroVerdict


def proposition2(cfg: Config, Bplus: np.ndarray) -> Proposition2:
    """Proposition 2 for a configuration.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    Bplus : ndarray
        B+ (:func:`mmctl.core.ism.left_inverse`).

    Returns
    -------
    Proposition2
        The gains, the bound and where beta(x) meets it.
    """
    c = cfg.cfg
    gamma = c.disturbance.gamma if c.disturbance else 0.0
    delta = c.disturbance.delta if c.disturbance else 0.0
    g2, g2_paper = prop2_gain_bounds(cfg.A, Bplus, gamma)  # paper: core.ism.proposition2_gain
    g, o, bmax = c.ism.gain, c.ism.offset, c.ism.beta_max
    return Proposition2(g, o, bmax, gamma, delta, g2, g2_paper, float(np.linalg.norm(cfg.x0)),
                        prop2_region(g, o, bmax, g2, delta), prop2_zero_verdict(o, bmax, delta))


def proposition2_findings(p: Proposition2, sup: float | None) -> list[Finding]:
    """The warnings of an ISM in use against Proposition 2.

    Parameters
    ----------
    p : Proposition2
        :func:`proposition2` of the configuration.
    sup : float or None
        The sampled sup ||phi(t)|| (None without a disturbance expression).

    Returns
    -------
    list of Finding
        ``ism-gain``, ``ism-offset``, ``ism-beta-max-x0``, ``ism-beta-max-phi``, those that
        apply, in that order.
    """
    g, o, bmax, g2, delta, nx0 = p.gain, p.offset, p.beta_max, p.tight, p.delta, p.norm_x0
    region, zero = p.region, p.zero
    findings = []
    if g < g2:
        findings.append(Finding(
            "ism-gain", "ism.gain",
            f"{g:g} is below the Proposition 2 gain max||B+ A^a|| + gamma = {g2:.6g} "
            f"(max||B+ A^a|| = {g2 - p.gamma:.4g}, gamma = {p.gamma:g}; the paper's bound "
            f"||B+|| max||A^a|| + gamma = {p.paper:.6g}): "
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
    return findings
