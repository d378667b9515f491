"""Integral sliding mode component, eqs. (5)-(10) and Proposition 2.

The ISM law (5)-(6) is written once, in :func:`sum_squares`, :func:`ism_beta`,
:func:`sliding_variable_into` and :func:`ism_u1_into`: scalar loops on numpy arrays that
numba can compile. The fine-step kernel (:mod:`mmctl.core.kernel`) calls compiled copies of
them, :class:`ISMLaw` the plain Python ones, so that both perform the same floating-point
operations in the same order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # no import cycle: models imports this module
    from mmctl.core.models import MultiModel


def sum_squares(v) -> float:
    """||v||^2, summed in index order."""
    acc = 0.0
    for i in range(v.shape[0]):
        acc += v[i] * v[i]
    return acc


def ism_beta(xx: float, gain: float, offset: float, beta_max: float) -> float:
    """beta(x) = min(gain ||x|| + offset, beta_max) of eq. (6), from xx = ||x||^2."""
    beta = gain * np.sqrt(xx) + offset
    if beta > beta_max:
        beta = beta_max
    return beta


def sliding_variable_into(Bp, x, x0, int_u0, s) -> float:
    """s <- B+ (x - x0) - int_0^t u0 (eq. (5)) in place; returns ||s||^2."""
    ss = 0.0
    for i in range(s.shape[0]):
        si = -int_u0[i]
        for k in range(x.shape[0]):
            si += Bp[i, k] * (x[k] - x0[k])
        s[i] = si
        ss += si * si
    return ss


def ism_u1_into(xx, s, ss, gain, offset, beta_max, enabled, u1) -> None:
    """u1 <- -beta(x) s / ||s|| (eq. (6)) in place, from xx = ||x||^2 and ss = ||s||^2;
    zero when the ISM is disabled or s = 0 exactly."""
    coef = 0.0
    if enabled and ss > 0.0:
        coef = -ism_beta(xx, gain, offset, beta_max) / np.sqrt(ss)
    for i in range(s.shape[0]):
        u1[i] = coef * s[i]


def left_inverse(B: np.ndarray) -> np.ndarray:
    """Moore-Penrose left inverse B+ = (B^T B)^{-1} B^T, so that B+ B = I (eq. (5))."""
    return np.linalg.solve(B.T @ B, B.T)


def nominal_input_box(u_lower: np.ndarray, u_upper: np.ndarray,
                      beta_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The box U0 of the MPC input u0 from the box U of the applied input u = u0 + u1: U
    shrunk by beta_max in every component, (11), so that u0 + u1 stays in U whatever the ISM's
    ||u1||_inf <= beta_max (beta_max = 0 without ISM: U0 = U).

    Parameters
    ----------
    u_lower, u_upper
        (m,) the box U (``mpc.u_bounds``; +-inf where unbounded).
    beta_max
        The ISM's cap ``ism.beta_max`` (0 without ISM).

    Returns
    -------
    tuple of ndarray
        (m,) lower and upper bounds of U0 (lower > upper when U is narrower than 2 beta_max).
    """
    return u_lower + beta_max, u_upper - beta_max


def projected_dynamics(A: np.ndarray, B: np.ndarray, Bplus: np.ndarray) -> np.ndarray:
    """Sliding-mode dynamics Abar = (I - B B+) A of eq. (8); works on one or a stack of A."""
    n = B.shape[0]
    return (np.eye(n) - B @ Bplus) @ A


def proposition2_gain(model: MultiModel, gamma: float = 0.0) -> float:
    """State gain of Proposition 2: ||B+||_2 * max_alpha ||A^alpha||_2 + gamma.

    beta(x) must exceed (this gain) * ||x|| + delta for the sliding mode to hold.
    """
    Bplus = left_inverse(model.B)
    a = max(np.linalg.norm(Ai, 2) for Ai in model.A)
    return float(np.linalg.norm(Bplus, 2) * a + gamma)


@dataclass(frozen=True)
class ISMLaw:
    """Unit-vector ISM law u1 = -beta(x) s / ||s|| of eq. (6).

    beta(x) = min(gain * ||x|| + offset, beta_max). The cap beta_max is the paper's
    beta_bar: it is what (11) removes from the input box, so u = u0 + u1 stays in U.

    Attributes
    ----------
    Bplus
        Left inverse of B, shape (m, n).
    gain, offset, beta_max
        Coefficients of beta(x).
    enabled
        When False, u1 = 0 (the sliding variable is still computed and recorded).
    """

    Bplus: np.ndarray
    gain: float
    offset: float
    beta_max: float
    enabled: bool = True

    def beta(self, x: np.ndarray) -> float:
        """Amplitude beta(x) of eq. (6), capped at beta_max."""
        x = np.asarray(x, dtype=float)
        return float(ism_beta(sum_squares(x), self.gain, self.offset, self.beta_max))

    def sliding_variable(self, x: np.ndarray, x0: np.ndarray, int_u0: np.ndarray) -> np.ndarray:
        """s = B+ (x - x0) - int_0^t u0, eq. (5)."""
        Bp = np.asarray(self.Bplus, dtype=float)
        s = np.empty(Bp.shape[0])
        sliding_variable_into(Bp, np.asarray(x, dtype=float), np.asarray(x0, dtype=float),
                              np.asarray(int_u0, dtype=float), s)
        return s

    def u1(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Discontinuous term of eq. (6); zero when disabled or when s = 0 exactly."""
        s = np.asarray(s, dtype=float)
        out = np.empty_like(s)
        ism_u1_into(sum_squares(np.asarray(x, dtype=float)), s, sum_squares(s), self.gain,
                    self.offset, self.beta_max, bool(self.enabled), out)
        return out
