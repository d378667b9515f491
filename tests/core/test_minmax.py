"""Reduced vs full extended system; mu° against an independent epigraph solution (Clarabel)."""


from __future__ import annotations

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import mpc_settings, random_multimodel

from mmctl.core.controller import MinMaxMPC, design
from mmctl.core.discretize import zoh
from mmctl.core.minmax import model_costs, project_simplex, solve_mu
from mmctl.core.models import MultiModel
from mmctl.core.riccati import riccati_recursion


def random_controller(rng, n, m, N, **kw):
    """The paper's controller (unconstrained unless ``kw`` says otherwise) on a random multi-model."""
    A, B = random_multimodel(rng, n, m, N)
    return MinMaxMPC(design(MultiModel(A, B), mpc_settings(n, m, N, **kw)))


def epigraph(H, f, c):
    """min t s.t. 1/2 U^T H_a U + f_a^T U + c_a <= t for all a, as an SOCP in Clarabel."""
    N, nu, _ = H.shape
    nv = nu + 1
    rows, b, cones = [], [], []
    for a in range(N):
        L = np.linalg.cholesky(H[a])
        top = np.concatenate([f[a], [-1.0]])
        mid = np.hstack([-np.sqrt(2.0) * L.T, np.zeros((nu, 1))])
        rows += [top[None], mid, top[None]]
        b += [[1.0 - c[a]], np.zeros(nu), [-1.0 - c[a]]]
        cones.append(clarabel.SecondOrderConeT(nu + 2))
    A = sp.csc_matrix(np.vstack(rows))
    q = np.zeros(nv)
    q[-1] = 1.0
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-12
    sol = clarabel.DefaultSolver(sp.csc_matrix((nv, nv)), q, A, np.concatenate(b), cones, st).solve()
    x = np.array(sol.x)
    return _polish(H, f, c, x[:nu], x[-1])


def _polish(H, f, c, U, t, iters=8):
    """Newton on the KKT system of the epigraph problem, from Clarabel's point.

    An interior-point solution is accurate to ~1e-12 in t but only to ~sqrt(1e-12) in U (the
    worst-case cost is flat to second order at its minimiser), so the independent reference
    is refined on its own optimality conditions: sum_A mu_a grad J_a(U) = 0, J_a(U) = t on the
    active set A (models within 1e-7 of t), sum mu = 1.
    """
    J = model_costs(H, f, c, U)
    act = np.nonzero(J >= t - 1e-7 * max(1.0, abs(t)))[0]
    G = (np.einsum("aij,j->ai", H[act], U) + f[act]).T
    k = act.size
    # initial multipliers: least squares on stationarity with sum mu = 1
    M = np.vstack([G, np.ones((1, k))])
    mu = np.linalg.lstsq(M, np.concatenate([np.zeros(G.shape[0]), [1.0]]), rcond=None)[0]
    nu = U.size
    for _ in range(iters):
        G = (np.einsum("aij,j->ai", H[act], U) + f[act]).T
        Hm = np.tensordot(mu, H[act], axes=1)
        r = np.concatenate([G @ mu, model_costs(H[act], f[act], c[act], U) - t, [mu.sum() - 1]])
        K = np.zeros((nu + 1 + k, nu + 1 + k))
        K[:nu, :nu] = Hm
        K[:nu, nu + 1 :] = G
        K[nu : nu + k, :nu] = G.T
        K[nu : nu + k, nu] = -1.0
        K[-1, nu + 1 :] = 1.0
        d = np.linalg.lstsq(K, -r, rcond=None)[0]
        U, t, mu = U + d[:nu], t + d[nu], mu + d[nu + 1 :]
    return U, t


@pytest.mark.parametrize("seed", range(8))
def test_first_move_equals_epigraph_solution(seed):
    rng = np.random.default_rng(seed)
    n, m, N = int(rng.integers(3, 6)), int(rng.integers(1, 3)), int(rng.integers(2, 6))
    ctrl = random_controller(rng, n, m, N)
    x = rng.standard_normal(n)
    step = ctrl.step(x)
    assert step.status == "solved"
    f, c, _ = ctrl.model_data(x)
    U_epi, t_epi = epigraph(ctrl.H, f, c)
    assert np.allclose(step.u0, U_epi[:m], atol=1e-6, rtol=0)
    assert step.V == pytest.approx(t_epi, rel=1e-7)
    # mu on the simplex, certificate met, weight only on models of maximal cost
    assert step.mu.min() >= 0 and step.mu.sum() == pytest.approx(1.0, abs=1e-12)
    assert step.mu_converged and step.gap <= 1e-9 * abs(step.V) + 1e-13
    Jmax = step.J_models.max()
    assert np.all(step.J_models[step.mu > 0] >= Jmax - 1e-7 * abs(Jmax))
    # with no active constraint, the QP reproduces the unconstrained minimiser
    assert step.J == pytest.approx(step.V, rel=1e-7)


def test_mu_weights_only_maximal_models_when_one_dominates(rng):
    n, m, N = 3, 1, 3
    A, B = random_multimodel(rng, n, m, N)
    A[1] = A[1] + 0.15 * np.eye(n)  # model 2 slower: its cost dominates
    ctrl = MinMaxMPC(design(MultiModel(A, B), mpc_settings(n, m, N)))
    step = ctrl.step(np.ones(n))
    active = np.nonzero(step.mu > 0)[0]
    assert np.allclose(step.J_models[active], step.J_models.max(), rtol=1e-8)
    assert np.all(step.mu[step.J_models < step.J_models.max() * (1 - 1e-6)] == 0)


def test_mu_gap_certificate_bounds_suboptimality(rng):
    """gap(mu) >= max V - V(mu) at every mu (checked against the converged optimum)."""
    n, m, N = 4, 2, 4
    ctrl = random_controller(rng, n, m, N)
    f, c, _ = ctrl.model_data(rng.standard_normal(n))
    best = solve_mu(ctrl.H, f, c)
    for _ in range(20):
        mu = project_simplex(rng.random(N))
        Hm = np.tensordot(mu, ctrl.H, axes=1)
        U = -np.linalg.solve(Hm, mu @ f)
        g = model_costs(ctrl.H, f, c, U)
        V = mu @ g
        assert V <= best.value + 1e-12
        assert g.max() - V >= best.value - V - 1e-12


def test_warm_start_keeps_solution(rng):
    n, m, N = 4, 2, 3
    ctrl = random_controller(rng, n, m, N)
    f, c, _ = ctrl.model_data(rng.standard_normal(n))
    cold = solve_mu(ctrl.H, f, c)
    warm = solve_mu(ctrl.H, f, c, mu0=cold.mu)
    assert warm.iterations == 0 and np.allclose(warm.U, cold.U)


@pytest.mark.parametrize("disc", ["exact", "paper"])
def test_reduced_and_full_give_same_predictions_costs_and_first_move(rng, disc):
    n, m, N = 4, 2, 3
    A, B = random_multimodel(rng, n, m, N)
    lo = np.full((N, n), -0.3)
    hi = np.full((N, n), 0.3)
    kw = dict(cost_discretization=disc, x_lower=lo, x_upper=hi,
              u0_lower=np.full(m, -0.5), u0_upper=np.full(m, 0.5))
    red = MinMaxMPC(design(MultiModel(A, B), mpc_settings(n, m, N, formulation="reduced", **kw)))
    full = MinMaxMPC(design(MultiModel(A, B), mpc_settings(n, m, N, formulation="full", **kw)))
    assert red.design.ext.ne == (n - m) * N + m and full.design.ext.ne == n * N
    x = rng.standard_normal(n) * 0.2
    U = rng.standard_normal(m * 6)
    assert np.allclose(red.predict(x, U), full.predict(x, U), atol=1e-12)
    fr, cr, _ = red.model_data(x)
    ff, cf, _ = full.model_data(x)
    assert np.allclose(model_costs(red.H, fr, cr, U), model_costs(full.H, ff, cf, U), rtol=1e-10)
    sr, sf = red.step(x), full.step(x)
    assert np.allclose(sr.u0, sf.u0, atol=1e-7)
    assert np.allclose(sr.mu, sf.mu, atol=1e-6)


def test_stacked_discretisation_and_riccati_agree_between_forms(rng):
    """(23) on the stack equals per-model blocks; (28) on both stacks gives the same V(mu)."""
    n, m, N, Np = 4, 2, 3, 5
    A, B = random_multimodel(rng, n, m, N)
    designs = {f: design(MultiModel(A, B), mpc_settings(n, m, N, formulation=f, Np=Np))
               for f in ("reduced", "full")}
    x = rng.standard_normal(n)
    mu = project_simplex(rng.random(N))
    values = {}
    for form, d in designs.items():
        ext = d.ext
        Ad, Bd = zoh(ext.Ae, ext.Be, d.settings.Ts)
        for a in range(N):
            assert np.allclose(ext.E[a] @ Ad, d.Ad[a] @ ext.E[a], atol=1e-12)
        Qd = ext.stack(d.Qd, mu)
        Md = ext.stack_cross(d.Md, mu)
        Rd = np.tensordot(mu, d.Rd, axes=1)
        Pm = ext.stack(d.Pw, mu)
        Pi = riccati_recursion(Ad, Bd, Qd, Md, Rd, Pm, Np)
        z = ext.from_state(x)
        values[form] = 0.5 * z @ Pi @ z
        # and it equals the condensed minimum of the mu-weighted cost
        ctrl = MinMaxMPC(d)
        f, c, _ = ctrl.model_data(x)
        Hm = np.tensordot(mu, ctrl.H, axes=1)
        U = -np.linalg.solve(Hm, mu @ f)
        assert values[form] == pytest.approx(mu @ model_costs(ctrl.H, f, c, U), rel=1e-9)
    assert values["reduced"] == pytest.approx(values["full"], rel=1e-9)
