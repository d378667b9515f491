"""Zero-order-hold discretisation of dynamics and of quadratic costs (Van Loan)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm


def zoh(A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH: Ad = e^{A Ts}, Bd = int_0^Ts e^{A t} dt B, as under eq. (23).

    Computed from one block exponential expm([[A, B], [0, 0]] Ts).
    """
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * Ts)
    return E[:n, :n], E[:n, n:]


def zoh_cost(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, S: np.ndarray, R: np.ndarray, Ts: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discrete equivalent of the continuous stage cost of eq. (13) under ZOH.

    For x' = A x + B u with u held constant over [0, Ts],

        int_0^Ts (x^T Q x - 2 x^T S u + u^T R u) dt = x0^T Qd x0 + 2 x0^T Md u + u^T Rd u

    (note the minus sign of the cross term, as in (13) and (16)). Van Loan's method: with
    C = [[A, B], [0, 0]] and W = [[Q, -S], [-S^T, R]], the integral of e^{C^T t} W e^{C t}
    is E22^T E12 where E = expm([[-C^T, W], [0, C]] Ts).

    Returns
    -------
    Qd, Md, Rd
        Shapes (n, n), (n, m), (m, m).
    """
    n, m = B.shape
    k = n + m
    C = np.zeros((k, k))
    C[:n, :n] = A
    C[:n, n:] = B
    W = np.zeros((k, k))
    W[:n, :n] = Q
    W[:n, n:] = -S
    W[n:, :n] = -S.T
    W[n:, n:] = R
    M = np.zeros((2 * k, 2 * k))
    M[:k, :k] = -C.T
    M[:k, k:] = W
    M[k:, k:] = C
    E = expm(M * Ts)
    Wd = E[k:, k:].T @ E[:k, k:]
    Wd = 0.5 * (Wd + Wd.T)
    return Wd[:n, :n], Wd[:n, n:], Wd[n:, n:]


def paper_cost(
    Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, S: np.ndarray, R: np.ndarray, Ts: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's literal stage weights Ts * Gamma of eq. (24).

    Gamma is the integrand of (13) evaluated at the right end point x_{k+1} = Ad x + Bd u:
    Gamma11 = Ad^T Q Ad, Gamma12 = Ad^T (Q Bd - S), Gamma22 = Bd^T Q Bd - Bd^T S - S^T Bd + R.
    Returned in the convention of :func:`zoh_cost` (x^T Qd x + 2 x^T Md u + u^T Rd u).
    """
    Qd = Ts * (Ad.T @ Q @ Ad)
    Md = Ts * (Ad.T @ (Q @ Bd - S))
    Rd = Ts * (Bd.T @ Q @ Bd - Bd.T @ S - S.T @ Bd + R)
    return 0.5 * (Qd + Qd.T), Md, 0.5 * (Rd + Rd.T)


def sampled_cost(
    Q: np.ndarray, S: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The discrete-time design's stage weights: the integrand of (13) at the sample itself.

    x_k^T Q x_k - 2 x_k^T S u_k + u_k^T R u_k, with no Ts factor (``mpc.cost_discretization:
    sampled``; a discrete-time MPC's ``lterm(x_k, u_k)``). Returned in the convention of
    :func:`zoh_cost` (x^T Qd x + 2 x^T Md u + u^T Rd u), so Md = -S.
    """
    return 0.5 * (Q + Q.T), -np.array(S, dtype=float), 0.5 * (R + R.T)
