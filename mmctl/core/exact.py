"""The exact constrained min-max: min_U max_alpha J_alpha(U) with the state and input
constraints, as one convex SOCP per sample (the epigraph problem), solved with Clarabel.

    min  t + rho ||eps||_1 + rho_2/2 ||eps||^2
    s.t. 1/2 U^T H_a U + f_a^T U + c_a <= t        (each model, a rotated second-order cone)
         the soft state constraints (25a) and the box U0 (25b)
         (:class:`~mmctl.core.constraints.SoftConstraints`).

The multipliers of the N cone constraints are the exact mu (they sum to one by stationarity in
t) and are recorded as mu. An interior point is accurate in the cost to its tolerance (TOL)
but in the move only to about its square root: the worst-case cost is flat to second order
at its minimiser (see the test for the bound). The paper's method instead fixes mu° from the
unconstrained problem (27) and then solves the QP; without active constraints both give the
same first move.
"""

from __future__ import annotations

import time

import clarabel
import numpy as np
import scipy.sparse as sp

from mmctl.core.controller import ControllerStep, MinMaxMPC, MPCDesign, cost_scale
from mmctl.core.minmax import model_costs

TOL = 1e-9  # Clarabel gap and feasibility tolerances (1e-10 often ends "AlmostSolved")
TOL_RETRY = 1e-7  # the retry rung (the paper run once ends "AlmostSolved" at TOL)


class ExactMinMaxMPC(MinMaxMPC):
    """Same data as :class:`MinMaxMPC` (condensed costs, constraint rows); another solve."""

    def __init__(self, d: MPCDesign) -> None:
        super().__init__(d)
        st = d.settings
        N, nu, ns = self.H.shape[0], self.nu, self.ns
        L = np.stack([np.linalg.cholesky(Ha) for Ha in self.H])  # H_a = L L^T
        nv = nu + ns + 1
        # what does not change between samples: the linear rows (state constraints, the U0
        # box, eps >= 0, and eps <= 0 for hard constraints), the cone blocks -sqrt(2) L_a^T,
        # P, q's t entry and the cones; per sample only the cone rows' f_a and the right-hand
        # sides move
        cons = self.constraints
        G = np.hstack([cons.G, np.zeros((cons.G.shape[0], 1))])
        eye = np.eye(nv)
        self._fin_u, self._fin_l = np.isfinite(cons.u_upper), np.isfinite(cons.u_lower)
        rows = [G[: cons.n_up], -G[cons.n_up :], eye[:nu][self._fin_u], -eye[:nu][self._fin_l],
                -eye[nu : nu + ns]]
        if not st.soft_constraints:
            rows.append(eye[nu : nu + ns])
        A_lin = np.vstack(rows)
        self._n_lin = A_lin.shape[0]
        blocks = []
        for a in range(N):
            mid = np.hstack([-np.sqrt(2.0) * L[a].T, np.zeros((nu, ns + 1))])
            blocks += [np.zeros((1, nv)), mid, np.zeros((1, nv))]
        self._A = np.vstack([A_lin, *blocks])
        # rows of each cone's two f_a rows (first and last of its block), t coefficient -1
        first = self._n_lin + np.arange(N) * (nu + 2)
        self._top = np.concatenate([first, first + nu + 1])
        self._A[self._top, -1] = -1.0
        self._b = np.zeros(self._A.shape[0])
        self._P = sp.csc_matrix(np.diag(np.concatenate([np.zeros(nu),
                                                        np.full(ns, st.slack_quadratic), [0.0]])))
        self._q = np.concatenate([np.zeros(nu + ns), [1.0]])
        self._cones = [clarabel.NonnegativeConeT(self._n_lin)] + [
            clarabel.SecondOrderConeT(nu + 2) for _ in range(N)]

    def step(self, x: np.ndarray) -> ControllerStep:
        st = self.design.settings
        t0 = time.perf_counter()
        f, c, _ = self.model_data(x)
        N, nu, ns = self.H.shape[0], self.nu, self.ns
        # Without a limit that binds, the exact min-max is the unconstrained one: U(mu°) of
        # (27) by the minimax theorem. When that plan meets every limit it is the optimum of
        # the constrained problem too, and no cone program is needed (near the origin the
        # SOCP's far limits, divided by the cost scale, stall an interior point).
        mu_res = self.mu_solver.solve(f, c, self._mu)
        if mu_res.converged and self.constraints.feasible(x, mu_res.U):
            self._mu = mu_res.mu
            self._U_prev = U = mu_res.U
            self._plan_age = 0
            m = self.design.model.m
            t1 = time.perf_counter()
            return ControllerStep(
                u0=U[:m].copy(), U=U.copy(), mu=mu_res.mu.copy(), J=float(mu_res.costs.max()),
                J_models=mu_res.costs, V=float(mu_res.costs.max()), gap=mu_res.gap,
                mu_iterations=mu_res.iterations, mu_converged=True, status="solved", slack=0.0,
                iterations=0, rung="", qp_status="unconstrained", solve_time=t1 - t0,
                mu_time=t1 - t0, qp_time=0.0,
            )
        sigma = cost_scale(c)
        fs, cs = f / sigma, c / sigma**2
        nv = nu + ns + 1
        hu, hl = self.constraints.full_rows(x, sigma)
        ub, lb = self.constraints.u_upper / sigma, self.constraints.u_lower / sigma
        n_up, n_dn = hu.size, hl.size
        b = self._b
        b[:n_up] = hu
        b[n_up : n_up + n_dn] = -hl
        k = n_up + n_dn
        nfu, nfl = int(self._fin_u.sum()), int(self._fin_l.sum())
        b[k : k + nfu] = ub[self._fin_u]
        b[k + nfu : k + nfu + nfl] = -lb[self._fin_l]  # the rest of the linear rows stay 0
        A = self._A
        A[self._top, :nu] = np.concatenate([fs, fs])
        b[self._top[:N]] = 1.0 - cs
        b[self._top[N:]] = -1.0 - cs
        A = sp.csc_matrix(A)
        P, cones = self._P, self._cones
        q = self._q
        q[nu : nu + ns] = st.slack_penalty / sigma
        t1 = time.perf_counter()
        sol = _solve(P, q, A, b, cones, TOL, st.qp_max_iter)
        rung = ""
        if not _usable(sol, nv) and st.qp_retry:  # first rung: looser tolerances, more iterations
            retry = _solve(P, q, A, b, cones, TOL_RETRY, st.qp_retry_max_iter)
            if _usable(retry, nv):
                sol, rung = retry, "retry"
        t2 = time.perf_counter()
        status = str(sol.status)
        xs = np.asarray(sol.x, dtype=float)
        ok = _usable(sol, nv)
        if ok:
            U = xs[:nu] * sigma
            eps = xs[nu : nu + ns] * sigma
            slack = float(eps.max()) if eps.size else 0.0
            z = np.asarray(sol.z, dtype=float)[self._n_lin :].reshape(N, nu + 2)
            mu = np.clip(z[:, 0] + z[:, -1], 0.0, None)
            mu = mu / mu.sum() if mu.sum() > 0 else np.full(N, 1.0 / N)
            step_status = "retried" if rung else ("softened" if slack > st.slack_tol else "solved")
            self._plan_age = 0
            value = float(xs[-1]) * sigma**2
        else:
            U, rung = self._fallback_plan()
            slack, value = float("nan"), float("nan")
            mu = np.full(N, 1.0 / N) if self._mu is None else self._mu
            step_status = "fallback" if rung == "shifted_plan" else "failed"
        self._U_prev = U
        self._mu = mu
        J_models = model_costs(self.H, f, c, U)
        m = self.design.model.m
        gap = abs(float(sol.obj_val) - float(sol.obj_val_dual)) * sigma**2 if ok else float("nan")
        return ControllerStep(
            u0=U[:m].copy(), U=U.copy(), mu=mu, J=float(J_models.max()), J_models=J_models,
            V=value, gap=gap, mu_iterations=0, mu_converged=ok, status=step_status, slack=slack,
            iterations=int(sol.iterations), rung=rung, qp_status=status,
            solve_time=time.perf_counter() - t0, mu_time=t1 - t0, qp_time=t2 - t1,
        )


def _solve(P, q, A, b, cones, tol: float, max_iter: int):
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = max_iter
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    return clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()


def _usable(sol, nv: int) -> bool:
    xs = np.asarray(sol.x, dtype=float)
    return str(sol.status) == "Solved" and xs.size == nv and bool(np.all(np.isfinite(xs)))
