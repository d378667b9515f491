"""The ``scenario_cost: max`` problem of the scenario MPC, solved by SQP.

With the condensed per-model costs J_a(V_a) = 1/2 V_a^T H_a V_a + f_a^T V_a + c_a of the
scenario plans V_a = S_a v (:mod:`mmctl.core.multistage`), the ``max`` problem is the epigraph

    min_{v, eps, z} z + p(eps)   s.t.  J_a(S_a v) <= z  (all a),  G [v; eps] in [h_l, h_u],
                                       v in [v_l, v_u],  eps >= 0,

with p(eps) = rho ||eps||_1 + rho2/2 ||eps||^2. Its epigraph rows are quadratic, so it is a
convex QCQP, not a QP. :meth:`ScenarioMax.solve` solves it by sequential quadratic programming:
each iterate is a real QP in (v, eps, z) with the epigraph rows linearised at the current plan,
J_a(v_k) + g_a^T (v - v_k) <= z, and the Lagrangian Hessian sum_a lambda_a S_a^T H_a S_a (the
multipliers lambda of the previous QP) as its Hessian, the tails of scenarios with
lambda_a ~ 0 following the shared move (:meth:`ScenarioMax.tail_follow`); a backtracking line
search on the convex merit max_a J_a + p keeps every iterate feasible and descending, and near
the solution the full Newton steps converge fast (two QPs a constrained sample on the paper
example). The epigraph multipliers sum to one (stationarity in z) and are recorded as mu.

Without an active limit the ``max`` problem is a min-max over the shared move alone, each
tail optimal for its own scenario (:meth:`ScenarioMax.unconstrained`: the projected-Newton
solver of (27) on the Schur complements of the tails). The tails of scenarios whose epigraph
row is not active are not determined by it; :meth:`ScenarioMax.own_tails` gives the canonical
ones (each such scenario's own optimal tail given the shared move).

The problem comes scaled by the cost scale sigma (:class:`Scaled`); the result goes to an
:class:`Outcome`, which the mean QP of :class:`~mmctl.core.multistage.MultistageMPC` fills too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mmctl.core.constraints import SoftConstraints
from mmctl.core.minmax import MuResult, MuSolver
from mmctl.core.qp import QPProblem, QPSolution

SQP_TOL = 1e-9  # stop when the predicted decrease of the merit is below this (unit cost)
SQP_MAX_ITER = 50
SQP_DELTA = 1e-3  # a multiplier below this: the scenario's tail follows the shared moves
SQP_FOLLOW = 1e-6  # weight of that follow term (small: the tails stay free for their slacks)


@dataclass
class Scaled:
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


@dataclass
class Outcome:
    """What the scenario problem at a constrained sample found (v unscaled once
    :meth:`~mmctl.core.multistage.MultistageMPC._solve_limited` returns it)."""

    v: np.ndarray | None = None
    usable: bool = False
    rung: str = ""
    iterations: int = 0
    status: str = "unsolved"
    lam: np.ndarray | None = None
    e: np.ndarray | None = None  # the slack columns of the problem solved (scaled)
    eps: np.ndarray | None = None  # (N, R) the slacks, unscaled
    problem: Scaled | None = None
    sqp_iterations: int = 0
    converged: bool = True
    gap: float = 0.0


#: solves one QP (recording its iterations, status and rung in the outcome): x if usable
SolveQP = Callable[[QPProblem, Outcome], QPSolution | None]


class ScenarioMax:
    """The scenario tree of one design (the first move shared, then one tail a scenario), its
    costs and predicted states, and the ``max`` problem over them: without limits
    (:meth:`unconstrained`), by SQP where some limit binds (:meth:`solve`), and the canonical
    tails of its inactive scenarios (:meth:`own_tails`).

    Parameters
    ----------
    H, Fx, Yx
        (N, nu, nu), (N, nu, n), (N, n, n): the condensed costs J_a(V) = 1/2 V^T H_a V
        + (Fx_a x)^T V + 1/2 x^T Yx_a x of the scenarios.
    cons
        The state boxes (25a) of the scenarios and the box U0 (25b) on each one's moves.
    m
        The number of inputs: the first m entries of every V_a (the first move) are shared.
    mu_tol, mu_max_iter
        The relative gap tolerance and iteration cap of the projected-Newton solver of (27).

    Attributes
    ----------
    idx
        (N, nu) V_a = v[idx[a]]: the shared move, then scenario a's tail.
    nv
        The length of v (the shared move and every tail).
    v_lower, v_upper
        (nv,) the box U0 on v.
    rows
        Whether any state row is finite (without, only U0 can bind).
    """

    def __init__(self, H: np.ndarray, Fx: np.ndarray, Yx: np.ndarray, cons: SoftConstraints,
                 m: int, mu_tol: float, mu_max_iter: int) -> None:
        N, nu = H.shape[0], H.shape[1]
        self.H, self.cons = H, cons
        self.ks = ks = m
        self.tl = tl = nu - ks
        self.nv = ks + N * tl
        self.idx = np.stack([np.concatenate([np.arange(ks), ks + a * tl + np.arange(tl)])
                             for a in range(N)])
        self.v_lower = np.concatenate([cons.u_lower[:ks], np.tile(cons.u_lower[ks:], N)])
        self.v_upper = np.concatenate([cons.u_upper[:ks], np.tile(cons.u_upper[ks:], N)])
        self.rows = bool(np.isfinite(cons.upper).any() or np.isfinite(cons.lower).any())
        self.n = Yx.shape[1]
        self.has_tails = tl > 0
        # the tails eliminated (Schur complements): without limits, a min-max over the shared
        # moves, each tail the optimum of its own scenario
        if self.has_tails:
            H00, H0t, Htt = H[:, :ks, :ks], H[:, :ks, ks:], H[:, ks:, ks:]
            Htt_inv = np.linalg.inv(Htt)
            self._tail_s = -Htt_inv @ np.transpose(H0t, (0, 2, 1))  # (N, tl, ks)
            Fx0, Fxt = Fx[:, :ks], Fx[:, ks:]
            self._tail_x = -Htt_inv @ Fxt  # (N, tl, n)
            Hhat = H00 + H0t @ self._tail_s
            self._Fhat = Fx0 + H0t @ self._tail_x
            self._Yhat = Yx + np.transpose(Fxt, (0, 2, 1)) @ self._tail_x
        else:
            Hhat, self._Fhat, self._Yhat = H, Fx, Yx
            self._tail_s = np.zeros((N, 0, ks))
            self._tail_x = np.zeros((N, 0, Fx.shape[2]))
        Hhat = 0.5 * (Hhat + np.transpose(Hhat, (0, 2, 1)))
        self._shared_mu = MuSolver(Hhat, tol_rel=mu_tol, max_iter=mu_max_iter)
        # M_b of tail_follow, in the coordinates of V_b
        self.follow = np.stack([H[b][ks:, :].T @ np.linalg.solve(H[b][ks:, ks:], H[b][ks:, :])
                                for b in range(N)]) if self.has_tails else np.zeros((N, nu, nu))

    def unconstrained(self, x: np.ndarray, mu0: np.ndarray | None) -> tuple[np.ndarray, MuResult]:
        """The ``max`` problem without limits at x: the min-max over the shared moves s on the
        Schur complements (27), warm-started from mu0, and v with every tail the unconstrained
        optimum of its own scenario, U^a = -H_tt^-1 (H_t0 s + f_t)."""
        fh = self._Fhat @ x
        ch = 0.5 * ((self._Yhat @ x) @ x)
        r = self._shared_mu.solve(fh, ch, mu0)
        tails = self._tail_s @ r.U + self._tail_x @ x  # (N, tl)
        return np.concatenate([r.U, tails.ravel()]), r

    def predict(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Each scenario's predicted states under its own plan, PhiX_a x + Gam_a V_a: (N, R)."""
        cons = self.cons
        return cons.free(x) + np.einsum("arj,aj->ar", cons.Gam, v[self.idx])

    def violated(self, x: np.ndarray, v: np.ndarray, sigma: float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(N, R) masks of the upper and lower state rows the plans of v violate (beyond
        1e-9 sigma, the QP's tolerance)."""
        cons = self.cons
        if not self.rows:
            return np.zeros(cons.lower.shape, dtype=bool), np.zeros(cons.lower.shape, dtype=bool)
        X = self.predict(x, v)
        tol = 1e-9 * sigma
        with np.errstate(invalid="ignore"):
            return X > cons.upper + tol, X < cons.lower - tol

    def hessian(self, w: np.ndarray) -> np.ndarray:
        """sum_a w_a S_a^T H_a S_a over v (S_a: v -> V_a), the Hessian of sum_a w_a J_a."""
        Hv = np.zeros((self.nv, self.nv))
        for a in range(w.size):
            if w[a] != 0.0:
                Hv[np.ix_(self.idx[a], self.idx[a])] += w[a] * self.H[a]
        return Hv

    def costs(self, P: np.ndarray, f: np.ndarray, c: np.ndarray) -> np.ndarray:
        """J_a(V_a) for plans P (N, nu) (or the same plan (nu,) for every scenario)."""
        P = np.broadcast_to(P, f.shape)
        HP = np.einsum("aij,aj->ai", self.H, P)
        return np.einsum("ai,ai->a", 0.5 * HP + f, P) + c

    def tail_follow(self, lam: np.ndarray) -> np.ndarray:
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
            i = self.idx[b]
            M[np.ix_(i, i)] += SQP_FOLLOW * (1.0 - lam[b] / SQP_DELTA) * self.follow[b]
        return M

    def solve(self, p: Scaled, widen: Callable[[np.ndarray], Scaled | None], v: np.ndarray,
              lam: np.ndarray, out: Outcome, solve_qp: SolveQP) -> bool:
        """The epigraph problem over the rows of ``p`` (scaled) by SQP from the plan v (module
        docstring); the result (scaled), the multipliers and the problem solved go to ``out``.
        ``widen(v)`` gives a problem with more rows when a QP's solution v violates a row left
        out (the step is then not taken, the QP is solved again with them); ``solve_qp``
        solves each QP. False when a QP has no usable solution."""
        N, nv = self.H.shape[0], self.nv
        lam = lam.copy()
        v = np.clip(v, p.v_l, p.v_u)

        def setup(p: Scaled):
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
            J = self.costs(v[self.idx], p.f, p.c)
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
            P = v[self.idx]
            grad = np.einsum("aij,aj->ai", self.H, P) + p.f  # (N, nu): dJ_a/dV_a
            W = self.hessian(lam)
            if self.has_tails:  # the tails of (nearly) inactive scenarios follow the shared moves
                W += self.tail_follow(lam)
            Pm[:nv, :nv] = W
            cvec[:nv] = -W @ v
            G[k:, :nv] = 0.0
            G[epi, self.idx] = grad
            h_u = np.concatenate([p.h_u, np.einsum("ai,ai->a", grad, P) - J])
            qp = QPProblem(Pm.copy(), cvec.copy(), G.copy(), h_l, h_u, x_l, x_u)
            sol = solve_qp(qp, out)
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

    def own_tails(self, x: np.ndarray, f: np.ndarray, sigma: float, which: np.ndarray,
                  up_c: np.ndarray, dn_c: np.ndarray, keep_lo: np.ndarray, keep_hi: np.ndarray,
                  out: Outcome, solve: Callable[[QPProblem], tuple[QPSolution, str]]) -> None:
        """Replace the tails of scenarios ``which`` (inactive: mu_a = 0) in ``out.v`` by each
        one's own optimum given the shared moves, among the optimal solutions of ``max``: min
        sum_a J_a over those tails with each row relaxed by the slack ``max`` gave it (so the
        slacks, hence the objective of ``max``, stay; the tail of ``max`` is feasible for it
        and has J_a <= z, so the own optimum does too). One QP (solved by ``solve``), rows
        added as in the first step."""
        cons = self.cons
        ks, tl, n = self.ks, self.tl, self.n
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
        # the rows of the first stage depend on the shared move alone: fixed here
        rows = np.zeros((cons.lower.shape[0], R), dtype=bool)
        rows[which, n:] = True
        up_c, dn_c = up_c & rows, dn_c & rows
        eps = out.eps + 1e-9 * sigma  # the slacks of max (and the QP's tolerance)
        vu, vd = self.violated(x, v, sigma)
        up_w, dn_w = up_c & (vu | (out.eps > 0)), dn_c & (vd | (out.eps > 0))
        lo = np.where(keep_lo[tails], self.v_lower[tails] / sigma, -np.inf)
        hi = np.where(keep_hi[tails], self.v_upper[tails] / sigma, np.inf)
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
            sol, _ = solve(qp)
            out.iterations += sol.iterations
            if not usable(sol, qp):
                return  # keep the tails of max (optimal too)
            trial = v.copy()
            trial[tails] = sol.x * sigma
            X = self.predict(x, trial)
            with np.errstate(invalid="ignore"):
                new_u = up_c & ~up_w & (X > cons.upper + eps)
                new_d = dn_c & ~dn_w & (X < cons.lower - eps)
            if not (new_u.any() or new_d.any()):
                out.v = trial
                return
            up_w, dn_w = up_c.copy(), dn_c.copy()


def usable(sol: QPSolution, qp: QPProblem) -> bool:
    """Whether piqp solved ``qp`` with a finite solution of its size."""
    return sol.status == "solved" and sol.x.size == qp.c.size and bool(np.isfinite(sol.x).all())
