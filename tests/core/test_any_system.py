"""Any well-posed multi-model: every sample solved from |x| ~ 1e3 down to the origin (and states as
small as 1e-30), the screened QP equal to the full QP (independent solver), mu° within its cap
with its certificate."""

from __future__ import annotations

import itertools

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import short_paper, simulate

from mmctl.build import build
from mmctl.config import validate
from mmctl.core.battery import SystemSpec, battery, random_config
from mmctl.core.discretize import zoh
from mmctl.core.minmax import MuSolver, model_costs, project_simplex, simplex_qp
from mmctl.core.simulate import MemoryRecorder

GOOD = ("solved", "softened")


def soft_qp_reference(ctrl, x, mu):
    """The full soft-constrained QP (24)-(25) at mu, every state row and bound carried, in
    Clarabel (an independent interior-point solver): min 1/2 U'H U + f'U + rho 1'eps +
    q/2 eps'eps s.t. every model's box on every stage with its slack, U in U0."""
    st = ctrl.design.settings
    f, c, _ = ctrl.model_data(x)
    Hm = np.tensordot(mu, ctrl.H, axes=1)
    fm = mu @ f
    N = ctrl.H.shape[0]
    nu = ctrl.nu
    cons = ctrl.constraints
    lo, hi = cons.lower, cons.upper
    rows = lo.shape[1]
    free = cons.free(x)
    Gam = cons.Gam
    nv = nu + rows
    A, b = [], []
    for a in range(N):
        E = np.eye(rows)
        A += [np.hstack([Gam[a], -E]), np.hstack([-Gam[a], -E])]
        b += [hi[a] - free[a], free[a] - lo[a]]
    A += [np.hstack([np.eye(nu), np.zeros((nu, rows))]), np.hstack([-np.eye(nu), np.zeros((nu, rows))]),
          np.hstack([np.zeros((rows, nu)), -np.eye(rows)])]
    b += [cons.u_upper, -cons.u_lower, np.zeros(rows)]
    A, b = np.vstack(A), np.concatenate(b)
    keep = np.isfinite(b)
    # scale like the controller does, so that the reference is accurate near the origin
    sigma = max(np.sqrt(max(float(c.max()), 0.0)), 1e-300) if c.max() > 0 else 1.0
    P = np.zeros((nv, nv))
    P[:nu, :nu] = Hm
    P[nu:, nu:] = st.slack_quadratic * np.eye(rows)
    q = np.concatenate([fm / sigma, np.full(rows, st.slack_penalty / sigma)])
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-11
    s.max_iter = 400
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(A[keep]),
                                 b[keep] / sigma, [clarabel.NonnegativeConeT(int(keep.sum()))],
                                 s).solve()
    return np.array(sol.x)[:nu] * sigma, str(sol.status)


def soft_objective(ctrl, x, mu, U):
    """sum mu_a J_a(U) + the slack cost of the least slacks that make U feasible."""
    st = ctrl.design.settings
    f, c, _ = ctrl.model_data(x)
    eps = ctrl.constraints.least_slacks(x, U)
    return float(mu @ model_costs(ctrl.H, f, c, U) + st.slack_penalty * eps.sum()
                 + 0.5 * st.slack_quadratic * eps @ eps)


def controller_for(spec: SystemSpec):
    exp = build(validate(random_config(spec)))
    return exp, exp.controller()


SPECS = battery(0)


def brute_simplex_qp(K, b):
    """Every support, its equality-constrained minimiser, the best feasible one."""
    N = b.size
    best, val = None, np.inf
    for k in range(1, N + 1):
        for F in itertools.combinations(range(N), k):
            F = list(F)
            M = np.zeros((k + 1, k + 1))
            M[:k, :k] = K[np.ix_(F, F)]
            M[:k, k] = M[k, :k] = 1.0
            try:
                y = np.linalg.solve(M, np.concatenate([b[F], [1.0]]))[:k]
            except np.linalg.LinAlgError:
                continue
            if y.min() < -1e-12:
                continue
            v = np.zeros(N)
            v[F] = y
            o = 0.5 * v @ K @ v - b @ v
            if o < val:
                best, val = v, o
    return best, val


@pytest.mark.parametrize("spec", SPECS[::3], ids=lambda s: s.label)
@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-6, 1.0, 1e3])
def test_every_scale_of_the_state_is_solved(spec, scale):
    """The QP at x = 0, 1e-12, 1e-6, 1, 1e3 times a random direction: never a failed sample."""
    exp, ctrl = controller_for(spec)
    rng = np.random.default_rng(spec.seed)
    for _ in range(3):
        x = scale * rng.standard_normal(spec.n)
        ctrl.reset()
        s = ctrl.step(x)
        assert s.status in GOOD, (s.status, s.qp_status, s.rung)
        assert s.mu_converged
        assert np.all(s.U >= np.tile(exp.mpc.u0_lower, spec.Np) - 1e-9 * (1 + scale))
        assert np.all(s.U <= np.tile(exp.mpc.u0_upper, spec.Np) + 1e-9 * (1 + scale))
        if scale == 0.0:
            assert np.all(s.U == 0.0) and s.V == 0.0


@pytest.mark.parametrize("spec", [s for s in SPECS if s.binding][::2], ids=lambda s: s.label)
def test_screened_qp_equals_the_full_qp(spec):
    """Leaving out the rows and bounds that cannot bind changes nothing: the first move equals
    that of the full soft QP, every row carried, solved by Clarabel, at states along a random
    closed loop (constraints binding at the first samples)."""
    exp, ctrl = controller_for(spec)
    rng = np.random.default_rng(spec.seed + 1)
    x = exp.config.x0.copy()
    for _ in range(12):  # a start far enough out for some limit to bind
        if ctrl.step(x).qp_status != "unconstrained":
            break
        x = 1.6 * x
    ctrl.reset()
    compared = 0
    for k in range(8):
        s = ctrl.step(x)
        assert s.status in GOOD
        U_ref, status = soft_qp_reference(ctrl, x, s.mu)
        assert status == "Solved"
        scale = 1.0 + np.abs(U_ref).max()
        m = spec.m
        # the plan is optimal for the full problem: its objective is not above the reference's
        # (an interior point's U is accurate only to about the square root of its tolerance
        # where the objective is flat, so moves are compared loosely, the objective tightly)
        ours, ref = soft_objective(ctrl, x, s.mu, s.U), soft_objective(ctrl, x, s.mu, U_ref)
        assert ours <= ref + 1e-8 * (abs(ref) + soft_objective(ctrl, x, s.mu, 0 * U_ref))
        assert np.allclose(s.u0, U_ref[:m], atol=1e-4 * scale, rtol=0), (k, s.qp_status)
        compared += s.qp_status != "unconstrained"
        # the next state: a sample of the nominal model (the controller sees whatever x)
        Ad, Bd = zoh(exp.model.A[0], exp.model.B, exp.mpc.Ts)
        x = Ad @ x + Bd @ s.u0 + 0.01 * rng.standard_normal(spec.n)
    assert compared >= 1  # some QP was really solved (not only unconstrained minimisers)


@pytest.mark.parametrize("spec", [s for s in SPECS if not s.ism], ids=lambda s: s.label)
def test_battery_without_ism_runs_to_the_origin(spec):
    """No ISM, no disturbance: the closed loop of the plant's samples (exact ZOH of the
    model, which is what the simulator integrates) runs from x0 to |x| <= 1e-8 with every
    sample solved or softened and mu° certified within its cap at every sample."""
    exp, ctrl = controller_for(spec)
    Ad, Bd = zoh(exp.model.A[0], exp.model.B, exp.mpc.Ts)
    x = exp.config.x0.copy()
    for _ in range(3000):
        s = ctrl.step(x)
        assert s.status in GOOD, (np.linalg.norm(x), s.status, s.qp_status)
        assert s.mu_converged and s.mu_iterations <= exp.mpc.mu_max_iter
        assert s.mu.min() >= 0 and abs(s.mu.sum() - 1.0) <= 1e-12
        x = Ad @ x + Bd @ s.u0
        if np.linalg.norm(x) <= 1e-8:
            break
    else:
        pytest.fail(f"|x| = {np.linalg.norm(x):.2e} after 3000 samples")
    for _ in range(5):  # and at the origin's rounding floor
        s = ctrl.step(x)
        assert s.status in GOOD
        x = Ad @ x + Bd @ s.u0


@pytest.mark.parametrize("spec", [s for s in SPECS if s.ism][::2], ids=lambda s: s.label)
def test_battery_with_ism_reaches_the_chattering_floor(spec):
    """With the ISM and a matched disturbance, the sampled-data loop (simulator, fine steps)
    keeps every sample solved or softened, mu° certified, and |s| within 2 beta_max tau."""
    d = random_config(spec, duration_samples=60)
    exp = build(validate(d))
    rec = MemoryRecorder()
    res = exp.run(rec)
    assert res.status == "complete"
    assert res.status_counts["fallback"] == res.status_counts["failed"] == 0
    assert all(s.mu_converged for _, _, s in rec.samples)
    assert res.max_abs_s <= 2 * exp.ism.beta_max * exp.sim.step * (1 + 1e-9)
    x0 = np.linalg.norm(exp.config.x0)
    assert np.linalg.norm(res.x_final) < 0.05 * x0


@pytest.mark.slow
@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.label)
def test_whole_battery_closed_loop(spec):
    """Slow: every system of the battery through the real simulator, 120 samples."""
    exp = build(validate(random_config(spec, duration_samples=120)))
    rec = MemoryRecorder()
    res = exp.run(rec)
    assert res.status_counts["fallback"] == res.status_counts["failed"] == 0
    assert all(s.mu_converged for _, _, s in rec.samples)


@pytest.mark.parametrize("seed", range(30))
def test_simplex_qp_against_enumeration(seed):
    rng = np.random.default_rng(seed)
    N = int(rng.integers(1, 7))
    r = int(rng.integers(1, N + 1))
    W = rng.standard_normal((r, N))
    K = W.T @ W + (1e-3 if seed % 2 else 0.0) * np.eye(N)  # singular K too
    b = rng.standard_normal(N) * 3
    _, val = brute_simplex_qp(K + 1e-12 * np.eye(N), b)
    for start in (None, project_simplex(rng.random(N)), np.eye(N)[rng.integers(N)]):
        v = simplex_qp(K, b, start=start)
        assert v.min() >= 0 and abs(v.sum() - 1) <= 1e-12
        assert 0.5 * v @ K @ v - b @ v <= val + 1e-9 * (1 + abs(val))


@pytest.mark.parametrize("seed", range(6))
def test_mu_certificate_on_random_states_and_warm_starts(seed):
    """From any warm start the gap certificate holds at the end, within the cap, and the
    value equals the max over a fine sample of the simplex (concavity: nothing above it)."""
    spec = SPECS[4 * seed + 1]
    _, ctrl = controller_for(spec)
    rng = np.random.default_rng(seed)
    solver = MuSolver(ctrl.H, tol_rel=1e-10, max_iter=50)
    N = ctrl.H.shape[0]
    for _ in range(10):
        x = rng.standard_normal(spec.n) * 10.0 ** rng.uniform(-10, 3)
        f, c, _ = ctrl.model_data(x)
        mu0 = project_simplex(rng.random(N)) if rng.random() < 0.5 else np.eye(N)[rng.integers(N)]
        r = solver.solve(f, c, mu0)
        assert r.converged and r.iterations <= 50
        assert r.gap <= 1e-10 * abs(r.value) + 1e3 * np.finfo(float).eps * c.max() + 1e-14 * c.max()
        for _ in range(20):
            mu = project_simplex(rng.random(N))
            Hm = np.tensordot(mu, ctrl.H, axes=1)
            U = -np.linalg.solve(Hm, mu @ f)
            assert mu @ model_costs(ctrl.H, f, c, U) <= r.value + r.gap + 1e-12 * c.max()


@pytest.mark.parametrize("spec", [s for s in SPECS if s.ism][::2], ids=lambda s: s.label)
def test_exact_minmax_solves_every_scale(spec):
    """ism_minmax_exact at x = 0, 1e-12, 1e-6, 1, 1e3: never failed (near the origin the
    unconstrained min-max plan U(mu°) meets every limit and is the exact optimum)."""
    d = random_config(spec)
    d["controller"]["kind"] = "ism_minmax_exact"
    exp = build(validate(d))
    ctrl = exp.controller()
    rng = np.random.default_rng(spec.seed)
    for scale in (0.0, 1e-12, 1e-6, 1.0, 1e3):
        ctrl.reset()
        s = ctrl.step(scale * rng.standard_normal(spec.n))
        assert s.status in GOOD, (scale, s.status, s.qp_status)


@pytest.mark.parametrize("spec", [s for s in SPECS if s.binding][:4], ids=lambda s: s.label)
def test_soft_constraints_object_is_consistent(spec):
    """The public constraint data: G's rows reproduce the predicted states, full_rows their
    limits, least_slacks the smallest slacks that make a plan feasible."""
    _, ctrl = controller_for(spec)
    cons = ctrl.constraints
    rng = np.random.default_rng(spec.seed)
    x = rng.standard_normal(spec.n)
    U = rng.uniform(cons.u_lower, cons.u_upper)
    X = cons.predict(x, U)
    up = np.isfinite(cons.upper)
    hu, hl = cons.full_rows(x)
    eps = cons.least_slacks(x, U)
    v = np.concatenate([U, eps[cons.used]])
    rows = cons.G @ v
    assert np.all(rows[: cons.n_up] <= hu + 1e-9) and np.all(rows[cons.n_up :] >= hl - 1e-9)
    assert np.allclose(cons.G[: cons.n_up, : ctrl.nu] @ U - hu, X[up] - cons.upper[up])
    tight = eps > 0  # each positive slack is needed: some row is violated by exactly it
    viol = np.fmax(X - cons.upper, cons.lower - X).max(axis=0)
    assert np.allclose(eps[tight], viol[tight])
    assert cons.feasible(x, U) == (not tight.any())
    _, _, w0 = ctrl.model_data(x)
    assert all(np.allclose(a, b) for a, b in zip(ctrl.state_rows(w0, 1.0), (hu, hl), strict=True))


@pytest.mark.parametrize("scale", [1e-12, 1e-30])
def test_tiny_states_are_solved_cleanly(paper_raw, scale):
    """The QP is rescaled by the cost scale, with a floor: no solver trouble near the origin."""
    d = short_paper(paper_raw, 150.0, 0.05)
    d["x0"] = [scale] * 4
    d.pop("disturbance")
    d["ism"]["enabled"] = False
    _, rec, res = simulate(d)
    assert res.status_counts["solved"] == len(rec.samples)
