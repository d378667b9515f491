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

The ``max`` problem has quadratic epigraph rows, so it is a convex QCQP, not a QP. It is
solved by sequential quadratic programming: each iterate is a real QP in (v, eps, z) with the
epigraph rows linearised at the current plan, J_a(v_k) + g_a^T (v - v_k) <= z, and the
Lagrangian Hessian sum_a lambda_a H_a (the multipliers lambda of the previous QP) as its
Hessian, the tails of scenarios with lambda_a ~ 0 following the shared moves
(:meth:`MultistageMPC._tail_follow`); a backtracking line search on the convex merit
max_a J_a + p keeps every iterate feasible and descending, and near the solution the full
Newton steps converge fast (two QPs a constrained sample on the paper example). The
epigraph multipliers sum to one (stationarity in z) and are recorded as mu. Without an active
limit the unconstrained ``max`` is a min-max over u_0 alone (each tail is optimal for its own
scenario): the projected-Newton solver of (27) (:class:`~mmctl.core.minmax.MuSolver`) on the
Schur complements of the tails gives u_0 and mu with its duality-gap certificate.

At a sample where some limit binds, the rows and bounds that cannot bind are screened out and
the rest carried as a solution needs them (:meth:`MultistageMPC._solve_limited`); piqp solves
every QP (dense up to SPARSE_ABOVE columns, sparse above).

The tails of scenarios whose epigraph row is not active (mu_a = 0) are not determined by the
``max`` problem (any tail with J_a <= z is optimal); mmctl reports the canonical one, each such
scenario's own optimal tail given the shared move (a second QP in those tails, u_0 fixed).

``shared_moves`` (internal; 1 is do-mpc's ``n_robust = 1``) shares the first k moves instead of
one; with k = Np every move is shared and ``max`` is the exact constrained min-max of
:class:`~mmctl.core.exact.ExactMinMaxMPC` with per-scenario slacks (the tests use that).

See docs/paper-notes.md, "Scenario MPC (multistage, ism_multistage)", for how this differs
from the paper's min-max (where the max sits) and what mu means here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mmctl.core.controller import ControllerStep, MinMaxMPC, MPCDesign, QPSettings, cost_scale
from mmctl.core.minmax import MuSolver
from mmctl.core.qp import QPProblem, QPSolution, solve_qp

ScenarioCost = Literal["mean", "max"]
# (up, dn, keep_lo, keep_hi): the state rows (N, R) and the bounds of U0 on v that can bind
_Screen = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

SPARSE_ABOVE = 80  # piqp's sparse solver for QPs with more columns (dense below: faster there)
SQP_TOL = 1e-9  # stop when the predicted decrease of the merit is below this (unit cost)
SQP_MAX_ITER = 50
SQP_DELTA = 1e-3  # a multiplier below this: the scenario's tail follows the shared moves
SQP_FOLLOW = 1e-6  # weight of that follow term (small: the tails stay free for their slacks)
INACTIVE = 1e-6  # an epigraph multiplier below this: the scenario's row is not active


@dataclass
class _Scaled:
    """One sample's problem divided by the cost scale sigma (v, eps by sigma, costs by sigma^2):
    the kept state rows over the columns (v, eps) and the kept bounds of U0 on v."""

    f: np.ndarray  # (N, nu) linear terms f_a / sigma
    c: np.ndarray  # (N,) constants c_a / sigma^2
    G: np.ndarray  # (k, nv + ns) kept state rows
    h_l: np.ndarray
    h_u: np.ndarray
    v_l: np.ndarray  # (nv,) kept bounds of U0 (scaled), +-inf where left out
    v_u: np.ndarray
    slack_rows: np.ndarray  # (ns,) flat index a * R + r of each slack column
    rho: float  # slack_penalty / sigma
    rho2: float  # slack_quadratic


class MultistageMPC(MinMaxMPC):
    """Scenario MPC on a design's models (see the module docstring).

    Parameters
    ----------
    d
        The design (:func:`~mmctl.core.controller.design`): plant models A^a for
        ``multistage``, the sliding dynamics Abar^a for ``ism_multistage``.
    scenario_cost
        ``"mean"`` (the equal-weight sum over the scenarios / N) or ``"max"`` (the worst one).
    shared_moves
        How many leading moves the scenarios share (1: do-mpc's ``n_robust = 1``; Np: all).
    """

    def __init__(self, d: MPCDesign, scenario_cost: ScenarioCost = "mean",
                 shared_moves: int = 1) -> None:
        super().__init__(d)
        if scenario_cost not in ("mean", "max"):
            raise ValueError(f"scenario_cost must be mean or max, not {scenario_cost!r}")
        Np, m = d.settings.Np, d.model.m
        if not 1 <= shared_moves <= Np:
            raise ValueError(f"shared_moves must be in 1..Np = {Np}, not {shared_moves}")
        self.scenario_cost = scenario_cost
        self.shared_moves = shared_moves
        N, nu = self.H.shape[0], self.nu
        ks = shared_moves * m
        tl = nu - ks
        self._ks, self._tl = ks, tl
        self.nv = ks + N * tl
        # V_a = v[idx[a]]: the shared moves, then scenario a's tail
        self._idx = np.stack([np.concatenate([np.arange(ks), ks + a * tl + np.arange(tl)])
                              for a in range(N)])
        cons = self.constraints
        self._v_lower = np.concatenate([cons.u_lower[:ks], np.tile(cons.u_lower[ks:], N)])
        self._v_upper = np.concatenate([cons.u_upper[:ks], np.tile(cons.u_upper[ks:], N)])
        self._w = np.full(N, 1.0 / N)
        # whether any state row is finite (without, only U0 can bind: no row machinery)
        self._rows = bool(np.isfinite(cons.upper).any() or np.isfinite(cons.lower).any())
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
        # max: the tails eliminated (Schur complements), a min-max over the shared moves
        H = self.H
        if tl:
            H00, H0t, Htt = H[:, :ks, :ks], H[:, :ks, ks:], H[:, ks:, ks:]
            Htt_inv = np.linalg.inv(Htt)
            self._tail_s = -Htt_inv @ np.transpose(H0t, (0, 2, 1))  # (N, tl, ks)
            Fx0, Fxt = self._Fx[:, :ks], self._Fx[:, ks:]
            self._tail_x = -Htt_inv @ Fxt  # (N, tl, n)
            Hhat = H00 + H0t @ self._tail_s
            self._Fhat = Fx0 + H0t @ self._tail_x
            self._Yhat = self._Yx + np.transpose(Fxt, (0, 2, 1)) @ self._tail_x
        else:
            Hhat, self._Fhat, self._Yhat = H, self._Fx, self._Yx
            self._tail_s = np.zeros((N, 0, ks))
            self._tail_x = np.zeros((N, 0, self._Fx.shape[2]))
        self._Hhat = 0.5 * (Hhat + np.transpose(Hhat, (0, 2, 1)))
        # M_b of _tail_follow, in the coordinates of V_b
        self._follow = np.stack([H[b][ks:, :].T @ np.linalg.solve(H[b][ks:, ks:], H[b][ks:, :])
                                 for b in range(N)]) if tl else np.zeros((N, nu, nu))
        st = d.settings
        self._shared_mu = MuSolver(self._Hhat, tol_rel=st.mu_tol, max_iter=st.mu_max_iter)
        # tighter than the min-max QP's, the duality gap too: with piqp's default gap tolerance
        # (1e-8) the first move at a sample where U0 binds was 2e-6 off the optimum
        self.qp_settings = QPSettings(1e-10, 1e-11, st.qp_max_iter, eps_gap=1e-12)
        # piqp's sparse solver: a scenario's rows touch the shared moves and its own tail only
        self.sparse: bool | None = None  # None: by size (SPARSE_ABOVE)
        self.last_plans: np.ndarray | None = None  # (N, nu) each scenario's plan, last sample
        self.last_slacks: np.ndarray | None = None  # (N, R) each scenario's slacks
        self.last_sqp_iterations = 0

    # ------------------------------------------------------------------------------------
    def hessian(self, w: np.ndarray) -> np.ndarray:
        """sum_a w_a S_a^T H_a S_a over v (S_a: v -> V_a), the Hessian of sum_a w_a J_a."""
        Hv = np.zeros((self.nv, self.nv))
        for a in range(w.size):
            if w[a] != 0.0:
                Hv[np.ix_(self._idx[a], self._idx[a])] += w[a] * self.H[a]
        return Hv

    def lift(self, s: np.ndarray, x: np.ndarray) -> np.ndarray:
        """v from the shared moves s with every tail the unconstrained optimum of its own
        scenario: U^a = -H_tt^-1 (H_t0 s + f_t)."""
        tails = self._tail_s @ s + self._tail_x @ x  # (N, tl)
        return np.concatenate([s, tails.ravel()])

    def plans(self, v: np.ndarray) -> np.ndarray:
        """Each scenario's whole plan V_a = [shared moves; U^a], (N, Np m)."""
        return v[self._idx]

    def scenario_costs(self, P: np.ndarray, f: np.ndarray, c: np.ndarray) -> np.ndarray:
        """J_a(V_a) for plans P (N, nu) (or the same plan (nu,) for every scenario)."""
        P = np.broadcast_to(P, f.shape)
        HP = np.einsum("aij,aj->ai", self.H, P)
        return np.einsum("ai,ai->a", 0.5 * HP + f, P) + c

    def predict_plans(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Each scenario's predicted states under its own plan, PhiX_a x + Gam_a V_a: (N, R)."""
        cons = self.constraints
        return cons.free(x) + np.einsum("arj,aj->ar", cons.Gam, self.plans(v))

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
            fh = self._Fhat @ x
            ch = 0.5 * ((self._Yhat @ x) @ x)
            r = self._shared_mu.solve(fh, ch, self._mu)
            v0 = self.lift(r.U, x)
            mu, value, gap, mu_it, mu_ok = r.mu, r.value, r.gap, r.iterations, r.converged
        t1 = time.perf_counter()
        cons = self.constraints
        inside = bool(np.all(v0 >= self._v_lower) and np.all(v0 <= self._v_upper))
        if inside and self._rows:
            X0 = self._Xmean @ x if self.scenario_cost == "mean" else self.predict_plans(x, v0)
            inside = bool(np.all(X0 <= cons.upper) and np.all(X0 >= cons.lower))
        self.last_qp = None
        self.last_sqp_iterations = 0
        rung, iters, qp_status, usable, v = "", 0, "unconstrained", True, v0
        if not inside:
            sigma = cost_scale(c)
            out = self._solve_limited(x, f, c, v0, mu, sigma)
            usable, rung, iters, qp_status, v = out.usable, out.rung, out.iterations, \
                out.status, out.v
            self.last_sqp_iterations = out.sqp_iterations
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

    def _violated(self, x: np.ndarray, v: np.ndarray, sigma: float
                  ) -> tuple[np.ndarray, np.ndarray]:
        """(N, R) masks of the upper and lower state rows the plans of v violate (beyond
        1e-9 sigma, the QP's tolerance)."""
        cons = self.constraints
        if not self._rows:
            return np.zeros(cons.lower.shape, dtype=bool), np.zeros(cons.lower.shape, dtype=bool)
        X = cons.free(x) + np.einsum("arj,aj->ar", cons.Gam, self.plans(v))
        tol = 1e-9 * sigma
        with np.errstate(invalid="ignore"):
            return X > cons.upper + tol, X < cons.lower - tol

    def _screen_mean(self, x: np.ndarray, v0: np.ndarray, sigma: float) -> _Screen:
        """Rows and bounds that can bind at the optimum of ``mean``: the ellipsoid test of
        :class:`MinMaxMPC` with the constant Hessian H_w = sum_a w_a S_a^T H_a S_a (the mean
        objective is J_w(v°) + 1/2 (v - v°)^T H_w (v - v°) plus the slack terms)."""
        st = self.design.settings
        cons = self.constraints
        Hm, Hinv = self._Hmean, self._Hmean_inv
        delta = np.inf
        for vf in self._candidates(x, v0):
            eps = self.scenario_slacks(x, self.plans(vf)) if self._rows else np.zeros(0)
            if not st.soft_constraints and eps.max(initial=0.0) > 0.0:
                continue
            dv = vf - v0
            delta = min(delta, 0.5 * dv @ Hm @ dv + self._penalty(eps))
        r2 = 2.0 * delta * (1.0 + 1e-6) if np.isfinite(delta) else np.inf
        tiny = 1e-9 * sigma
        half = np.sqrt(r2 * np.diag(Hinv)) if np.isfinite(r2) else np.full(self.nv, np.inf)
        keep_lo = np.isfinite(self._v_lower) & (self._v_lower >= v0 - half - tiny)
        keep_hi = np.isfinite(self._v_upper) & (self._v_upper <= v0 + half + tiny)
        up, dn = self._box_rows(x, sigma)
        if np.isfinite(r2) and (up.any() or dn.any()):
            X0 = cons.free(x) + np.einsum("arj,aj->ar", cons.Gam, self.plans(v0))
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
        st = self.design.settings
        cons = self.constraints
        up, dn = self._box_rows(x, sigma)
        keep_lo, keep_hi = np.isfinite(self._v_lower), np.isfinite(self._v_upper)
        F_f = np.inf
        for vf in self._candidates(x, v0):
            P = self.plans(vf)
            eps = self.scenario_slacks(x, P) if self._rows else np.zeros(0)
            if not st.soft_constraints and eps.max(initial=0.0) > 0.0:
                continue
            F_f = min(F_f, float(self.scenario_costs(P, f, c).max()) + self._penalty(eps))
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
                keep_hi: np.ndarray) -> _Scaled:
        """The state rows ``up``/``dn`` (N, R) over (v, eps) with one slack column per
        (scenario, row) a row uses (none for hard constraints), scaled by sigma."""
        st = self.design.settings
        cons = self.constraints
        R = cons.lower.shape[1]
        nv = self.nv
        v_l = np.where(keep_lo, self._v_lower / sigma, -np.inf)
        v_u = np.where(keep_hi, self._v_upper / sigma, np.inf)
        if not (up.any() or dn.any()):  # U0 alone
            return _Scaled(f / sigma, c / sigma**2, np.zeros((0, nv)), np.zeros(0), np.zeros(0),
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
        return _Scaled(f / sigma, c / sigma**2, G, h_l, h_u, v_l, v_u,
                       cols if soft else np.zeros(0, dtype=int), st.slack_penalty / sigma,
                       st.slack_quadratic)

    def _unscale(self, y: np.ndarray, p: _Scaled, sigma: float) -> tuple[np.ndarray, np.ndarray]:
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
        sparse = self.sparse if self.sparse is not None else qp.c.size > SPARSE_ABOVE
        sol = solve_qp(qp, self.qp_settings, sparse)
        if _usable(sol, qp) or not st.qp_retry:
            return sol, ""
        retry = solve_qp(qp, QPSettings(1e-7, 1e-8, st.qp_retry_max_iter, 1e-9), sparse)
        retry.iterations += sol.iterations
        return (retry, "retry") if _usable(retry, qp) else (sol, "")

    # ------------------------------------------------------------------------------------
    def _solve_limited(self, x: np.ndarray, f: np.ndarray, c: np.ndarray, v0: np.ndarray,
                       mu0: np.ndarray, sigma: float) -> _Outcome:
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
        vu, vd = self._violated(x, v0, sigma)
        cu, cd = self._violated(x, v, sigma)
        work = {"up": up_c & (vu | cu), "dn": dn_c & (vd | cd), "full": False}

        def problem() -> _Scaled:
            return self._scaled(x, f, c, sigma, work["up"], work["dn"], keep_lo, keep_hi)

        def widen(v_new: np.ndarray) -> _Scaled | None:
            """The problem with every row that can bind if plan v_new (scaled) violates a row
            left out, else None."""
            if work["full"]:
                return None
            vu, vd = self._violated(x, v_new * sigma, sigma)
            if not ((up_c & vu & ~work["up"]).any() or (dn_c & vd & ~work["dn"]).any()):
                return None
            work.update(up=up_c.copy(), dn=dn_c.copy(), full=True)
            return problem()

        out = _Outcome()
        if self.scenario_cost == "mean":
            p = problem()
            ok = self._mean_qp(p, out)
            if ok and (wide := widen(out.v)) is not None:
                p = wide
                ok = self._mean_qp(p, out)
        else:
            p = problem()
            ok = self._sqp(p, widen, v / sigma, np.asarray(mu0, dtype=float), out)
            p = out.problem
        if not ok:
            return out
        out.v, out.eps = self._unscale(np.concatenate([out.v, out.e]), p, sigma)
        if self.scenario_cost == "max" and self._tl:
            inactive = np.nonzero(out.lam < INACTIVE)[0]
            if inactive.size:
                self._own_tails(x, f, sigma, inactive, up_c, dn_c, keep_lo, keep_hi, out)
        return out

    def _solve_recorded(self, qp: QPProblem, out: _Outcome) -> QPSolution | None:
        """Solve ``qp`` (kept as ``last_qp``), adding its iterations, status and rung to
        ``out``; the solution if usable, else None."""
        self.last_qp = qp
        sol, rung = self._solve(qp)
        out.iterations += sol.iterations
        out.status = sol.status
        out.rung = out.rung or rung
        return sol if _usable(sol, qp) else None

    def _mean_qp(self, p: _Scaled, out: _Outcome) -> bool:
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

    def _sqp(self, p: _Scaled, widen: Callable[[np.ndarray], _Scaled | None], v: np.ndarray,
             lam: np.ndarray, out: _Outcome) -> bool:
        """The epigraph problem of ``max`` over the rows of ``p`` (scaled) by SQP from the plan
        v (module docstring); the result (scaled), the multipliers and the problem solved go
        to ``out``. ``widen(v)`` gives a problem with more rows when a QP's solution v violates
        a row left out (the step is then not taken, the QP is solved again with them)."""
        N, nv = self.H.shape[0], self.nv
        lam = lam.copy()
        v = np.clip(v, p.v_l, p.v_u)

        def setup(p: _Scaled):
            ns, k = p.slack_rows.size, p.G.shape[0]
            Gv, Ge = p.G[:, :nv], p.G[:, nv:]
            slack_col = np.nonzero(Ge)[1]  # each row has exactly one slack column (soft)
            G = np.zeros((k + N, nv + ns + 1))
            G[:k, : nv + ns] = p.G
            G[k:, -1] = -1.0
            h_l = np.concatenate([p.h_l, np.full(N, -np.inf)])
            x_l = np.concatenate([p.v_l, np.zeros(ns), [-np.inf]])
            x_u = np.concatenate([p.v_u, np.full(ns, np.inf), [np.inf]])
            cvec = np.concatenate([np.zeros(nv), np.full(ns, p.rho), [1.0]])
            Pm = np.zeros((nv + ns + 1, nv + ns + 1))
            Pm[nv : nv + ns, nv : nv + ns] = p.rho2 * np.eye(ns)
            epi = np.arange(k, k + N)[:, None]  # the rows of the epigraph (one a scenario)
            return ns, k, Gv, Ge, slack_col, G, h_l, x_l, x_u, cvec, Pm, epi

        def least_slacks(v: np.ndarray) -> np.ndarray:
            e = np.zeros(ns)
            if ns:
                val = Gv @ v
                with np.errstate(invalid="ignore"):
                    viol = np.where(np.isfinite(p.h_u), val - p.h_u, p.h_l - val)
                np.maximum.at(e, slack_col, np.nan_to_num(viol, nan=0.0))
            return e

        def merit(v: np.ndarray, e: np.ndarray) -> tuple[float, np.ndarray]:
            J = self.scenario_costs(self.plans(v), p.f, p.c)
            return float(J.max() + p.rho * e.sum() + 0.5 * p.rho2 * (e @ e)), J

        def start(v: np.ndarray):
            e = least_slacks(v)
            val = Gv @ v + Ge @ e
            ok = bool(np.all(val <= p.h_u + 1e-12) and np.all(val >= p.h_l - 1e-12))
            return e, ok, *merit(v, e)

        ns, k, Gv, Ge, slack_col, G, h_l, x_l, x_u, cvec, Pm, epi = setup(p)
        e, feasible, F, J = start(v)
        converged = False
        it = 0
        for it in range(1, SQP_MAX_ITER + 1):
            P = self.plans(v)
            grad = np.einsum("aij,aj->ai", self.H, P) + p.f  # (N, nu): dJ_a/dV_a
            W = self.hessian(lam)
            if self._tl:  # the tails of (nearly) inactive scenarios follow the shared moves
                W += self._tail_follow(lam)
            Pm[:nv, :nv] = W
            cvec[:nv] = -W @ v
            G[k:, :nv] = 0.0
            G[epi, self._idx] = grad
            h_u = np.concatenate([p.h_u, np.einsum("ai,ai->a", grad, P) - J])
            qp = QPProblem(Pm.copy(), cvec.copy(), G.copy(), h_l, h_u, x_l, x_u)
            sol = self._solve_recorded(qp, out)
            if sol is None:
                out.sqp_iterations += it
                return False
            y = sol.x
            v_new, e_new, z_new = y[:nv], np.clip(y[nv : nv + ns], 0.0, None), float(y[-1])
            if (wide := widen(v_new)) is not None:  # a row left out binds: carry them all
                p = wide
                ns, k, Gv, Ge, slack_col, G, h_l, x_l, x_u, cvec, Pm, epi = setup(p)
                e, feasible, F, J = start(v)
                continue
            zu = np.asarray(sol.info.get("z_u", np.zeros(0)))
            lam_new = np.clip(zu[k:], 0.0, None) if zu.size == k + N else lam
            lam_new = lam_new / lam_new.sum() if lam_new.sum() > 0 else np.full(N, 1.0 / N)
            pred = F - (z_new + p.rho * e_new.sum() + 0.5 * p.rho2 * (e_new @ e_new))
            done = pred <= SQP_TOL * max(1.0, abs(F))
            d, de = v_new - v, e_new - e
            t = 1.0
            F_t, J_t = merit(v_new, e_new)
            if not feasible:  # the first QP's solution meets hard rows the start did not
                feasible = True
            else:  # backtracking (Armijo) on the merit, which the QP step descends
                while F_t > F - 1e-4 * t * max(pred, 0.0) and t >= 1e-10:
                    t *= 0.5
                    F_t, J_t = merit(v + t * d, e + t * de)
            if t >= 1e-10:
                v, e, F, J = v + t * d, e + t * de, F_t, J_t
                lam = lam_new
            if done or t < 1e-10:  # no descent left at this precision: stop there
                converged = done
                break
        out.sqp_iterations += it
        out.v, out.e, out.lam, out.usable, out.problem = v, e, lam, True, p
        out.converged = converged
        out.gap = float(J.max() - lam @ J)  # scaled; the step scales it back
        return True

    def _tail_follow(self, lam: np.ndarray) -> np.ndarray:
        """The curvature the SQP gives the tails of scenarios with a small multiplier lambda_b
        (< SQP_DELTA), whose exact Lagrangian curvature lambda_b H_b vanishes: SQP_FOLLOW times
        M_b = [H_0t; H_tt] H_tt^-1 [H_t0, H_tt] of J_b's Hessian. Its quadratic form
        (H_t0 ds + H_tt dt)^T H_tt^-1 (H_t0 ds + H_tt dt) vanishes when the tail makes the
        scenario's own optimal response dt = -H_tt^-1 H_t0 ds to a change ds of the shared moves:
        such a tail follows the shared moves (its scenario does not become the worst one by being
        left behind), the QP stays strictly convex, the Hessian of the shared moves after the
        tails are minimised out stays the exact one (sum_a lambda_a H_a), and with the small
        weight the tail is otherwise free to lower its slacks in one step (a weight of one made
        it creep there over tens of iterations on the battery)."""
        M = np.zeros((self.nv, self.nv))
        for b in np.nonzero(lam < SQP_DELTA)[0]:
            i = self._idx[b]
            M[np.ix_(i, i)] += SQP_FOLLOW * (1.0 - lam[b] / SQP_DELTA) * self._follow[b]
        return M

    def _own_tails(self, x: np.ndarray, f: np.ndarray, sigma: float, which: np.ndarray,
                   up_c: np.ndarray, dn_c: np.ndarray, keep_lo: np.ndarray,
                   keep_hi: np.ndarray, out: _Outcome) -> None:
        """Replace the tails of scenarios ``which`` (inactive: mu_a = 0) in ``out.v`` by each
        one's own optimum given the shared moves, among the optimal solutions of ``max``: min
        sum_a J_a over those tails with each row relaxed by the slack ``max`` gave it (so the
        slacks, hence the objective of ``max``, stay; the tail of ``max`` is feasible for it
        and has J_a <= z, so the own optimum does too). One QP, rows added as in the first
        step."""
        cons = self.constraints
        ks, tl = self._ks, self._tl
        m, n = self.design.model.m, self.design.model.n
        R = cons.lower.shape[1]
        v = out.v
        s = v[:ks]
        nt = which.size * tl
        tails = np.concatenate([np.arange(ks + a * tl, ks + (a + 1) * tl) for a in which])
        Hb = np.zeros((nt, nt))
        q = np.zeros(nt)
        for j, a in enumerate(which):
            sl = slice(j * tl, (j + 1) * tl)
            Ha = self.H[a]
            Hb[sl, sl] = Ha[ks:, ks:]
            q[sl] = (Ha[ks:, :ks] @ s + f[a, ks:]) / sigma
        free = cons.free(x) + np.einsum("arj,j->ar", cons.Gam[:, :, :ks], s)  # shared fixed
        # rows of the first shared_moves stages depend on the shared moves alone: fixed here
        rows = np.zeros((cons.lower.shape[0], R), dtype=bool)
        rows[which, ks // m * n :] = True
        up_c, dn_c = up_c & rows, dn_c & rows
        eps = out.eps + 1e-9 * sigma  # the slacks of max (and the QP's tolerance)
        vu, vd = self._violated(x, v, sigma)
        up_w, dn_w = up_c & (vu | (out.eps > 0)), dn_c & (vd | (out.eps > 0))
        lo = np.where(keep_lo[tails], self._v_lower[tails] / sigma, -np.inf)
        hi = np.where(keep_hi[tails], self._v_upper[tails] / sigma, np.inf)
        for _ in range(2):  # the rows v's own-tail plan violates, then every row that can bind
            au, ru = np.nonzero(up_w)
            ad, rd = np.nonzero(dn_w)
            A, Rr = np.concatenate([au, ad]), np.concatenate([ru, rd])
            pos = np.searchsorted(which, A)
            G = np.zeros((A.size, nt))
            G[np.arange(A.size)[:, None], pos[:, None] * tl + np.arange(tl)] = \
                cons.Gam[A, Rr][:, ks:]
            h_l = np.full(A.size, -np.inf)
            h_u = np.full(A.size, np.inf)
            h_u[: au.size] = (cons.upper[au, ru] + eps[au, ru] - free[au, ru]) / sigma
            h_l[au.size :] = (cons.lower[ad, rd] - eps[ad, rd] - free[ad, rd]) / sigma
            qp = QPProblem(Hb, q, G, h_l, h_u, lo, hi)
            sol, _ = self._solve(qp)
            out.iterations += sol.iterations
            if not _usable(sol, qp):
                return  # keep the tails of max (optimal too)
            trial = v.copy()
            trial[tails] = sol.x * sigma
            X = self.predict_plans(x, trial)
            with np.errstate(invalid="ignore"):
                new_u = up_c & ~up_w & (X > cons.upper + eps)
                new_d = dn_c & ~dn_w & (X < cons.lower - eps)
            if not (new_u.any() or new_d.any()):
                out.v = trial
                return
            up_w, dn_w = up_c.copy(), dn_c.copy()

@dataclass
class _Outcome:
    """What :meth:`MultistageMPC._solve_limited` found (v unscaled once it returns)."""

    v: np.ndarray | None = None
    usable: bool = False
    rung: str = ""
    iterations: int = 0
    status: str = "unsolved"
    lam: np.ndarray | None = None
    e: np.ndarray | None = None  # the slack columns of the problem solved (scaled)
    eps: np.ndarray | None = None  # (N, R) the slacks, unscaled
    problem: _Scaled | None = None
    sqp_iterations: int = 0
    converged: bool = True
    gap: float = 0.0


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


def _usable(sol: QPSolution, qp: QPProblem) -> bool:
    return sol.status == "solved" and sol.x.size == qp.c.size and bool(np.isfinite(sol.x).all())
