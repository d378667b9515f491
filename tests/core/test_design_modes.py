"""The discrete-time design mode: mpc.cost_discretization: sampled and mpc.terminal: stage
(and dare of the sampled cost), for every controller kind."""


from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
from conftest import random_multimodel

from mmctl.build import build
from mmctl.config import CONTROLLER_KINDS, validate
from mmctl.core.controller import MinMaxMPC, design
from mmctl.core.discretize import zoh
from mmctl.core.ism import left_inverse, projected_dynamics
from mmctl.core.minmax import model_costs
from mmctl.core.models import MultiModel
from mmctl.core.riccati import dare_residual, riccati_recursion


def _settings(n, m, N, **kw):
    from conftest import mpc_settings as settings

    return settings(n, m, N, **kw)


def _explicit(Ad, Bd, Q, R, P, x0, U, Np):
    """1/2 (sum_{k<Np} x_k^T Q x_k + u_k^T R u_k + x_Np^T P x_Np) by simulation, and the
    Hessian in U written out: sum_k Gam_k^T Q Gam_k + blkdiag(R) + Gam_Np^T P Gam_Np."""
    n, m = Bd.shape
    x = x0.copy()
    J = 0.0
    Gam = np.zeros((n, m * Np))
    H = np.zeros((m * Np, m * Np))
    for k in range(Np):
        u = U[k * m : (k + 1) * m]
        J += x @ Q @ x + u @ R @ u
        H += Gam.T @ Q @ Gam
        H[k * m : (k + 1) * m, k * m : (k + 1) * m] += R
        x = Ad @ x + Bd @ u
        Gam = Ad @ Gam
        Gam[:, k * m : (k + 1) * m] += Bd
    J += x @ P @ x
    H += Gam.T @ P @ Gam
    return 0.5 * J, 0.5 * (H + H.T)


CASES = [(disc, term) for disc in ("exact", "paper", "sampled") for term in ("care", "dare", "stage")]


@pytest.mark.parametrize("dynamics, formulation", [("plant", "full"), ("sliding", "reduced"),
                                                   ("sliding", "full")])
@pytest.mark.parametrize("seed", range(3))
def test_sampled_cost_condensed_hessian_and_cost_equal_the_explicit_sum(seed, dynamics,
                                                                        formulation):
    n, m, N, Np = 4, 2, 3, 5
    rng = np.random.default_rng(seed)
    A, B = random_multimodel(rng, n, m, N)
    Q = np.stack([np.diag(rng.uniform(0.5, 2.0, n)) for _ in range(N)])
    R = np.stack([np.diag(rng.uniform(0.05, 1.0, m)) for _ in range(N)])
    st = _settings(n, m, N, Np=Np, Q=Q, R=R, cost_discretization="sampled", terminal="stage",
                   dynamics=dynamics, formulation=formulation)
    d = design(MultiModel(A, B), st)
    ctrl = MinMaxMPC(d)
    Apred = A if dynamics == "plant" else projected_dynamics(A, B, left_inverse(B))
    x0, U = rng.standard_normal(n), rng.standard_normal(m * Np)
    f, c, _ = ctrl.model_data(x0)
    J = model_costs(ctrl.H, f, c, U)
    for a in range(N):
        Ad, Bd = zoh(Apred[a], B, st.Ts)
        J_ex, H_ex = _explicit(Ad, Bd, Q[a], R[a], Q[a], x0, U, Np)
        assert np.abs(ctrl.H[a] - H_ex).max() <= 1e-12 * np.abs(H_ex).max()
        assert abs(J[a] - J_ex) <= 1e-12 * J_ex
    # no Ts factor: the stage weights are Q and R themselves (in the model's coordinates)
    for a in range(N):
        assert np.allclose(d.Qd[a], d.ext.transform_weight(d.Qbar[a], a), rtol=0, atol=1e-14)
        assert np.array_equal(d.Rd[a], R[a])
        assert np.abs(d.Md[a]).max() <= 1e-14  # -S = 0 (B+ Abar = 0), and no S without ISM


@pytest.mark.parametrize("disc", ["sampled", "exact", "paper"])
def test_terminal_stage_is_the_stage_state_weight(disc):
    """terminal: stage uses P = Qd, the state block of the discrete stage weight: Q^alpha
    itself with the sampled cost (do-mpc's mterm), the Van Loan state weight with exact."""
    n, m, N = 4, 2, 2
    A, B = random_multimodel(np.random.default_rng(3), n, m, N)
    Q = np.stack([np.diag([1.0, 2.0, 3.0, 4.0]), 2.0 * np.eye(n)])
    st = _settings(n, m, N, Q=Q, cost_discretization=disc, terminal="stage",
                   dynamics="plant", formulation="full")
    d = design(MultiModel(A, B), st)
    for a in range(N):
        assert np.array_equal(d.Pw[a], d.Qd[a])
        if disc == "sampled":
            assert np.array_equal(d.Pw[a], Q[a])  # full formulation: w = x


@pytest.mark.parametrize("dynamics, formulation", [("plant", "full"), ("sliding", "reduced")])
def test_dare_of_the_sampled_cost_is_the_infinite_horizon_cost(dynamics, formulation):
    """terminal: dare with cost_discretization: sampled is the DARE of (Ad, Bd, Q, R) with no
    Ts factor: its residual vanishes, the Riccati recursion (28) from it is stationary (the
    finite horizon then equals the infinite one), and the unconstrained first move of one
    model is the discrete LQR gain."""
    n, m, N, Np = 4, 2, 2, 6
    A, B = random_multimodel(np.random.default_rng(5), n, m, N)
    st = _settings(n, m, N, Np=Np, cost_discretization="sampled", terminal="dare",
                   dynamics=dynamics, formulation=formulation)
    d = design(MultiModel(A, B), st)
    for a in range(N):
        res = dare_residual(d.Pw[a], d.Ad[a], d.Bd[a], d.Qd[a], d.Md[a], d.Rd[a])
        assert np.abs(res).max() <= 1e-10 * np.abs(d.Pw[a]).max()
        Pi = riccati_recursion(d.Ad[a], d.Bd[a], d.Qd[a], d.Md[a], d.Rd[a], d.Pw[a], Np)
        assert np.abs(Pi - d.Pw[a]).max() <= 1e-9 * np.abs(d.Pw[a]).max()
    if dynamics == "plant":  # one model, x coordinates: u0 = -(R + B'PB)^-1 B'PA x
        one = replace(st, Q=st.Q[:1], R=st.R[:1], x_lower=st.x_lower[:1],
                      x_upper=st.x_upper[:1])
        d1 = design(MultiModel(A[:1], B), one)
        Ad, Bd, P = d1.Ad[0], d1.Bd[0], d1.Pw[0]
        K = np.linalg.solve(st.R[0] + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        x = np.random.default_rng(0).standard_normal(n)
        u0 = MinMaxMPC(d1).step(x).u0
        assert np.abs(u0 + K @ x).max() <= 1e-10 * max(1.0, np.abs(K @ x).max())


@pytest.mark.parametrize("disc, term", CASES, ids=[f"{a}-{b}" for a, b in CASES])
@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_every_kind_designs_and_steps_with_every_cost_and_terminal(paper_raw, kind, disc, term):
    raw = copy.deepcopy(paper_raw)
    raw["controller"] = {"kind": kind, "nominal_model": 3}
    raw["mpc"].update(cost_discretization=disc, terminal=term)
    exp = build(validate(raw))
    ctrl = exp.controller()
    st = ctrl.design.settings
    assert (st.cost_discretization, st.terminal) == (disc, term)
    x0 = np.array(raw["x0"])
    for x in (x0, 0.3 * x0, -0.1 * x0):
        s = ctrl.step(x)
        assert s.status in ("solved", "softened"), (kind, s)
        assert np.all(s.u0 >= exp.mpc.u0_lower - 1e-12) and np.all(s.u0 <= exp.mpc.u0_upper + 1e-12)
        assert s.mu.min() >= 0 and abs(s.mu.sum() - 1.0) < 1e-12
