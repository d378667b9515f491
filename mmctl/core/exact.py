"""The exact constrained min-max: min_U max_alpha J_alpha(U) with the state and input
constraints, as one convex SOCP per sample (the epigraph problem), solved with Clarabel.

    min  t + rho ||eps||_1 + rho_2/2 ||eps||^2
    s.t. 1/2 U^T H_a U + f_a^T U + c_a <= t        (each model, a rotated second-order cone)
         the soft state constraints (25a) and the box U0 (25b) of :class:`MinMaxMPC`.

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
        self._L = np.stack([np.linalg.cholesky(Ha) for Ha in self.H])  # H_a = L L^T

    def step(self, x: np.ndarray) -> ControllerStep:
        st = self.design.settings
        t0 = time.perf_counter()
        f, c, w0 = self.model_data(x)
        N, nu, ns = self.H.shape[0], self.nu, self.ns
        sigma = cost_scale(c)
        fs, cs = f / sigma, c / sigma**2
        nv = nu + ns + 1
        free = (self._Phi @ w0[:, :, None])[:, :, 0]
        G = self._G
        hu = (self._hi - free[self._up]) / sigma
        hl = (self._lo - free[self._dn]) / sigma
        n_up = self._n_up
        pad = np.zeros((G.shape[0], 1))
        Gt = np.hstack([G, pad])
        rows = [Gt[:n_up], -Gt[n_up:]]
        rhs = [hu, -hl]
        lb, ub = self._x_l[:nu] / sigma, self._x_u[:nu] / sigma
        eye = np.eye(nv)
        fin_u, fin_l = np.isfinite(ub), np.isfinite(lb)
        rows += [eye[:nu][fin_u], -eye[:nu][fin_l], -eye[nu : nu + ns]]
        rhs += [ub[fin_u], -lb[fin_l], np.zeros(ns)]
        if not st.soft_constraints:
            rows.append(eye[nu : nu + ns])
            rhs.append(np.zeros(ns))
        A_lin = np.vstack(rows)
        b_lin = np.concatenate(rhs)
        cones = [clarabel.NonnegativeConeT(A_lin.shape[0])]
        A_soc, b_soc = [], []
        for a in range(N):
            top = np.concatenate([fs[a], np.zeros(ns), [-1.0]])
            mid = np.hstack([-np.sqrt(2.0) * self._L[a].T, np.zeros((nu, ns + 1))])
            A_soc += [top[None], mid, top[None]]
            b_soc += [[1.0 - cs[a]], np.zeros(nu), [-1.0 - cs[a]]]
            cones.append(clarabel.SecondOrderConeT(nu + 2))
        A = sp.csc_matrix(np.vstack([A_lin, *A_soc]))
        b = np.concatenate([b_lin, *map(np.asarray, b_soc)])
        P = sp.csc_matrix(np.diag(np.concatenate([np.zeros(nu), np.full(ns, st.slack_quadratic),
                                                  [0.0]])))
        q = np.concatenate([np.zeros(nu), np.full(ns, st.slack_penalty / sigma), [1.0]])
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
            z = np.asarray(sol.z, dtype=float)[A_lin.shape[0] :].reshape(N, nu + 2)
            mu = np.clip(z[:, 0] + z[:, -1], 0.0, None)
            mu = mu / mu.sum() if mu.sum() > 0 else np.full(N, 1.0 / N)
            step_status = "fallback" if rung else ("softened" if slack > st.slack_tol else "solved")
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
