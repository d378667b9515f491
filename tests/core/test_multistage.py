"""Scenario MPC (multistage, ism_multistage): the QP and the epigraph problem against
independent solvers, its limits (N = 1, every move shared), soft against hard, mu."""


from __future__ import annotations

import copy

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import short_paper

from mmctl.build import build
from mmctl.config import validate
from mmctl.core.battery import battery, random_config
from mmctl.core.controller import MinMaxMPC, design
from mmctl.core.exact import ExactMinMaxMPC
from mmctl.core.models import MultiModel
from mmctl.core.multistage import MultistageMPC
from mmctl.core.simulate import MemoryRecorder


def reference(ctrl: MultistageMPC, x: np.ndarray, tol: float = 1e-10) -> dict:
    """The whole scenario problem of ``ctrl`` at x, written out independently of mmctl's QP
    builder (every finite state row, one slack per scenario and row, U0, no screening) and
    solved with Clarabel: a QP for ``mean``, an SOCP (rotated cones J_a <= t) for ``max``."""
    st = ctrl.design.settings
    cons = ctrl.constraints
    N, R = cons.lower.shape
    nv, nu = ctrl.nv, ctrl.nu
    H, f, c = ctrl.H, ctrl._Fx @ x, 0.5 * ((ctrl._Yx @ x) @ x)
    S = np.zeros((N, nu, nv))  # V_a = S_a v
    for a in range(N):
        S[a, np.arange(nu), ctrl._idx[a]] = 1.0
    worst = ctrl.scenario_cost == "max"
    ne = N * R
    ny = nv + ne + (1 if worst else 0)
    P = np.zeros((ny, ny))
    q = np.zeros(ny)
    q[nv : nv + ne] = st.slack_penalty
    P[nv : nv + ne, nv : nv + ne] = st.slack_quadratic * np.eye(ne)
    const = 0.0
    if worst:
        q[-1] = 1.0
    else:
        for a in range(N):
            P[:nv, :nv] += S[a].T @ H[a] @ S[a] / N
            q[:nv] += S[a].T @ f[a] / N
        const = float(c.mean())
    rows, b = [], []
    free = cons.free(x)
    for a in range(N):
        G = cons.Gam[a] @ S[a]
        for r in range(R):
            e = np.zeros(ny)
            e[nv + a * R + r] = 1.0
            if np.isfinite(cons.upper[a, r]):
                rows.append(np.concatenate([G[r], np.zeros(ny - nv)]) - e)
                b.append(cons.upper[a, r] - free[a, r])
            if np.isfinite(cons.lower[a, r]):
                rows.append(-np.concatenate([G[r], np.zeros(ny - nv)]) - e)
                b.append(free[a, r] - cons.lower[a, r])
    eye = np.eye(ny)
    for i in range(nv):
        if np.isfinite(ctrl._v_upper[i]):
            rows.append(eye[i])
            b.append(ctrl._v_upper[i])
        if np.isfinite(ctrl._v_lower[i]):
            rows.append(-eye[i])
            b.append(-ctrl._v_lower[i])
    for j in range(ne):
        rows.append(-eye[nv + j])
        b.append(0.0)
        if not st.soft_constraints:
            rows.append(eye[nv + j])
            b.append(0.0)
    cones = [clarabel.NonnegativeConeT(len(rows))]
    if worst:
        for a in range(N):
            L = np.linalg.cholesky(H[a])
            top = np.zeros(ny)
            top[:nv] = S[a].T @ f[a]
            top[-1] = -1.0
            mid = np.zeros((nu, ny))
            mid[:, :nv] = -np.sqrt(2.0) * L.T @ S[a]
            rows += [top, *mid, top]
            b += [1.0 - c[a], *np.zeros(nu), -1.0 - c[a]]
            cones.append(clarabel.SecondOrderConeT(nu + 2))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    settings.max_iter = 500
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P) + np.triu(P, 1).T), q,
                                 sp.csc_matrix(np.array(rows)), np.array(b), cones,
                                 settings).solve()
    assert str(sol.status) in ("Solved", "AlmostSolved"), sol.status
    y = np.array(sol.x)
    return {"v": y[:nv], "eps": y[nv : nv + ne].reshape(N, R), "F": float(sol.obj_val) + const,
            "u0": y[: ctrl.design.model.m]}


def objective(ctrl: MultistageMPC, x: np.ndarray, v: np.ndarray, eps: np.ndarray) -> float:
    """The scenario problem's objective at plan v and slacks eps (N, R)."""
    st = ctrl.design.settings
    J = ctrl.scenario_costs(ctrl.plans(v), ctrl._Fx @ x, 0.5 * ((ctrl._Yx @ x) @ x))
    head = J.max() if ctrl.scenario_cost == "max" else J.mean()
    return float(head + st.slack_penalty * eps.sum() + 0.5 * st.slack_quadratic * (eps**2).sum())


def from_config(raw: dict, kind: str, cost: str, **mpc) -> MultistageMPC:
    d = copy.deepcopy(raw)
    d["controller"] = {"kind": kind, "scenario_cost": cost}
    d["mpc"].update(mpc)
    return build(validate(d)).controller()


BINDING = [s for s in battery(0) if s.binding][:8]


def _binding_design(seed: int, n=4, m=2, N=3, Np=5, box=0.45, ubox=0.8, **kw):
    from conftest import mpc_settings as settings

    from mmctl.core.battery import random_multimodel

    rng = np.random.default_rng(seed)
    A, B = random_multimodel(rng, n, m, N)
    st = settings(n, m, N, Np=Np, x_lower=np.full((N, n), -box), x_upper=np.full((N, n), box),
                  u0_lower=np.full(m, -ubox), u0_upper=np.full(m, ubox), **kw)
    return design(MultiModel(A, B), st), rng


def _states(rng, n: int, k: int = 8) -> list[np.ndarray]:
    """States inside the box +-0.45 of :func:`_binding_design`, from which it binds."""
    return [rng.uniform(0.2, 0.44) * np.sign(rng.standard_normal(n)) for _ in range(k)]


@pytest.mark.parametrize("cost", ["mean", "max"])
@pytest.mark.parametrize("spec", BINDING, ids=lambda s: s.label)
def test_the_scenario_problem_matches_clarabel_on_the_battery(spec, cost):
    """mmctl's screened QP (mean) or SQP (max) reaches the optimum of the whole problem, solved
    independently, at x0 (constraints binding by construction) and at random states."""
    raw = random_config(spec)
    kind = "ism_multistage" if spec.ism else "multistage"
    ctrl = from_config(raw, kind, cost)
    rng = np.random.default_rng(spec.seed)
    x0 = np.array(raw["x0"])
    states = [x0, 2.0 * x0, 4.0 * x0, *(2.0 * rng.standard_normal((2, x0.size)))]
    constrained = 0
    for x in states:
        ctrl.reset()
        s = ctrl.step(x)
        assert s.status in ("solved", "softened"), s
        ref = reference(ctrl, x)
        v = np.concatenate([ctrl.last_plans[0], *(P[ctrl._ks :] for P in ctrl.last_plans[1:])])
        F = objective(ctrl, x, v, ctrl.last_slacks)
        scale = max(abs(ref["F"]), 1e-12)
        assert F >= ref["F"] - 1e-7 * scale - 1e-12  # Clarabel's optimum (to its tolerance)
        assert F <= ref["F"] + 1e-7 * scale + 1e-12, (F, ref["F"])
        # the first move is unique (strictly convex in u0 for both objectives)
        assert np.linalg.norm(s.u0 - ref["u0"]) <= 1e-4 * max(1.0, np.linalg.norm(ref["u0"]))
        constrained += s.qp_status != "unconstrained"
    assert constrained >= 1


@pytest.mark.parametrize("seed", range(6))
def test_max_with_a_one_move_horizon_is_the_exact_minmax(seed):
    """Np = 1: the one move is shared by every scenario (no tails), and max is
    min_U max_a J_a(U), the ism_minmax_exact problem (Clarabel SOCP) - the same optimum where
    it is feasible."""
    d, rng = _binding_design(seed, Np=1)
    ours = MultistageMPC(d, "max")
    exact = ExactMinMaxMPC(d)
    checked = 0
    for x in _states(rng, d.model.n):
        ours.reset()
        exact.reset()
        so, se = ours.step(x), exact.step(x)
        if se.status != "solved" or so.status != "solved":
            continue  # softened: the slacks differ (shared by the models there, per scenario here)
        assert np.allclose(ours.last_plans, so.U, rtol=0, atol=1e-14)  # one plan for all
        Jo, Je = so.J_models.max(), se.J_models.max()
        assert abs(Jo - Je) <= 1e-7 * Je
        assert np.linalg.norm(so.u0 - se.u0) <= 1e-4
        assert so.mu.min() >= 0 and abs(so.mu.sum() - 1) < 1e-12
        checked += so.qp_status != "unconstrained"
    assert checked >= 1


def test_ism_multistage_with_a_one_move_horizon_is_ism_minmax_exact(paper_raw):
    """The same on the paper's sliding-mode design with Np = 1 (ism_multistage against
    ism_minmax_exact, both built from the config), at the paper's x0 and at states where U0
    and the state boxes bind."""
    ours = from_config(paper_raw, "ism_multistage", "max", Np=1)
    raw = copy.deepcopy(paper_raw)
    raw["controller"] = {"kind": "ism_minmax_exact"}
    raw["mpc"]["Np"] = 1
    exact = build(validate(raw)).controller()
    assert isinstance(exact, ExactMinMaxMPC)
    x0 = np.array(paper_raw["x0"])
    checked = 0
    for x in (x0, 0.6 * x0, -0.5 * x0, np.array([0.01, -0.012, 0.015, 0.0])):
        ours.reset()
        exact.reset()
        so, se = ours.step(x), exact.step(x)
        assert so.status == se.status
        if so.status == "solved":
            assert abs(so.J_models.max() - se.J_models.max()) <= 1e-7 * se.J_models.max()
            assert np.linalg.norm(so.u0 - se.u0) <= 1e-4
            checked += so.qp_status != "unconstrained"
    assert checked >= 1  # compared where a limit binds, not only unconstrained


@pytest.mark.parametrize("cost", ["mean", "max"])
def test_mean_and_max_with_one_model_are_the_nominal_mpc(paper_raw, cost):
    """N = 1: one scenario, its own plan; mean and max are the nominal MPC's QP."""
    cfg = validate(copy.deepcopy(paper_raw))
    st = build(cfg).mpc
    from dataclasses import replace

    k = 2  # model 3: x0 lies outside its box (softened), and its boxes bind
    one = replace(st, Q=st.Q[k : k + 1], R=st.R[k : k + 1], x_lower=st.x_lower[k : k + 1],
                  x_upper=st.x_upper[k : k + 1])
    d = design(MultiModel(cfg.A[k : k + 1], cfg.B), one)
    ours, nominal = MultistageMPC(d, cost), MinMaxMPC(d)
    x0 = np.array(cfg.x0)
    seen = set()
    for x in (x0, 0.5 * x0, -0.7 * x0, 0.05 * x0):
        so, sn = ours.step(x), nominal.step(x)
        assert so.status == sn.status
        seen.add(so.qp_status)
        assert np.linalg.norm(so.u0 - sn.u0) <= 1e-8 * max(1.0, np.linalg.norm(sn.u0))
        assert np.allclose(so.U, sn.U, rtol=0, atol=1e-7)
        assert so.mu.tolist() == [1.0]
    assert {"solved", "unconstrained"} <= seen


@pytest.mark.parametrize("cost", ["mean", "max"])
@pytest.mark.parametrize("seed", range(4))
def test_soft_constraints_equal_hard_ones_when_feasible(seed, cost):
    d_soft, rng = _binding_design(seed)
    from dataclasses import replace

    d_hard = design(d_soft.model, replace(d_soft.settings, soft_constraints=False))
    soft, hard = MultistageMPC(d_soft, cost), MultistageMPC(d_hard, cost)
    checked = 0
    for x in _states(rng, d_soft.model.n):
        soft.reset()
        hard.reset()
        ss, sh = soft.step(x), hard.step(x)
        if ss.status != "solved":
            continue  # infeasible with hard constraints: nothing to compare
        assert sh.status == "solved"
        assert np.linalg.norm(ss.u0 - sh.u0) <= 1e-6 * max(1.0, np.linalg.norm(sh.u0))
        assert abs(ss.J - sh.J) <= 1e-7 * max(sh.J, 1e-12)
        checked += ss.qp_status != "unconstrained"
    assert checked >= 1


@pytest.mark.parametrize("kind", ["multistage", "ism_multistage"])
@pytest.mark.parametrize("cost", ["mean", "max"])
def test_mu_stays_on_the_simplex_along_the_paper_run(paper_raw, kind, cost):
    raw = short_paper(paper_raw, 150.0, 0.01)
    raw["controller"] = {"kind": kind, "scenario_cost": cost}
    rec = MemoryRecorder()
    res = build(validate(raw)).run(rec)
    assert res.status == "complete"
    for _, _, s in rec.samples:
        assert s.mu.min() >= 0.0 and abs(s.mu.sum() - 1.0) <= 1e-12
        if cost == "mean":
            assert np.array_equal(s.mu, np.full(4, 0.25))
            assert s.J == pytest.approx(s.J_models.mean(), rel=1e-12)
        else:  # the weight sits on the worst scenarios
            assert s.J == s.J_models.max()
            top = s.J_models.max()
            assert np.all(s.J_models[s.mu > 1e-3] >= top * (1 - 1e-6))
        assert np.array_equal(s.U[:2], s.u0)  # the shared first move


@pytest.mark.parametrize("cost", ["mean", "max"])
def test_the_fallback_ladder_of_the_scenario_mpc(paper_raw, monkeypatch, cost):
    """A failed piqp solve: retried (rung retry, status fallback); if the retry fails too, the
    shifted previous plan while it is younger than Np samples, then the held input (failed)."""
    import mmctl.core.multistage as ms
    from mmctl.core.qp import QPSolution

    ctrl = from_config(paper_raw, "ism_multistage", cost)
    x0 = np.array(paper_raw["x0"])  # U0 binds at x0 (the QP path)
    first = ctrl.step(x0)
    assert first.status == "softened" and first.rung == ""
    real = ms.solve_qp
    calls = []

    def fail_first(qp, settings, sparse=False):
        calls.append(settings.eps_abs)
        if settings.eps_abs < 1e-8:  # the first solve; the retry has looser tolerances
            return QPSolution(np.full(qp.c.size, np.nan), "numerics", 7, 0.0)
        return real(qp, settings, sparse)

    monkeypatch.setattr(ms, "solve_qp", fail_first)
    s = ctrl.step(x0)
    assert s.status == "retried" and s.rung == "retry" and calls
    assert np.allclose(s.u0, first.u0, atol=1e-6)

    def fail(qp, settings, sparse=False):
        return QPSolution(np.full(qp.c.size, np.nan), "numerics", 7, 0.0)

    monkeypatch.setattr(ms, "solve_qp", fail)
    Np = ctrl.design.settings.Np
    prev = s.U
    for k in range(Np):
        s = ctrl.step(x0)
        assert s.status == "fallback" and s.rung == "shifted_plan", k
        m = ctrl.design.model.m
        assert np.array_equal(s.u0, np.clip(prev[m : 2 * m], ctrl.constraints.u_lower[:m],
                                            ctrl.constraints.u_upper[:m]))
        prev = s.U
    s = ctrl.step(x0)
    assert s.status == "failed" and s.rung == "hold" and np.isnan(s.slack)
    assert s.mu.min() >= 0 and abs(s.mu.sum() - 1) < 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_own_tails_never_raise_the_worst_case_above_the_minmax(seed):
    """Where the max sits: the paper's min-max takes one plan for every model (min_U max_a
    J_a(U)); the scenario MPC lets each scenario its own tail, so its worst-case value is at
    most the min-max value (each scenario's tail may copy the shared plan), and the mean is at
    most the max."""
    d, rng = _binding_design(seed)
    ms_max, ms_mean, exact = MultistageMPC(d, "max"), MultistageMPC(d, "mean"), ExactMinMaxMPC(d)
    for x in _states(rng, d.model.n, 5):
        for c in (ms_max, ms_mean, exact):
            c.reset()
        a, b, e = ms_max.step(x), ms_mean.step(x), exact.step(x)
        if "softened" in (a.status, b.status, e.status):
            continue
        assert a.J <= e.J_models.max() * (1 + 1e-7)
        assert b.J <= a.J * (1 + 1e-7)  # the mean of the mean-optimal plans <= max-optimal max


def test_a_scenario_problem_too_large_is_a_config_error_naming_mpc_np(paper_raw):
    from mmctl.config import MAX_SCENARIO_VARIABLES
    from mmctl.errors import ConfigError

    raw = copy.deepcopy(paper_raw)
    raw["controller"] = {"kind": "multistage"}
    raw["mpc"]["Np"] = 200  # 2 + 4 * 2 * 199 moves
    assert 2 + 8 * 199 <= MAX_SCENARIO_VARIABLES  # this one is allowed
    validate(raw)
    raw["plant"]["operating_points"] = raw["plant"]["operating_points"] * 4  # N = 16
    raw["mpc"]["x_bounds"] = raw["mpc"]["x_bounds"] * 4
    raw["mpc"]["u0_bounds"] = raw["mpc"]["u0_bounds"] * 4
    raw["mpc"]["Np"] = 120
    with pytest.raises(ConfigError, match=r"mpc\.Np"):
        validate(raw)
    raw["controller"] = {"kind": "ism_minmax"}  # the min-max QP has m Np moves: fine
    validate(raw)
