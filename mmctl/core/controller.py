"""The ISM + min-max multi-model MPC of Section III-C, eqs. (13)-(29).

Offline (:func:`design`): Abar^alpha (8), the weights Qbar^alpha, S^alpha of (13), the
terminal weights P^alpha (CARE of (Abar^alpha, B, Qbar^alpha, R^alpha); or the DARE of the
discrete stage cost, or that stage cost's state weight), the extended system in reduced
(17)-(22) or full (14)-(16) form, its exact ZOH discretisation (23), one discrete stage cost
(exact Van Loan, the paper's Ts*Gamma of (24), or the sampled x_k^T Q x_k + u_k^T R u_k of a
discrete-time design), and the condensed per-model costs.

Online (:meth:`MinMaxMPC.step`): mu° by (27) with a duality-gap certificate, then the QP
(24)-(25) with mu° fixed and soft state constraints (exact l1 penalty), first move (29).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from mmctl.core.condense import Condensed, condense
from mmctl.core.constraints import SoftConstraints
from mmctl.core.discretize import paper_cost, sampled_cost, zoh, zoh_cost
from mmctl.core.ism import left_inverse, projected_dynamics
from mmctl.core.minmax import MuResult, MuSolver, model_costs, weighted
from mmctl.core.models import MultiModel
from mmctl.core.qp import QPProblem, QPSolution, solve_qp
from mmctl.core.reduction import ExtendedModel, extended_model
from mmctl.core.riccati import care_of_model, dare
from mmctl.core.settings import MPCSettings
from mmctl.errors import DesignError

# every sample status (status_counts and the run line list them in this order; docs/status.md)
STATUSES = ("solved", "softened", "retried", "fallback", "failed")


@dataclass(frozen=True)
class MPCDesign:
    """Everything computed offline; per-model arrays are indexed by alpha - 1."""

    settings: MPCSettings
    model: MultiModel
    Bplus: np.ndarray
    Abar: np.ndarray  # the prediction dynamics: Abar^alpha (sliding) or A^alpha (plant)
    Qbar: np.ndarray
    S: np.ndarray
    P: np.ndarray
    ext: ExtendedModel
    Ad_ext: np.ndarray
    Bd_ext: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    Qd: np.ndarray
    Md: np.ndarray
    Rd: np.ndarray
    Pw: np.ndarray
    condensed: tuple[Condensed, ...]

    @property
    def nu(self) -> int:
        return self.model.m * self.settings.Np


def cost_weights(
    Abar: np.ndarray, Bplus: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Qbar = Q + Abar^T B+^T R B+ Abar and S = Abar^T B+^T R of eq. (13).

    Since B+ Abar = 0 (docs/paper-notes.md), Qbar = Q and S = 0; the general formula is kept and the
    identity is checked by the tests rather than assumed.
    """
    K = np.einsum("ij,ajk->aik", Bplus, Abar)  # B+ Abar^alpha
    Qbar = Q + np.einsum("aji,ajk,akl->ail", K, R, K)
    S = np.einsum("aji,ajk->aik", K, R)
    return Qbar, S


def design(model: MultiModel, settings: MPCSettings,
           labels: tuple[int, ...] | None = None) -> MPCDesign:
    """Offline design of the controller (everything that does not depend on the state).

    ``labels``: the 1-based number of each model in the configuration, for error messages
    (default 1..N; a nominal controller designs one model of several).
    """
    st = settings
    N, n, m = model.N, model.n, model.m
    Bplus = left_inverse(model.B)
    if st.dynamics == "sliding":
        Abar = projected_dynamics(model.A, model.B, Bplus)
        Qbar, S = cost_weights(Abar, Bplus, st.Q, st.R)
    else:
        if st.formulation != "full":
            raise DesignError("prediction with the plant dynamics needs mpc.formulation: full "
                              "(the reduction (17)-(22) relies on B+ Abar = 0)")
        Abar = model.A.copy()
        Qbar, S = st.Q.copy(), np.zeros((N, n, m))
    labels = tuple(range(1, N + 1)) if labels is None else tuple(labels)
    sliding = st.dynamics == "sliding"
    P = np.stack([care_of_model(Abar[a], model.B, Qbar[a], S[a], st.R[a], labels[a], sliding)
                  for a in range(N)])

    ext = extended_model(st.formulation, Abar, model.B, Bplus)
    with np.errstate(all="ignore"):
        Ad_ext, Bd_ext = zoh(ext.Ae, ext.Be, st.Ts)  # eq. (23) on the stacked system
    if not (np.all(np.isfinite(Ad_ext)) and np.all(np.isfinite(Bd_ext))):
        raise DesignError(f"mpc.Ts: the zero-order hold over Ts = {st.Ts:g} s overflows "
                          f"(max|A| Ts = {np.abs(ext.Ae).max() * st.Ts:.3g}); choose a smaller Ts")
    Ad = np.empty((N, n, n))
    Bd = np.empty((N, n, m))
    Qd = np.empty((N, n, n))
    Md = np.empty((N, n, m))
    Rd = np.empty((N, m, m))
    Pw = np.empty((N, n, n))
    condensed = []
    for a in range(N):
        Ea = ext.E[a]
        Ad[a] = Ea @ Ad_ext @ Ea.T
        Bd[a] = Ea @ Bd_ext
        if not np.allclose(Ea @ Ad_ext, Ad[a] @ Ea, rtol=0, atol=1e-10 * (1 + abs(Ad_ext).max())):
            raise DesignError("extended system is not block separable (internal error)")
        Qw = ext.transform_weight(Qbar[a], a)
        Sw = ext.transform_cross(S[a], a)
        if st.cost_discretization == "exact":
            Qd[a], Md[a], Rd[a] = zoh_cost(ext.Aw[a], ext.Bw, Qw, Sw, st.R[a], st.Ts)
        elif st.cost_discretization == "paper":
            Qd[a], Md[a], Rd[a] = paper_cost(Ad[a], Bd[a], Qw, Sw, st.R[a], st.Ts)
        elif st.cost_discretization == "sampled":
            Qd[a], Md[a], Rd[a] = sampled_cost(Qw, Sw, st.R[a])
        else:
            raise DesignError(f"unknown mpc.cost_discretization {st.cost_discretization!r}")
        if st.terminal == "care":
            Pw[a] = ext.transform_weight(P[a], a)
        elif st.terminal == "dare":  # of the stage cost just chosen (sampled: no Ts factor)
            Pw[a] = dare(Ad[a], Bd[a], Qd[a], Md[a], Rd[a])
        elif st.terminal == "stage":  # one more stage with zero input (sampled: Q^alpha)
            Pw[a] = Qd[a].copy()
        else:
            raise DesignError(f"unknown mpc.terminal {st.terminal!r}")
        condensed.append(condense(Ad[a], Bd[a], Qd[a], Md[a], Rd[a], Pw[a], ext.C[a], st.Np))
    return MPCDesign(
        st, model, Bplus, Abar, Qbar, S, P, ext, Ad_ext, Bd_ext, Ad, Bd, Qd, Md, Rd, Pw,
        tuple(condensed),
    )


@dataclass(slots=True)
class ControllerStep:
    """What the controller decided at one sample t_k (one row of the trace's ``mpc`` group).

    Attributes
    ----------
    u0
        First move applied over [t_k, t_k + Ts), eq. (29).
    U
        Whole planned sequence (Np * m).
    mu
        mu° of (27).
    J
        The cost (24) of the applied plan with mu° weights: sum mu_alpha J_alpha(U).
    J_models
        J_alpha(U) of each model for the applied plan.
    V, gap, mu_iterations, mu_converged
        V(mu°), its duality gap certificate and iteration count.
    status
        ``solved`` (QP solved, every slack <= slack_tol), ``softened`` (QP solved with state
        constraints relaxed), ``retried`` (the first solve failed and the retry, the first rung
        of the ladder, solved: a plan as good as a solved one; its slack is in ``slack``),
        ``fallback`` (both solves failed; the shifted previous plan gave the move) or
        ``failed`` (no plan: the last input is held).
    rung
        Which rung of the fallback ladder gave the move: "" (none needed), "retry",
        "shifted_plan" or "hold".
    slack
        Largest state-constraint slack.
    iterations
        QP iterations; ``qp_status`` the solver's own status.
    solve_time, mu_time, qp_time
        Wall times (s) of the whole step, of (27) and of the QP.
    """

    u0: np.ndarray
    U: np.ndarray
    mu: np.ndarray
    J: float
    J_models: np.ndarray
    V: float
    gap: float
    mu_iterations: int
    mu_converged: bool
    status: str
    slack: float
    iterations: int
    rung: str
    qp_status: str
    solve_time: float
    mu_time: float
    qp_time: float


@dataclass
class QPSettings:
    """Tolerances and iteration limit of the per-sample QP solve (mutable, for experiments).

    The tolerances are absolute on the problem scaled to unit cost (see :meth:`MinMaxMPC.step`),
    hence relative to the cost scale of the sample.
    """

    eps_abs: float = 1e-9
    eps_rel: float = 1e-10
    max_iter: int = MPCSettings.qp_max_iter  # one default: mpc.qp_max_iter
    eps_gap: float | None = None  # piqp's duality-gap tolerances (abs and rel); None: piqp's


class MinMaxMPC:
    """Online part of the controller: :meth:`step` maps x(t_k) to u0(t_k).

    Each sample: mu° by (27) (:class:`~mmctl.core.minmax.MuSolver`, warm-started), then the
    QP (24)-(25) with mu° fixed. The QP carries only what can bind at this sample:

    1. if the unconstrained minimiser U(mu°) of (27) lies in U0 and meets every state box, it
       is the QP's solution (with zero slack) and no solver is called;
    2. otherwise the optimum U* lies in the ellipsoid (U - U°)^T H(mu°) (U - U°) <= 2 Delta,
       Delta = Phi(U_f) - J_mu(U°) for any candidate plan U_f (the clipped U° and the shifted
       previous plan), Phi the soft-constrained objective; a state row or a bound of U0 whose
       range over that ellipsoid (and over the box U0) stays strictly inside its limit cannot
       bind at U* and is left out. The rows left out are inactive at the optimum of the full
       QP, so the reduced QP has the same solution (convexity).

    The reduced QP is solved with piqp in the variables (U, eps)/sigma, sigma^2 = max_a J_a(0)
    (an exact rescaling); since only limits that can bind are carried, none of them becomes a
    huge finite number near the origin.
    """

    def __init__(self, d: MPCDesign) -> None:
        self.design = d
        st = d.settings
        n, m, Np = d.model.n, d.model.m, st.Np
        self.H = np.stack([c.H for c in d.condensed])
        self._F = np.stack([c.F for c in d.condensed])
        self._Y = np.stack([c.Y for c in d.condensed])
        self._Phi = np.stack([c.Phi for c in d.condensed])
        # the linear map x -> (w0^1, ..., w0^N) through the stacked state z of (17)-(18)
        Z = np.stack([d.ext.from_state(e) for e in np.eye(n)], axis=1)  # (ne, n)
        self._W0 = d.ext.E @ Z  # (N, n, n)
        # x -> f_alpha and x -> c_alpha folded into one matrix each (linear in N)
        self._Fx = self._F @ self._W0  # (N, nu, n)
        self._Yx = np.einsum("aji,ajk,akl->ail", self._W0, self._Y, self._W0)  # (N, n, n)
        Gam = np.stack([c.Gam for c in d.condensed])
        self._Gam = Gam
        self._PhiX = self._Phi @ self._W0  # (N, Np*n, n): free response from x
        self.nu = m * Np
        self.mu_solver = MuSolver(self.H, tol_rel=st.mu_tol, max_iter=st.mu_max_iter)
        self.qp_settings = QPSettings(max_iter=st.qp_max_iter)
        self.constraints = SoftConstraints.build(
            Gam, self._PhiX, st.x_lower, st.x_upper, st.u0_lower, st.u0_upper, Np,
            st.soft_constraints)
        self.ns = self.constraints.ns
        self._plan_age = 0  # samples since the plan in _U_prev came from a solve
        self._mu = None
        self._U_prev: np.ndarray | None = None
        self.last_qp: QPProblem | None = None  # the reduced QP of the last sample (or None)

    def reset(self) -> None:
        """Forget warm starts (mu and the previous plan)."""
        self._mu = None
        self._U_prev = None
        self._plan_age = 0

    def model_data(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-model linear terms f_alpha = F_alpha w0^alpha and constants c_alpha at state x."""
        w0 = self._W0 @ x  # w0^alpha = E_alpha z(x) for all models at once: (N, n)
        f = self._Fx @ x
        c = 0.5 * ((self._Yx @ x) @ x)
        return f, c, w0

    def free_response(self, w0: np.ndarray) -> np.ndarray:
        """Predicted states of every model with U = 0, stacked per model: (N, Np*n)."""
        return (self._Phi @ w0[:, :, None])[:, :, 0]

    def state_rows(self, w0: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """Right-hand sides of the soft state constraints (25a) at w0, divided by sigma: the
        upper and lower rows of ``constraints.G`` (:meth:`SoftConstraints.rows`)."""
        return self.constraints.rows(self.free_response(w0), sigma)

    def predict(self, x: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Predicted states x^alpha_1..x^alpha_Np of every model, shape (N, Np, n)."""
        return self.constraints.predict(x, U).reshape(self.design.model.N,
                                                      self.design.settings.Np, -1)

    def step(self, x: np.ndarray) -> ControllerStep:
        st = self.design.settings
        t0 = time.perf_counter()
        f = self._Fx @ x
        c = 0.5 * ((self._Yx @ x) @ x)
        mu_res = self.mu_solver.solve(f, c, self._mu)
        t1 = time.perf_counter()
        mu = mu_res.mu
        self._mu = mu
        sol = self._solve_qp(x, mu, f, c, mu_res)
        rung = ""
        usable = _usable(sol)
        if not usable and st.qp_retry and self.last_qp is not None:
            retry = self._retry()
            if _usable(retry):
                sol, rung, usable = retry, "retry", True
            else:
                sol = QPSolution(retry.x, sol.status, sol.iterations + retry.iterations,
                                 sol.solve_time + retry.solve_time)
        t2 = time.perf_counter()
        if usable:
            # an interior point meets the box U0 only to its tolerance: project the plan onto it
            cons = self.constraints
            U = np.clip(sol.x[: self.nu], cons.u_lower, cons.u_upper)
            eps = sol.x[self.nu :]
            slack = float(eps.max()) if eps.size else 0.0
            status = "retried" if rung else ("softened" if slack > st.slack_tol else "solved")
            self._plan_age = 0
        else:
            U, rung = self._fallback_plan()
            slack = float("nan")
            status = "fallback" if rung == "shifted_plan" else "failed"
        self._U_prev = U
        J_models = model_costs(self.H, f, c, U)
        m = self.design.model.m
        return ControllerStep(
            u0=U[:m].copy(), U=U.copy(), mu=mu.copy(), J=float(mu @ J_models),
            J_models=J_models, V=mu_res.value, gap=mu_res.gap,
            mu_iterations=mu_res.iterations, mu_converged=mu_res.converged, status=status,
            slack=slack, iterations=sol.iterations, rung=rung, qp_status=sol.status,
            solve_time=time.perf_counter() - t0, mu_time=t1 - t0, qp_time=t2 - t1,
        )

    # ------------------------------------------------------------------------------------
    def _solve_qp(self, x: np.ndarray, mu: np.ndarray, f: np.ndarray, c: np.ndarray,
                  mu_res: MuResult) -> QPSolution:
        """The QP (24)-(25) at mu° with only the limits that can bind (see the class doc);
        the solution is returned in the original (unscaled) variables (U, eps)."""
        st = self.design.settings
        cons = self.constraints
        self.last_qp = None
        U0 = mu_res.U
        val = cons.stacked(x, U0)  # U0 and the predicted states X0 of every model
        if cons.within(val):
            return QPSolution(np.concatenate([U0, np.zeros(self.ns)]), "unconstrained", 0, 0.0)
        lo, hi = cons.lower, cons.upper
        ulo, uhi = cons.u_lower, cons.u_upper
        free = cons.free(x)
        X0 = val[self.nu :].reshape(lo.shape)
        Hinv = mu_res.Hinv
        Hm = weighted(mu, self.H)
        # an upper bound Delta on Phi(U*) - J_mu(U0) from candidate plans U_f
        delta = np.inf
        cands = [np.clip(U0, ulo, uhi)]
        if self._U_prev is not None:
            cands.append(self._shifted_plan())
        for Uf in cands:
            dU = Uf - U0
            eps = cons.least_slacks(x, Uf, free)
            if not st.soft_constraints and eps.max(initial=0.0) > 0.0:
                continue
            pen = st.slack_penalty * eps.sum() + 0.5 * st.slack_quadratic * (eps @ eps)
            delta = min(delta, 0.5 * dU @ Hm @ dU + pen)
        r2 = 2.0 * delta * (1.0 + 1e-6) if np.isfinite(delta) else np.inf
        sigma = cost_scale(c)
        self._last_sigma = sigma
        tiny = 1e-9 * sigma
        # bounds of U0 that can bind
        half = np.sqrt(r2 * np.diag(Hinv)) if np.isfinite(r2) else np.full(self.nu, np.inf)
        keep_ulo = np.isfinite(ulo) & (ulo >= U0 - half - tiny)
        keep_uhi = np.isfinite(uhi) & (uhi <= U0 + half + tiny)
        # state rows that can bind: the box range test, then the ellipsoid test
        base = free + cons.row_centre
        with np.errstate(invalid="ignore"):
            cand_up = np.isfinite(hi) & (base + cons.row_radius >= hi - tiny)
            cand_dn = np.isfinite(lo) & (base - cons.row_radius <= lo + tiny)
        if np.isfinite(r2) and (cand_up.any() or cand_dn.any()):
            cand = cand_up | cand_dn
            a_idx, r_idx = np.nonzero(cand)
            Gc = self._Gam[a_idx, r_idx]  # (k, nu)
            w = np.sqrt(r2 * np.einsum("ij,jk,ik->i", Gc, Hinv, Gc))
            xc = X0[a_idx, r_idx]
            ok_up = cand_up[a_idx, r_idx] & (xc + w >= hi[a_idx, r_idx] - tiny)
            ok_dn = cand_dn[a_idx, r_idx] & (xc - w <= lo[a_idx, r_idx] + tiny)
            cand_up = np.zeros_like(cand_up)
            cand_dn = np.zeros_like(cand_dn)
            cand_up[a_idx[ok_up], r_idx[ok_up]] = True
            cand_dn[a_idx[ok_dn], r_idx[ok_dn]] = True
        qp, self._last_cols = self._reduced_qp(mu, f, free, Hm, sigma, keep_ulo, keep_uhi,
                                               cand_up, cand_dn)
        self.last_qp = qp
        return self._unscale(solve_qp(qp, self.qp_settings), sigma)

    def _reduced_qp(self, mu, f, free, Hm, sigma, keep_ulo, keep_uhi, up, dn
                    ) -> tuple[QPProblem, np.ndarray]:
        """The scaled QP in (U, eps)/sigma with the rows ``up``/``dn`` (N, Np*n) and the kept
        bounds of U0; one slack per (stage, component) used by a kept row (their columns are
        returned with the problem)."""
        st = self.design.settings
        cons = self.constraints
        nu = self.nu
        au, ru = np.nonzero(up)
        ad, rd = np.nonzero(dn)
        soft = st.soft_constraints
        cols = np.unique(np.concatenate([ru, rd])) if soft else np.zeros(0, dtype=int)
        ns = cols.size
        pos = np.searchsorted(cols, ru), np.searchsorted(cols, rd)
        ku, kd = au.size, ad.size
        G = np.zeros((ku + kd, nu + ns))
        G[:ku, :nu] = self._Gam[au, ru]
        G[ku:, :nu] = self._Gam[ad, rd]
        if soft:
            G[np.arange(ku), nu + pos[0]] = -1.0
            G[ku + np.arange(kd), nu + pos[1]] = 1.0
        h_l = np.full(ku + kd, -np.inf)
        h_u = np.full(ku + kd, np.inf)
        h_u[:ku] = (cons.upper[au, ru] - free[au, ru]) / sigma
        h_l[ku:] = (cons.lower[ad, rd] - free[ad, rd]) / sigma
        P = np.zeros((nu + ns, nu + ns))
        P[:nu, :nu] = Hm
        P[nu:, nu:] = st.slack_quadratic * np.eye(ns)
        cvec = np.concatenate([(mu @ f) / sigma, np.full(ns, st.slack_penalty / sigma)])
        x_l = np.concatenate([np.where(keep_ulo, cons.u_lower / sigma, -np.inf), np.zeros(ns)])
        x_u = np.concatenate([np.where(keep_uhi, cons.u_upper / sigma, np.inf),
                              np.full(ns, np.inf)])
        return QPProblem(P, cvec, G, h_l, h_u, x_l, x_u), cols

    def _unscale(self, sol: QPSolution, sigma: float) -> QPSolution:
        """(U, eps) in the original variables, eps on the trace's slack columns (those some
        finite row uses) from the columns the last reduced QP carried."""
        nu, cols, cons = self.nu, self._last_cols, self.constraints
        x = np.zeros(nu + self.ns)
        if sol.x.size == nu + cols.size:
            x[:nu] = sol.x[:nu] * sigma
            eps = np.zeros(cons.lower.shape[1])
            eps[cols] = sol.x[nu:] * sigma
            x[nu:] = eps[cons.used]
        else:
            x[:] = np.nan
        return QPSolution(x, sol.status, sol.iterations, sol.solve_time, sol.objective)

    def _retry(self) -> QPSolution:
        """Rung 1: the same reduced QP in a fresh solver, looser tolerances, more iterations."""
        st = self.design.settings
        qp = self.last_qp
        sigma = self._last_sigma
        sol = solve_qp(qp, QPSettings(1e-7, 1e-8, st.qp_retry_max_iter))
        return self._unscale(sol, sigma)

    def _shifted_plan(self) -> np.ndarray:
        """The previous plan shifted by one move (the last move repeated), clipped into U0."""
        m = self.design.model.m
        U = np.concatenate([self._U_prev[m:], self._U_prev[-m:]])
        return np.clip(U, self.constraints.u_lower, self.constraints.u_upper)

    def _fallback_plan(self) -> tuple[np.ndarray, str]:
        """Rung 2: the shifted previous plan, while it is younger than Np samples; rung 3: hold
        the last applied input (zero at the first sample), clipped into U0."""
        m = self.design.model.m
        Np = self.design.settings.Np
        if self._U_prev is not None and self._plan_age < Np:
            self._plan_age += 1
            return self._shifted_plan(), "shifted_plan"
        last = np.zeros(m) if self._U_prev is None else self._U_prev[:m]
        self._plan_age = Np  # a held input is no plan to shift later
        cons = self.constraints
        return np.clip(np.tile(last, Np), cons.u_lower, cons.u_upper), "hold"


def cost_scale(c: np.ndarray) -> float:
    """sigma = sqrt(max_a J_a(0)), clipped to [1e-6, 1e6] so that bounds and weights divided by
    it stay far from the solvers' infinity; 1 at the origin."""
    cmax = float(np.max(c)) if c.size else 0.0
    return float(np.clip(np.sqrt(cmax), 1e-6, 1e6)) if np.isfinite(cmax) and cmax > 0 else 1.0


def _usable(sol: QPSolution) -> bool:
    return sol.status in ("solved", "unconstrained") and bool(np.isfinite(sol.x).all())


class SubsetController:
    """An MPC designed on some of the models (e.g. one nominal model), reporting in the
    trace's N-model layout: mu is one-hot on the models it uses (weights over them), and the
    costs of the models it does not predict are NaN."""

    def __init__(self, inner: MinMaxMPC, models: list[int], N: int) -> None:
        self.inner = inner
        self.models = list(models)
        self.N = N

    @property
    def design(self) -> MPCDesign:
        return self.inner.design

    def reset(self) -> None:
        self.inner.reset()

    def step(self, x: np.ndarray) -> ControllerStep:
        s = self.inner.step(x)
        mu = np.zeros(self.N)
        mu[self.models] = s.mu
        J = np.full(self.N, np.nan)
        J[self.models] = s.J_models
        return replace(s, mu=mu, J_models=J)
