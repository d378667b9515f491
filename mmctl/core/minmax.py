"""The optimal model weights mu° of eq. (27): a concave maximisation on the simplex.

V(mu) = min_U sum_alpha mu_alpha J_alpha(U) is concave (a minimum of functions affine in mu).
By the minimax theorem, without constraints max_mu V(mu) = min_U max_alpha J_alpha(U).

Certificate: the duality gap. For any mu on the simplex, with U(mu) the minimiser and
g_alpha = J_alpha(U(mu)) the model costs,

    V(mu) = mu^T g  <=  max_mu V  =  min_U max_alpha J_alpha  <=  max_alpha g_alpha,

so gap(mu) = max_alpha g_alpha - mu^T g bounds the suboptimality of both mu and U(mu). The
iteration stops when gap <= tol_abs + tol_rel * |V|.

Method: projected Newton. The gradient of V is g (Danskin) and its Hessian is
-G^T H(mu)^{-1} G with G = [H_alpha U + f_alpha]_alpha; each step maximises this local
quadratic model over the simplex (a small QP solved with piqp) and backtracks on V.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp
from scipy.linalg import cho_factor, cho_solve, solve_triangular


@dataclass(frozen=True)
class MuResult:
    """Result of :func:`solve_mu`.

    Attributes
    ----------
    mu
        Weights on the simplex.
    U
        Unconstrained minimiser of sum mu_alpha J_alpha.
    costs
        J_alpha(U) for each model.
    value
        V(mu) = mu^T costs.
    gap
        Duality gap max(costs) - value (the certificate).
    iterations
        Newton iterations taken.
    converged
        Whether the gap met the tolerance.
    """

    mu: np.ndarray
    U: np.ndarray
    costs: np.ndarray
    value: float
    gap: float
    iterations: int
    converged: bool


def model_costs(H: np.ndarray, f: np.ndarray, c: np.ndarray, U: np.ndarray) -> np.ndarray:
    """J_alpha(U) = 1/2 U^T H_alpha U + f_alpha^T U + c_alpha for every model."""
    return (0.5 * (H @ U) + f) @ U + c


def weighted(mu: np.ndarray, H: np.ndarray) -> np.ndarray:
    """sum_alpha mu_alpha H_alpha for a stack H of shape (N, ...)."""
    return (mu @ H.reshape(H.shape[0], -1)).reshape(H.shape[1:])


def _minimiser(H: np.ndarray, f: np.ndarray, mu: np.ndarray):
    cf = cho_factor(weighted(mu, H), lower=True, check_finite=False)
    U = -cho_solve(cf, mu @ f, check_finite=False)
    return cf, U


def _simplex_qp(K: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """argmin 1/2 v^T K v - b^T v over the simplex (K positive semidefinite)."""
    N = b.size
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = 1e-12
    solver.settings.eps_rel = 1e-12
    solver.settings.eps_duality_gap_abs = 1e-14
    solver.settings.eps_duality_gap_rel = 1e-14
    solver.settings.verbose = False
    solver.setup(
        np.asfortranarray(K + 1e-14 * np.eye(N)), -b, np.ones((1, N)), np.ones(1), None,
        None, None, np.zeros(N), np.full(N, np.inf),
    )
    status = solver.solve()
    if status != piqp.PIQP_SOLVED:
        return None
    v = np.clip(np.asarray(solver.result.x), 0.0, None)
    total = v.sum()
    return v / total if total > 0 else np.full(N, 1.0 / N)


def project_simplex(v: np.ndarray) -> np.ndarray:
    """Euclidean projection onto the simplex (sort-based, exact)."""
    u = np.sort(v)[::-1]
    css = np.cumsum(u) - 1.0
    k = np.arange(1, v.size + 1)
    rho = np.nonzero(u - css / k > 0)[0][-1]
    return np.maximum(v - css[rho] / (rho + 1), 0.0)


def solve_mu(
    H: np.ndarray,
    f: np.ndarray,
    c: np.ndarray,
    mu0: np.ndarray | None = None,
    tol_abs: float = 1e-14,
    tol_rel: float = 1e-10,
    max_iter: int = 50,
    support_tol: float = 1e-9,
) -> MuResult:
    """Maximise V(mu) on the simplex, eq. (27), starting from ``mu0`` (warm start).

    Parameters
    ----------
    H
        (N, nu, nu) condensed Hessians, each positive definite.
    f
        (N, nu) linear terms F_alpha w0^alpha at the current state.
    c
        (N,) constants 1/2 w0^T Y_alpha w0.
    """
    N = H.shape[0]
    mu = np.full(N, 1.0 / N) if mu0 is None else project_simplex(np.asarray(mu0, dtype=float))
    # V is homogeneous of degree 2 in the state: solve for the state scaled to unit cost, so
    # that the tolerances mean the same thing at x0 and near the origin.
    scale2 = float(np.max(c)) if c.size else 0.0
    if not scale2 > 0.0:  # x = 0: U = 0 and every cost is zero
        nu = H.shape[1]
        return MuResult(mu, np.zeros(nu), np.zeros(N), 0.0, 0.0, 0, True)
    scale = np.sqrt(scale2)
    res = _solve_scaled(H, f / scale, c / scale2, mu, tol_abs, tol_rel, max_iter, support_tol)
    return MuResult(res.mu, res.U * scale, res.costs * scale2, res.value * scale2,
                    res.gap * scale2, res.iterations, res.converged)


def _solve_scaled(
    H: np.ndarray, f: np.ndarray, c: np.ndarray, mu: np.ndarray, tol_abs: float, tol_rel: float,
    max_iter: int, support_tol: float,
) -> MuResult:
    cf, U = _minimiser(H, f, mu)
    g = model_costs(H, f, c, U)
    it = 0
    converged = False

    # costs are evaluated as c + f^T U + U^T H U / 2 with c = max cost at U = 0 equal to 1
    # after scaling: below ~1e3 eps the gap is rounding noise
    floor = 1e3 * np.finfo(float).eps * float(np.max(np.abs(c)))

    def tolerance(value: float) -> float:
        return tol_abs + tol_rel * abs(value) + floor

    while True:
        value = float(mu @ g)
        gap = float(g.max() - value)
        if gap <= tolerance(value):
            converged = True
            break
        if it >= max_iter:
            break
        it += 1
        G = (H @ U + f).T
        W = solve_triangular(cf[0], G, lower=True, check_finite=False)
        K = W.T @ W
        nu = _simplex_qp(K, g + K @ mu)
        if nu is None:  # the subproblem failed: stop with the current certificate
            break
        d = nu - mu
        slope = float(g @ d)
        if not slope > 0.0:  # no ascent direction left at this precision
            break
        step = 1.0
        while True:
            trial = np.clip(mu + step * d, 0.0, None)
            trial /= trial.sum()
            cf_t, U_t = _minimiser(H, f, trial)
            g_t = model_costs(H, f, c, U_t)
            if trial @ g_t >= value + 1e-4 * step * slope:
                break
            step *= 0.5
            if step < 1e-10:
                break
        if step < 1e-10:  # no ascent left at this precision: stop with the current certificate
            break
        mu, cf, U, g = trial, cf_t, U_t, g_t

    # Clean the support: weights that are zero to solver accuracy become exactly zero when
    # the certificate still holds for the cleaned weights.
    small = mu < support_tol
    if small.any() and not small.all():
        mu_c = np.where(small, 0.0, mu)
        mu_c /= mu_c.sum()
        _, U_c = _minimiser(H, f, mu_c)
        g_c = model_costs(H, f, c, U_c)
        v_c = float(mu_c @ g_c)
        gap_c = float(g_c.max() - v_c)
        if gap_c <= max(gap, tolerance(v_c)):
            mu, U, g, value, gap = mu_c, U_c, g_c, v_c, gap_c
    return MuResult(mu, U, g, float(mu @ g), float(g.max() - mu @ g), it, converged)
