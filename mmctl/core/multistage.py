"""Scenario (robust multi-stage) MPC over the N models: ``multistage`` and ``ism_multistage``.

The scenario tree of do-mpc's robust multi-stage MPC with robust horizon ``n_robust = 1``: the
uncertainty (which model alpha is active) branches once, at the first stage, into N scenarios
that keep their model over the horizon. The first move u_0 is shared by the N scenarios (it is
applied before the model is known); after it each scenario a has its own moves U^a (its own
tail). With the condensed per-model costs of the design (:mod:`mmctl.core.condense`)

    J_a(u_0, U^a) = 1/2 V_a^T H_a V_a + f_a^T V_a + c_a,      V_a = [u_0; U^a],

the decision vector is v = [u_0; U^1; ...; U^N] (m + N m (Np - 1) entries) and the problem is

    mean:  min_v (1/N) sum_a J_a(V_a) + sum_a p(eps^a)                (a QP; do-mpc's weights)
    max:   min_{v, z} z + sum_a p(eps^a)   s.t.  J_a(V_a) <= z  (all a)   (epigraph)

both subject to each scenario's own soft state box (25a) on its predicted states
PhiX_a x + Gam_a V_a with its own slacks eps^a >= 0, and the box U0 on every move (25b);
p(eps) = slack_penalty ||eps||_1 + slack_quadratic/2 ||eps||^2 with full weight for every
scenario (not divided by N: the exact-penalty threshold is the min-max QP's).

The ``max`` problem (:class:`~mmctl.core.scenario_sqp.ScenarioMax`) has quadratic epigraph
rows (a convex QCQP): where some limit binds it is solved by SQP, whose epigraph multipliers sum
to one and are recorded as mu. Without an active limit it is a min-max over u_0 alone (each
tail is optimal for its own scenario): the projected-Newton solver of (27)
(:class:`~mmctl.core.minmax.MuSolver`) on the Schur complements of the tails gives u_0 and mu
with its duality-gap certificate.

At a sample where some limit binds, the rows and bounds that cannot bind are screened out and
the rest carried as a solution needs them (:meth:`MultistageMPC._solve_limited`); piqp solves
every QP (dense up to SPARSE_ABOVE columns, sparse above).

The tails of scenarios whose epigraph row is not active (mu_a = 0) are not determined by the
``max`` problem (any tail with J_a <= z is optimal); mmctl reports the canonical one, each such
scenario's own optimal tail given the shared move (a second QP in those tails, u_0 fixed).

With N_p = 1 the one move is shared by every scenario and ``max`` is the exact constrained
min-max of :class:`~mmctl.core.exact.ExactMinMaxMPC` with per-scenario slacks (the tests use
that).

See docs/paper-notes.md, "Scenario MPC (multistage, ism_multistage)", for how this differs
from the paper's min-max (where the max sits) and what mu means here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal

import numpy as np

from mmctl.core.controller import ControllerStep, MinMaxMPC, MPCDesign, QPSettings, cost_scale
from mmctl.core.qp import QPProblem, QPSolution, solve_qp
from mmctl.core.scenario_sqp import Outcome, Scaled, ScenarioMax, usable

ScenarioCost = Literal["mean", "max"]
# (up, dn, keep_lo, keep_hi): the state rows (N, R) and the bounds of U0 on v that can bind
_Screen = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

SPARSE_ABOVE = 80  # piqp's sparse solver for QPs with more columns (dense below: faster there)
INACTIVE = 1e-6  # an epigraph multiplier below this: the scenario's row is not active


class MultistageMPC(MinMaxMPC):
    """Scenario MPC on a design's models (see the module docstring).

    Parameters
    ----------
    d
        The design (:func:`~mmctl.core.controller.design`): plant models A^a for
        ``multistage``, the sliding dynamics Abar^a for ``ism_multistage``.
    scenario_cost
        ``"mean"`` (the equal-weight sum over the scenarios / N) or ``"max"`` (the worst one).
    """

    def __init__(self, d: MPCDesign, scenario_cost: ScenarioCost = "mean") -> None:
        super().__init__(d)
        if scenario_cost not in ("mean", "max"):
            raise ValueError(f"scenario_cost must be mean or max, not {scenario_cost!r}")
        self.scenario_cost = scenario_cost
        N, nu = self.H.shape[0], self.nu
        cons = self.constraints
        st = d.settings
        # the scenario tree (the first move shared: do-mpc's n_robust = 1) and the max problem
        self._max = sc = ScenarioMax(self.H, self._Fx, self._Yx, cons, d.model.m, st.mu_tol,
                                     st.mu_max_iter)
        self._ks, self._tl, self.nv, self._idx = sc.ks, sc.tl, sc.nv, sc.idx
        self._v_lower, self._v_upper, self._rows = sc.v_lower, sc.v_upper, sc.rows
        self._w = np.full(N, 1.0 / N)
        # mean: the Hessian sum_a w_a S_a^T H_a S_a is constant; v° = K x without limits
        self._Hmean = self.hessian(self._w)
        L = np.linalg.cholesky(self._Hmean)
        Linv = np.linalg.solve(L, np.eye(self.nv))
        self._Hmean_inv = Linv.T @ Linv
        Fv = np.zeros((self.nv, self._Fx.shape[2]))
        for a in range(N):
            Fv[self._idx[a]] += self._w[a] * self._Fx[a]
        self._Kmean = -self._Hmean_inv @ Fv
        self._Sflat = np.zeros((N * nu, self.nv))  # (V_1; ...; V_N) = S v, stacked
        self._Sflat[np.arange(N * nu), self._idx.ravel()] = 1.0
        self._Hinv_a = np.stack([self._Hmean_inv[np.ix_(i, i)] for i in self._idx])
        # x -> every scenario's predicted states under v° = K x, in one product
        self._Xmean = self._PhiX + np.einsum("arj,ajk->ark", cons.Gam,
                                             self._Kmean[self._idx])  # (N, R, n)
        # tighter than the min-max QP's, the duality gap too: with piqp's default gap tolerance
        # (1e-8) the first move at a sample where U0 binds was 2e-6 off the optimum
        self.qp_settings = QPSettings(1e-10, 1e-11, st.qp_max_iter, eps_gap=1e-12)
        self.last_plans: np.ndarray | None = None  # (N, nu) each scenario's plan, last sample
        self.last_slacks: np.ndarray | None = None  # (N, R) each scenario's slacks

    # ------------------------------------------------------------------------------------
    def hessian(self, w: np.ndarray) -> np.ndarray:
        """sum_a w_a S_a^T H_a S_a over v (S_a: v -> V_a), the Hessian of sum_a w_a J_a."""
        return self._max.hessian(w)

    def plans(self, v: np.ndarray) -> np.ndarray:
        """Each scenario's whole plan V_a = [shared moves; U^a], (N, Np m)."""
        return v[self._idx]

    def scenario_costs(self, P: np.ndarray, f: np.ndarray, c: np.ndarray) -> np.ndarray:
        """J_a(V_a) for plans P (N, nu) (or the same plan (nu,) for every scenario)."""
        return self._max.costs(P, f, c)

    def predict_plans(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Each scenario's predicted states under its own plan, PhiX_a x + Gam_a V_a: (N, R)."""
        return self._max.predict(x, v)

    def scenario_slacks(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        """The least slacks eps^a >= 0 (N, R) with which plans P meet their own boxes."""
        cons = self.constraints
        X = cons.free(x) + np.einsum("arj,aj->ar", cons.Gam, P)
        with np.errstate(invalid="ignore"):
            viol = np.fmax(X - cons.upper, cons.lower - X)
        return np.clip(np.nan_to_num(viol, nan=0.0, neginf=0.0), 0.0, None)

    def _penalty(self, eps: np.ndarray) -> float:
        st = self.design.settings
        return float(st.slack_penalty * eps.sum() + 0.5 * st.slack_quadratic * (eps * eps).sum())

    # ------------------------------------------------------------------------------------
    def step(self, x: np.ndarray) -> ControllerStep:
        st = self.design.settings
        m, N = self.design.model.m, self.H.shape[0]
        t0 = time.perf_counter()
        f = self._Fx @ x
        c = 0.5 * ((self._Yx @ x) @ x)
        if self.scenario_cost == "mean":
            v0 = self._Kmean @ x
            mu = self._w.copy()
            value = float(self._w @ self.scenario_costs(self.plans(v0), f, c))
            gap, mu_it, mu_ok = 0.0, 0, True
        else:
            v0, r = self._max.unconstrained(x, self._mu)
            mu, value, gap, mu_it, mu_ok = r.mu, r.value, r.gap, r.iterations, r.converged
        t1 = time.perf_counter()
        cons = self.constraints
        inside = bool(np.all(v0 >= self._v_lower) and np.all(v0 <= self._v_upper))
        if inside and self._rows:
            X0 = self._Xmean @ x if self.scenario_cost == "mean" else self.predict_plans(x, v0)
            inside = bool(np.all(X0 <= cons.upper) and np.all(X0 >= cons.lower))
        self.last_qp = None
        rung, iters, qp_status, usable, v = "", 0, "unconstrained", True, v0
        if not inside:
            sigma = cost_scale(c)
            out = self._solve_limited(x, f, c, v0, mu, sigma)
            usable, rung, iters, qp_status, v = out.usable, out.rung, out.iterations, \
                out.status, out.v
            if self.scenario_cost == "max" and usable:
                mu, mu_ok, gap = out.lam, out.converged, out.gap * sigma**2
                mu_it += out.sqp_iterations
        t2 = time.perf_counter()
        if usable:
            v = np.clip(v, self._v_lower, self._v_upper)
            P = self.plans(v)
            eps = np.zeros(cons.lower.shape) if inside else out.eps  # the QP's slacks
            slack = float(eps.max()) if eps.size else 0.0
            status = "retried" if rung else ("softened" if slack > st.slack_tol else "solved")
            self._plan_age = 0
            U = mu @ P  # the plan recorded (and shifted by the fallback): mu-weighted
            U[: self._ks] = v[: self._ks]  # exactly the shared moves
            self.last_plans, self.last_slacks = P, eps
        else:
            U, rung = self._fallback_plan()
            P = np.broadcast_to(U, (N, self.nu))
            slack = float("nan")
            status = "fallback" if rung == "shifted_plan" else "failed"
            self.last_plans, self.last_slacks = None, None
        self._U_prev = U
        self._mu = mu
        J_models = self.scenario_costs(P, f, c)
        J = float(J_models.max()) if self.scenario_cost == "max" else float(self._w @ J_models)
        return ControllerStep(
            u0=P[0, :m].copy(), U=U.copy(), mu=mu.copy(), J=J, J_models=J_models, V=value,
            gap=gap, mu_iterations=mu_it, mu_converged=mu_ok, status=status, slack=slack,
            iterations=iters, rung=rung, qp_status=qp_status,
            solve_time=time.perf_counter() - t0, mu_time=t1 - t0, qp_time=t2 - t1,
        )

    # ------------------------------------------------------------------------------------
    def _candidates(self, x: np.ndarray, v0: np.ndarray) -> list[np.ndarray]:
        """Plans that meet U0: v° clipped into it, and the shifted previous plan for every
        scenario."""
        cands = [np.clip(v0, self._v_lower, self._v_upper)]
        if self._U_prev is not None:
            Us = self._shifted_plan()
            N = self.H.shape[0]
            cands.append(np.concatenate([Us[: self._ks], np.tile(Us[self._ks :], N)]))
        return cands

    def _least_objective(self, x: np.ndarray, v0: np.ndarray,
                         value: Callable[[np.ndarray, np.ndarray], float]) -> float:
        """min over the candidate plans vf (plans P) that the constraints allow of
        value(vf, P) + p(eps), eps their least slacks; inf when there is none."""
        st = self.design.settings
        best = np.inf
        for vf in self._candidates(x, v0):
            P = self.plans(vf)
            eps = self.scenario_slacks(x, P) if self._rows else np.zeros(0)
            if not st.soft_constraints and eps.max(initial=0.0) > 0.0:
                continue
            best = min(best, value(vf, P) + self._penalty(eps))
        return best

    def _box_rows(self, x: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """State rows that can bind for some plan in U0 (the range of Gam_a V over the box)."""
        cons = self.constraints
        if not self._rows:
            return np.zeros(cons.lower.shape, dtype=bool), np.zeros(cons.lower.shape, dtype=bool)
        base = cons.free(x) + cons.row_centre
        tiny = 1e-9 * sigma
        with np.errstate(invalid="ignore"):
            up = np.isfinite(cons.upper) & (base + cons.row_radius >= cons.upper - tiny)
            dn = np.isfinite(cons.lower) & (base - cons.row_radius <= cons.lower + tiny)
        return up, dn

    def _screen_mean(self, x: np.ndarray, v0: np.ndarray, sigma: float) -> _Screen:
        """Rows and bounds that can bind at the optimum of ``mean``: the ellipsoid test of
        :class:`MinMaxMPC` with the constant Hessian H_w = sum_a w_a S_a^T H_a S_a (the mean
        objective is J_w(v°) + 1/2 (v - v°)^T H_w (v - v°) plus the slack terms)."""
        cons = self.constraints
        Hm, Hinv = self._Hmean, self._Hmean_inv

        def distance(vf: np.ndarray, P: np.ndarray) -> float:
            dv = vf - v0
            return 0.5 * dv @ Hm @ dv

        delta = self._least_objective(x, v0, distance)
        r2 = 2.0 * delta * (1.0 + 1e-6) if np.isfinite(delta) else np.inf
        tiny = 1e-9 * sigma
        half = np.sqrt(r2 * np.diag(Hinv)) if np.isfinite(r2) else np.full(self.nv, np.inf)
        keep_lo = np.isfinite(self._v_lower) & (self._v_lower >= v0 - half - tiny)
        keep_hi = np.isfinite(self._v_upper) & (self._v_upper <= v0 + half + tiny)
        up, dn = self._box_rows(x, sigma)
        if np.isfinite(r2) and (up.any() or dn.any()):
            X0 = self.predict_plans(x, v0)
            a_i, r_i = np.nonzero(up | dn)
            g = cons.Gam[a_i, r_i]
            w = np.sqrt(r2 * np.einsum("ij,ijk,ik->i", g, self._Hinv_a[a_i], g))
            up, dn = _within_reach(up, dn, a_i, r_i, X0[a_i, r_i], w, cons, tiny)
        return up, dn, keep_lo, keep_hi

    def _screen_max(self, x: np.ndarray, f: np.ndarray, c: np.ndarray, v0: np.ndarray,
                    sigma: float) -> _Screen:
        """Rows and bounds that can bind at the optimum of ``max``. Every scenario's cost at the
        optimum is at most the objective F_f of a candidate plan (with its least slacks), so
        V_a* lies in the ellipsoid J_a(V) <= F_f around the scenario's own unconstrained
        minimiser -H_a^-1 f_a; a row or bound whose range over it (and over U0) stays strictly
        inside its limit cannot bind. The own tails of the second step obey the same bound."""
        cons = self.constraints
        up, dn = self._box_rows(x, sigma)
        keep_lo, keep_hi = np.isfinite(self._v_lower), np.isfinite(self._v_upper)
        F_f = self._least_objective(x, v0, lambda vf, P: float(self.scenario_costs(P, f, c).max()))
        if not np.isfinite(F_f):
            return up, dn, keep_lo, keep_hi
        Hinv = self.mu_solver._Hinv  # H_a^-1 of the N models (precomputed by MuSolver)
        Vc = -np.einsum("aij,aj->ai", Hinv, f)  # each scenario's own minimiser
        Jmin = c + 0.5 * np.einsum("ai,ai->a", f, Vc)
        r2 = 2.0 * np.clip(F_f - Jmin, 0.0, None) * (1.0 + 1e-6) + 1e-12 * max(F_f, 1e-300)
        tiny = 1e-9 * sigma
        # bounds of U0: a shared move's range is the intersection over the scenarios
        lo_reach = np.full(self.nv, -np.inf)
        hi_reach = np.full(self.nv, np.inf)
        half = np.sqrt(r2[:, None] * np.diagonal(Hinv, axis1=1, axis2=2))  # (N, nu)
        for a in range(self.H.shape[0]):
            i = self._idx[a]
            lo_reach[i] = np.maximum(lo_reach[i], Vc[a] - half[a])
            hi_reach[i] = np.minimum(hi_reach[i], Vc[a] + half[a])
        keep_lo &= self._v_lower >= lo_reach - tiny
        keep_hi &= self._v_upper <= hi_reach + tiny
        if up.any() or dn.any():
            a_i, r_i = np.nonzero(up | dn)
            g = cons.Gam[a_i, r_i]
            w = np.sqrt(r2[a_i] * np.einsum("ij,ijk,ik->i", g, Hinv[a_i], g))
            xc = cons.free(x)[a_i, r_i] + np.einsum("ij,ij->i", g, Vc[a_i])
            up, dn = _within_reach(up, dn, a_i, r_i, xc, w, cons, tiny)
        return up, dn, keep_lo, keep_hi

    def _scaled(self, x: np.ndarray, f: np.ndarray, c: np.ndarray, sigma: float,
                up: np.ndarray, dn: np.ndarray, keep_lo: np.ndarray,
                keep_hi: np.ndarray) -> Scaled:
        """The state rows ``up``/``dn`` (N, R) over (v, eps) with one slack column per
        (scenario, row) a row uses (none for hard constraints), scaled by sigma."""
        st = self.design.settings
        cons = self.constraints
        R = cons.lower.shape[1]
        nv = self.nv
        v_l = np.where(keep_lo, self._v_lower / sigma, -np.inf)
        v_u = np.where(keep_hi, self._v_upper / sigma, np.inf)
        if not (up.any() or dn.any()):  # U0 alone
            return Scaled(f / sigma, c / sigma**2, np.zeros((0, nv)), np.zeros(0), np.zeros(0),
                           v_l, v_u, np.zeros(0, dtype=int), st.slack_penalty / sigma,
                           st.slack_quadratic)
        free = cons.free(x) / sigma
        au, ru = np.nonzero(up)
        ad, rd = np.nonzero(dn)
        A = np.concatenate([au, ad])
        Rr = np.concatenate([ru, rd])
        k, ku = A.size, au.size
        soft = st.soft_constraints
        cols, inv = np.unique(A * R + Rr, return_inverse=True)
        ns = cols.size if soft else 0
        G = np.zeros((k, nv + ns))
        G[np.arange(k)[:, None], self._idx[A]] = cons.Gam[A, Rr]
        if soft:
            G[np.arange(ku), nv + inv[:ku]] = -1.0
            G[ku + np.arange(k - ku), nv + inv[ku:]] = 1.0
        h_l = np.full(k, -np.inf)
        h_u = np.full(k, np.inf)
        h_u[:ku] = cons.upper[au, ru] / sigma - free[au, ru]
        h_l[ku:] = cons.lower[ad, rd] / sigma - free[ad, rd]
        return Scaled(f / sigma, c / sigma**2, G, h_l, h_u, v_l, v_u,
                       cols if soft else np.zeros(0, dtype=int), st.slack_penalty / sigma,
                       st.slack_quadratic)

    def _unscale(self, y: np.ndarray, p: Scaled, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """(v, eps (N, R)) in the original units from the QP columns (v, eps kept)/sigma."""
        cons = self.constraints
        N, R = cons.lower.shape
        eps = np.zeros(N * R)
        ns = p.slack_rows.size
        if ns:
            eps[p.slack_rows] = np.clip(y[self.nv : self.nv + ns], 0.0, None) * sigma
        return y[: self.nv] * sigma, eps.reshape(N, R)

    def _solve(self, qp: QPProblem) -> tuple[QPSolution, str]:
        """piqp, and the retry rung (fresh solver, looser tolerances, more iterations)."""
        st = self.design.settings
        sparse = qp.c.size > SPARSE_ABOVE  # a scenario's rows touch u_0 and its own tail only
        sol = solve_qp(qp, self.qp_settings, sparse)
        if usable(sol, qp) or not st.qp_retry:
            return sol, ""
        retry = solve_qp(qp, QPSettings(1e-7, 1e-8, st.qp_retry_max_iter, 1e-9), sparse)
        retry.iterations += sol.iterations
        return (retry, "retry") if usable(retry, qp) else (sol, "")

    # ------------------------------------------------------------------------------------
    def _solve_limited(self, x: np.ndarray, f: np.ndarray, c: np.ndarray, v0: np.ndarray,
                       mu0: np.ndarray, sigma: float) -> Outcome:
        """The scenario problem at a sample where some limit binds. The rows and bounds that
        cannot bind are screened out; of the others, only those that v° or the starting plan
        (v° clipped into U0) violate are carried at first. If a solution violates a row left
        out, every row that can bind is carried from then on; a solution that meets every row
        left out solves the problem with them (its slacks there are zero)."""
        if self.scenario_cost == "mean":
            up_c, dn_c, keep_lo, keep_hi = self._screen_mean(x, v0, sigma)
        else:
            up_c, dn_c, keep_lo, keep_hi = self._screen_max(x, f, c, v0, sigma)
        v = np.clip(v0, self._v_lower, self._v_upper)
        vu, vd = self._max.violated(x, v0, sigma)
        cu, cd = self._max.violated(x, v, sigma)
        work = {"up": up_c & (vu | cu), "dn": dn_c & (vd | cd), "full": False}

        def problem() -> Scaled:
            return self._scaled(x, f, c, sigma, work["up"], work["dn"], keep_lo, keep_hi)

        def widen(v_new: np.ndarray) -> Scaled | None:
            """The problem with every row that can bind if plan v_new (scaled) violates a row
            left out, else None."""
            if work["full"]:
                return None
            vu, vd = self._max.violated(x, v_new * sigma, sigma)
            if not ((up_c & vu & ~work["up"]).any() or (dn_c & vd & ~work["dn"]).any()):
                return None
            work.update(up=up_c.copy(), dn=dn_c.copy(), full=True)
            return problem()

        out = Outcome()
        if self.scenario_cost == "mean":
            p = problem()
            ok = self._mean_qp(p, out)
            if ok and (wide := widen(out.v)) is not None:
                p = wide
                ok = self._mean_qp(p, out)
        else:
            p = problem()
            ok = self._max.solve(p, widen, v / sigma, np.asarray(mu0, dtype=float), out,
                                 self._solve_recorded)
            p = out.problem
        if not ok:
            return out
        out.v, out.eps = self._unscale(np.concatenate([out.v, out.e]), p, sigma)
        if self.scenario_cost == "max" and self._tl:
            inactive = np.nonzero(out.lam < INACTIVE)[0]
            if inactive.size:
                self._max.own_tails(x, f, sigma, inactive, up_c, dn_c, keep_lo, keep_hi, out,
                                    self._solve)
        return out

    def _solve_recorded(self, qp: QPProblem, out: Outcome) -> QPSolution | None:
        """Solve ``qp`` (kept as ``last_qp``), adding its iterations, status and rung to
        ``out``; the solution if usable, else None."""
        self.last_qp = qp
        sol, rung = self._solve(qp)
        out.iterations += sol.iterations
        out.status = sol.status
        out.rung = out.rung or rung
        return sol if usable(sol, qp) else None

    def _mean_qp(self, p: Scaled, out: Outcome) -> bool:
        """min 1/2 v^T H_w v + f_w^T v + p(eps) over the rows of ``p`` (scaled)."""
        ns = p.slack_rows.size
        nv = self.nv
        fm = (self._w[:, None] * p.f).ravel() @ self._Sflat  # sum_a w_a S_a^T f_a
        if ns:
            Pm = np.zeros((nv + ns, nv + ns))
            Pm[:nv, :nv] = self._Hmean
            Pm[nv:, nv:] = p.rho2 * np.eye(ns)
            qp = QPProblem(Pm, np.concatenate([fm, np.full(ns, p.rho)]), p.G, p.h_l, p.h_u,
                           np.concatenate([p.v_l, np.zeros(ns)]),
                           np.concatenate([p.v_u, np.full(ns, np.inf)]))
        else:
            qp = QPProblem(self._Hmean, fm, p.G, p.h_l, p.h_u, p.v_l, p.v_u)
        sol = self._solve_recorded(qp, out)
        if sol is None:
            return False
        out.v, out.e, out.lam, out.usable = sol.x[:nv], sol.x[nv:], self._w.copy(), True
        return True


def _within_reach(up: np.ndarray, dn: np.ndarray, a_i: np.ndarray, r_i: np.ndarray,
                  centre: np.ndarray, width: np.ndarray, cons, tiny: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Keep the candidate rows (a_i, r_i) whose range centre +- width reaches their limit."""
    ok_up = up[a_i, r_i] & (centre + width >= cons.upper[a_i, r_i] - tiny)
    ok_dn = dn[a_i, r_i] & (centre - width <= cons.lower[a_i, r_i] + tiny)
    up = np.zeros_like(up)
    dn = np.zeros_like(dn)
    up[a_i[ok_up], r_i[ok_up]] = True
    dn[a_i[ok_dn], r_i[ok_dn]] = True
    return up, dn
