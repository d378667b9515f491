"""Condensed predictions and costs: J_alpha(U) = 1/2 U^T H U + U^T F w0 + 1/2 w0^T Y w0."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Condensed:
    """Condensed form of one model over a horizon Np (docs/paper-notes.md, "The min-max problem").

    For U = [u_0; ...; u_{Np-1}] and the model's initial coordinates w0:

    * cost  J(U) = 1/2 U^T H U + U^T F w0 + 1/2 w0^T Y w0, with
      J = 1/2 sum_j (w_j^T Qd w_j + 2 w_j^T Md u_j + u_j^T Rd u_j) + 1/2 w_Np^T P w_Np;
    * predicted states x_1..x_Np stacked: X = Phi w0 + Gam U (x = C w).
    """

    H: np.ndarray
    F: np.ndarray
    Y: np.ndarray
    Phi: np.ndarray
    Gam: np.ndarray


def condense(
    Ad: np.ndarray,
    Bd: np.ndarray,
    Qd: np.ndarray,
    Md: np.ndarray,
    Rd: np.ndarray,
    P: np.ndarray,
    C: np.ndarray,
    Np: int,
) -> Condensed:
    """Condense one model w_{j+1} = Ad w_j + Bd u_j with stage weights (Qd, Md, Rd), terminal P."""
    n, m = Bd.shape
    nu = m * Np
    H = np.zeros((nu, nu))
    F = np.zeros((nu, n))
    Y = np.zeros((n, n))
    Phi_x = np.zeros((Np * n, n))
    Gam_x = np.zeros((Np * n, nu))
    Phi_j = np.eye(n)
    Gam_j = np.zeros((n, nu))
    for j in range(Np):
        Sj = np.zeros((m, nu))
        Sj[:, j * m : (j + 1) * m] = np.eye(m)
        MS = Md @ Sj
        H += Gam_j.T @ Qd @ Gam_j + Gam_j.T @ MS + MS.T @ Gam_j + Sj.T @ Rd @ Sj
        F += Gam_j.T @ Qd @ Phi_j + MS.T @ Phi_j
        Y += Phi_j.T @ Qd @ Phi_j
        Gam_j = Ad @ Gam_j + Bd @ Sj
        Phi_j = Ad @ Phi_j
        Phi_x[j * n : (j + 1) * n] = C @ Phi_j
        Gam_x[j * n : (j + 1) * n] = C @ Gam_j
    H += Gam_j.T @ P @ Gam_j
    F += Gam_j.T @ P @ Phi_j
    Y += Phi_j.T @ P @ Phi_j
    return Condensed(0.5 * (H + H.T), F, 0.5 * (Y + Y.T), Phi_x, Gam_x)
