"""Soft state constraints: exact when the hard problem is feasible, honest when it is not."""


from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp
from conftest import mpc_settings, random_multimodel

from mmctl.core.controller import MinMaxMPC, design
from mmctl.core.models import MultiModel


def hard_qp(Hm, fm, G, lo, hi, ulo, uhi):
    """min 1/2 U^T Hm U + fm^T U s.t. lo <= G U <= hi, ulo <= U <= uhi (Clarabel, hard)."""
    nu = Hm.shape[0]
    A = np.vstack([G, -G, np.eye(nu), -np.eye(nu)])
    b = np.concatenate([hi, -lo, uhi, -ulo])
    keep = np.isfinite(b)
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-12
    sol = clarabel.DefaultSolver(
        sp.csc_matrix(np.triu(Hm)), fm, sp.csc_matrix(A[keep]), b[keep],
        [clarabel.NonnegativeConeT(int(keep.sum()))], st,
    ).solve()
    return np.array(sol.x), str(sol.status)


def _problem(rng):
    n, m, N = 4, 2, 3
    A, B = random_multimodel(rng, n, m, N)
    x = np.array([0.8, -0.6, 0.5, 0.4])
    return n, m, N, A, B, x


def test_soft_constraints_are_exact_when_feasible(rng):
    n, m, N, A, B, x = _problem(rng)
    lo, hi = np.full((N, n), -0.55), np.full((N, n), 0.75)
    st = mpc_settings(n, m, N, x_lower=lo, x_upper=hi, u0_lower=np.full(m, -1.0),
                  u0_upper=np.full(m, 1.0))
    ctrl = MinMaxMPC(design(MultiModel(A, B), st))
    step = ctrl.step(x)
    f, _c, w0 = ctrl.model_data(x)
    Hm = np.tensordot(step.mu, ctrl.H, axes=1)
    Gam = np.concatenate([cd.Gam for cd in ctrl.design.condensed])
    free = np.concatenate([cd.Phi @ w0[a] for a, cd in enumerate(ctrl.design.condensed)])
    lo_s = np.tile(lo, (1, st.Np)).ravel() - free
    hi_s = np.tile(hi, (1, st.Np)).ravel() - free
    U_hard, status = hard_qp(Hm, step.mu @ f, Gam, lo_s, hi_s, np.full(m * st.Np, -1.0),
                             np.full(m * st.Np, 1.0))
    assert status == "Solved"
    # some constraint is active at the hard optimum, so this test is about constraints
    pred = Gam @ U_hard + free
    bounds = np.concatenate([np.tile(lo, (1, st.Np)).ravel(), np.tile(hi, (1, st.Np)).ravel()])
    assert np.min(np.abs(np.concatenate([pred, pred]) - bounds)) < 1e-7
    assert step.status == "solved"
    assert step.slack <= st.slack_tol
    assert np.allclose(step.U, U_hard, atol=1e-6)


def test_infeasible_first_stage_is_reported_softened(rng):
    n, m, N, A, B, x = _problem(rng)
    lo, hi = np.full((N, n), -0.05), np.full((N, n), 0.05)  # unreachable after one sample
    st = mpc_settings(n, m, N, x_lower=lo, x_upper=hi, u0_lower=np.full(m, -0.1),
                  u0_upper=np.full(m, 0.1))
    ctrl = MinMaxMPC(design(MultiModel(A, B), st))
    step = ctrl.step(x)
    assert step.qp_status == "solved"
    assert step.status == "softened"
    assert step.slack > st.slack_tol
    assert np.all(step.U >= -0.1 - 1e-9) and np.all(step.U <= 0.1 + 1e-9)
    # the relaxation is as small as the input box allows: the predicted violation at
    # stage 1 equals the slack actually used there
    X = ctrl.predict(x, step.U)
    viol = np.maximum(X - hi[:, None, :], lo[:, None, :] - X).max()
    assert abs(viol - step.slack) < 1e-6


def test_paper_first_sample_is_softened(paper_cfg):
    from mmctl.build import build

    exp = build(paper_cfg)
    step = exp.controller().step(paper_cfg.x0)
    assert step.status == "softened" and step.slack > 1e-4
    assert np.all(step.u0 >= paper_cfg.u0_lower - 1e-9)
    assert np.all(step.u0 <= paper_cfg.u0_upper + 1e-9)
