"""Integral sliding mode component, eqs. (5)-(10) and Proposition 2."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmctl.core.models import MultiModel


def left_inverse(B: np.ndarray) -> np.ndarray:
    """Moore-Penrose left inverse B+ = (B^T B)^{-1} B^T, so that B+ B = I (eq. (5))."""
    return np.linalg.solve(B.T @ B, B.T)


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
        return min(self.gain * float(np.linalg.norm(x)) + self.offset, self.beta_max)

    def sliding_variable(self, x: np.ndarray, x0: np.ndarray, int_u0: np.ndarray) -> np.ndarray:
        """s = B+ (x - x0) - int_0^t u0, eq. (5)."""
        return self.Bplus @ (x - x0) - int_u0

    def u1(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Discontinuous term of eq. (6); zero when disabled or when s = 0 exactly."""
        norm = float(np.linalg.norm(s))
        if not self.enabled or norm == 0.0:
            return np.zeros_like(s)
        return -self.beta(x) * s / norm
