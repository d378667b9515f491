"""The optimal model weights mu° of eq. (27): a concave maximisation on the simplex.

V(mu) = min_U sum_alpha mu_alpha J_alpha(U) is concave (a minimum of functions affine in mu).
By the minimax theorem, without constraints max_mu V(mu) = min_U max_alpha J_alpha(U).

Certificate: the duality gap. For any mu on the simplex, with U(mu) the minimiser and
g_alpha = J_alpha(U(mu)) the model costs,

    V(mu) = mu^T g  <=  max_mu V  =  min_U max_alpha J_alpha  <=  max_alpha g_alpha,

so gap(mu) = max_alpha g_alpha - mu^T g bounds the suboptimality of both mu and U(mu). The
iteration stops when gap <= tol_abs + tol_rel * |V| (plus a rounding floor).

Method: projected Newton. The gradient of V is g (Danskin) and its Hessian is
-G^T H(mu)^{-1} G with G = [H_alpha U + f_alpha]_alpha; each step maximises this local
quadratic model over the simplex (a small QP, :func:`simplex_qp`, solved exactly by an
active-set method) and backtracks on V. Every quantity is a small dense matrix: one inverse
of H(mu) = sum mu_alpha H_alpha per evaluated mu, vectorised over the models; at a one-hot mu
(a single worst model, the common case) the inverse is precomputed, so that a warm-started
sample whose certificate already holds costs one matrix-vector product per model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class MuResult:
    """Result of :func:`solve_mu` / :meth:`MuSolver.solve`.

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
    Hinv
        The inverse of H(mu) = sum mu_alpha H_alpha (the QP's Hessian at mu), or None.
    """

    mu: np.ndarray
    U: np.ndarray
    costs: np.ndarray
    value: float
    gap: float
    iterations: int
    converged: bool
    Hinv: np.ndarray | None = None


def model_costs(H: np.ndarray, f: np.ndarray, c: np.ndarray, U: np.ndarray) -> np.ndarray:
    """J_alpha(U) = 1/2 U^T H_alpha U + f_alpha^T U + c_alpha for every model."""
    return (0.5 * (H @ U) + f) @ U + c


def weighted(mu: np.ndarray, H: np.ndarray) -> np.ndarray:
    """sum_alpha mu_alpha H_alpha for a stack H of shape (N, ...)."""
    return (mu @ H.reshape(H.shape[0], -1)).reshape(H.shape[1:])


def project_simplex(v: np.ndarray) -> np.ndarray:
    """Euclidean projection onto the simplex (sort-based, exact)."""
    u = np.sort(v)[::-1]
    css = np.cumsum(u) - 1.0
    k = np.arange(1, v.size + 1)
    rho = np.nonzero(u - css / k > 0)[0][-1]
    return np.maximum(v - css[rho] / (rho + 1), 0.0)


def simplex_qp(K: np.ndarray, b: np.ndarray, max_iter: int | None = None,
               start: np.ndarray | None = None) -> np.ndarray:
    """argmin 1/2 v^T K v - b^T v  s.t.  sum(v) = 1, v >= 0 (K positive semidefinite).

    Primal active-set method started at the best vertex: each iteration solves the
    equality-constrained problem on the free set F (the KKT system [K_FF 1; 1^T 0]); a
    negative component is met by a step to the boundary that frees it, a negative multiplier
    of a fixed component adds it to F. K is regularised by 1e-12 of its scale, so the method
    terminates in finitely many steps; it returns a point of the simplex. ``start`` (a point
    of the simplex, e.g. the current mu) starts it there with F its support instead.
    """
    N = b.size
    if N == 1:
        return np.ones(1)
    scale = max(float(np.abs(np.diag(K)).max()), float(np.abs(b).max()), 1e-300)
    Kr = K + (1e-12 * scale) * np.eye(N)
    if start is not None:
        v = np.array(start, dtype=float)
        free = v > 0.0
    else:
        j = int(np.argmax(b - 0.5 * np.diag(Kr)))
        v = np.zeros(N)
        v[j] = 1.0
        free = np.zeros(N, dtype=bool)
        free[j] = True
    tol = 1e-13 * scale
    for _ in range(max_iter or 10 * N + 10):
        F = np.nonzero(free)[0]
        k = F.size
        KKT = np.empty((k + 1, k + 1))
        KKT[:k, :k] = Kr[np.ix_(F, F)]
        KKT[:k, k] = 1.0
        KKT[k, :k] = 1.0
        KKT[k, k] = 0.0
        rhs = np.empty(k + 1)
        rhs[:k] = b[F]
        rhs[k] = 1.0
        try:
            sol = np.linalg.solve(KKT, rhs)
        except np.linalg.LinAlgError:
            break
        y = sol[:k]
        if np.all(y >= 0.0):
            v[:] = 0.0
            v[F] = y
            lam = sol[k]
            s = Kr @ v - b + lam  # multipliers of v >= 0; must be >= 0 off the free set
            s[free] = np.inf
            i = int(np.argmin(s))
            if s[i] >= -tol:
                break
            free[i] = True
        else:
            vF = v[F]
            dec = y < vF
            ratios = np.full(k, np.inf)
            ratios[dec] = vF[dec] / (vF[dec] - y[dec])
            t = min(1.0, float(ratios.min()))
            v[F] = vF + t * (y - vF)
            out = F[(v[F] <= 1e-15) & dec] if t < 1.0 else F[y < 0]
            if out.size == 0:
                out = F[[int(np.argmin(ratios))]]
            v[out] = 0.0
            free[out] = False
            if not free.any():
                free[int(np.argmax(v))] = True
    v = np.clip(v, 0.0, None)
    total = v.sum()
    return v / total if total > 0 else np.full(N, 1.0 / N)


_FLOOR = 1e3 * np.finfo(float).eps  # rounding floor of a gap, relative to the largest cost


class MuSolver:
    """mu° of (27) for a fixed stack of condensed Hessians H_alpha (the design's).

    Parameters
    ----------
    H
        (N, nu, nu) condensed Hessians, each positive definite.
    tol_abs, tol_rel, max_iter, support_tol
        Stopping tolerances of the duality gap (on the problem scaled to unit cost), the
        iteration cap and the weight below which a model leaves the support.
    """

    def __init__(self, H: np.ndarray, tol_abs: float = 1e-14, tol_rel: float = 1e-10,
                 max_iter: int = 50, support_tol: float = 1e-9) -> None:
        self.H = np.ascontiguousarray(H, dtype=float)
        self.N, self.nu = H.shape[0], H.shape[1]
        self._Hflat = self.H.reshape(self.N, -1)
        self._Hinv = np.linalg.inv(self.H)  # H_alpha^{-1}: the one-hot weights' inverses
        self.tol_abs, self.tol_rel = tol_abs, tol_rel
        self.max_iter, self.support_tol = max_iter, support_tol

    def _evaluate(self, mu: np.ndarray, f: np.ndarray, c: np.ndarray):
        """Minimiser U(mu), its inverse Hessian and the model costs at mu."""
        k = np.flatnonzero(mu)
        if k.size == 1:
            Hinv = self._Hinv[k[0]]
        else:
            Hinv = np.linalg.inv((mu @ self._Hflat).reshape(self.nu, self.nu))
        U = -Hinv @ (mu @ f)
        g = model_costs(self.H, f, c, U)
        return U, Hinv, g

    def solve(self, f: np.ndarray, c: np.ndarray, mu0: np.ndarray | None = None) -> MuResult:
        """Maximise V(mu) on the simplex, eq. (27), starting from ``mu0`` (warm start).

        ``f`` (N, nu) are the linear terms F_alpha w0^alpha at the current state and ``c``
        (N,) the constants 1/2 w0^T Y_alpha w0.
        """
        N = self.N
        if mu0 is None:
            mu = np.full(N, 1.0 / N)
        else:
            mu = np.asarray(mu0, dtype=float)
            if mu.min() < 0.0 or abs(mu.sum() - 1.0) > 1e-12:
                mu = project_simplex(mu)
        # V is homogeneous of degree 2 in the state: solve for the state scaled to unit cost,
        # so that the tolerances mean the same thing at x0 and near the origin.
        scale2 = float(np.max(c)) if c.size else 0.0
        if not scale2 > 0.0 or not np.isfinite(scale2):  # x = 0: U = 0 and every cost is zero
            Hinv = self._evaluate(mu, np.zeros_like(f), np.zeros_like(c))[1]
            return MuResult(mu, np.zeros(self.nu), np.zeros(N), 0.0, 0.0, 0, True, Hinv)
        k = int(mu.argmax())
        if mu[k] == 1.0:  # warm start on one model: check its certificate before iterating
            Hinv = self._Hinv[k]
            U = -Hinv @ f[k]
            g = model_costs(self.H, f, c, U)
            value = float(g[k])
            gap = float(g.max()) - value
            if gap <= (self.tol_abs + _FLOOR) * scale2 + self.tol_rel * abs(value):
                return MuResult(mu, U, g, value, gap, 0, True, Hinv)
        scale = np.sqrt(scale2)
        res = self._solve_scaled(f / scale, c / scale2, mu)
        return MuResult(res.mu, res.U * scale, res.costs * scale2, res.value * scale2,
                        res.gap * scale2, res.iterations, res.converged, res.Hinv)

    def _solve_scaled(self, f: np.ndarray, c: np.ndarray, mu: np.ndarray) -> MuResult:
        H = self.H
        U, Hinv, g = self._evaluate(mu, f, c)
        it = 0
        converged = False
        # costs are evaluated as c + f^T U + U^T H U / 2 with max c = 1 after scaling: below
        # ~1e3 eps the gap is rounding noise
        floor = _FLOOR * float(np.max(np.abs(c)))

        def tolerance(value: float) -> float:
            return self.tol_abs + self.tol_rel * abs(value) + floor

        while True:
            value = float(mu @ g)
            gap = float(g.max() - value)
            if gap <= tolerance(value):
                converged = True
                break
            if it >= self.max_iter:
                break
            it += 1
            G = H @ U + f  # (N, nu): gradients of J_alpha at U
            K = G @ Hinv @ G.T  # minus the Hessian of V at mu
            nu = simplex_qp(K, g + K @ mu, start=mu)
            d = nu - mu
            slope = float(g @ d)
            # Near the optimum V is flat (its increase is second order in the step) while the
            # gap falls to first order: the full Newton step is taken whenever it lowers the
            # gap without lowering V beyond rounding; otherwise backtrack on V (Armijo).
            trial = nu
            U_t, Hinv_t, g_t = self._evaluate(trial, f, c)
            v_t = float(trial @ g_t)
            if not (v_t >= value - floor and float(g_t.max()) - v_t < gap):
                if not slope > 0.0:  # no ascent direction left at this precision
                    break
                step = 1.0
                while v_t < value + 1e-4 * step * slope:
                    step *= 0.5
                    if step < 1e-10:
                        break
                    trial = mu + step * d
                    trial[trial < 0.0] = 0.0
                    trial /= trial.sum()
                    U_t, Hinv_t, g_t = self._evaluate(trial, f, c)
                    v_t = float(trial @ g_t)
                if step < 1e-10:  # no ascent left at this precision: stop with the certificate
                    break
            mu, U, Hinv, g = trial, U_t, Hinv_t, g_t

        # Clean the support: weights that are zero to solver accuracy become exactly zero when
        # the certificate still holds for the cleaned weights.
        small = mu < self.support_tol
        if small.any() and not small.all() and np.any(mu[small] > 0):
            mu_c = np.where(small, 0.0, mu)
            mu_c /= mu_c.sum()
            U_c, Hinv_c, g_c = self._evaluate(mu_c, f, c)
            v_c = float(mu_c @ g_c)
            gap_c = float(g_c.max() - v_c)
            if gap_c <= max(gap, tolerance(v_c)):
                mu, U, Hinv, g, gap = mu_c, U_c, Hinv_c, g_c, gap_c
                converged = converged or gap_c <= tolerance(v_c)
        value = float(mu @ g)
        return MuResult(mu, U, g, value, float(g.max() - value), it, converged, Hinv)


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
    """Maximise V(mu) on the simplex, eq. (27): :class:`MuSolver` for a one-off call.

    Parameters
    ----------
    H
        (N, nu, nu) condensed Hessians, each positive definite.
    f
        (N, nu) linear terms F_alpha w0^alpha at the current state.
    c
        (N,) constants 1/2 w0^T Y_alpha w0.
    """
    return MuSolver(H, tol_abs, tol_rel, max_iter, support_tol).solve(f, c, mu0)
