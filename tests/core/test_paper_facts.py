"""Each fact of the paper that docs/paper-notes.md records, as a test."""


from __future__ import annotations

import numpy as np
import pytest
from conftest import random_multimodel

from mmctl.build import build, sup_disturbance_norm
from mmctl.core.controller import cost_weights
from mmctl.core.ism import left_inverse, projected_dynamics, proposition2_gain
from mmctl.core.models import MultiModel
from mmctl.core.reduction import reduced_model, transformation


@pytest.mark.parametrize(("n", "m", "N"), [(4, 2, 4), (5, 1, 3), (6, 3, 2)])
def test_Bplus_Abar_is_zero_and_cross_weight_vanishes(rng, n, m, N):
    A, B = random_multimodel(rng, n, m, N)
    Bp = left_inverse(B)
    assert np.allclose(Bp @ B, np.eye(m), atol=1e-12)
    Abar = projected_dynamics(A, B, Bp)
    assert np.abs(np.einsum("ij,ajk->aik", Bp, Abar)).max() < 1e-12 * np.abs(A).max()
    Q = np.stack([np.eye(n)] * N)
    R = np.stack([0.3 * np.eye(m)] * N)
    Qbar, S = cost_weights(Abar, Bp, Q, R)
    assert np.allclose(Qbar, Q, atol=1e-12)
    assert np.abs(S).max() < 1e-12


def test_Bplus_Abar_zero_for_any_left_inverse(rng):
    A, B = random_multimodel(rng, 4, 2, 3)
    # another left inverse: B+ + K with K B = 0
    Kn = rng.standard_normal((2, 4)) @ (np.eye(4) - B @ left_inverse(B))
    Bl = left_inverse(B) + Kn
    assert np.allclose(Bl @ B, np.eye(2))
    Abar = projected_dynamics(A, B, Bl)
    assert np.abs(np.einsum("ij,ajk->aik", Bl, Abar)).max() < 1e-12


@pytest.mark.parametrize(("n", "m"), [(4, 2), (5, 2), (3, 1)])
def test_transformation_identities(rng, n, m):
    _, B = random_multimodel(rng, n, m, 1)
    Bp = left_inverse(B)
    T, Tinv = transformation(B, Bp)
    Bperp = T[: n - m]
    assert np.allclose(Bperp @ B, 0, atol=1e-12)
    assert np.allclose(Bperp @ Bperp.T, np.eye(n - m), atol=1e-12)
    assert np.allclose(T @ (np.eye(n) - B @ Bp), np.vstack([Bperp, np.zeros((m, n))]), atol=1e-12)
    assert np.allclose(T @ B, np.vstack([np.zeros((n - m, m)), np.eye(m)]), atol=1e-12)
    assert np.allclose(Tinv, np.hstack([Bperp.T, B]), atol=1e-12)


def test_reduced_system_structure(rng):
    n, m, N = 5, 2, 3
    A, B = random_multimodel(rng, n, m, N)
    Bp = left_inverse(B)
    ext = reduced_model(projected_dynamics(A, B, Bp), B, Bp)
    assert ext.ne == (n - m) * N + m
    # Atilde = T Abar T^-1 (not T Atilde T^-1 as printed after (18)): last m rows zero
    assert np.abs(ext.Aw[:, n - m :, :]).max() < 1e-12
    assert np.allclose(ext.Bw, np.vstack([np.zeros((n - m, m)), np.eye(m)]))
    # z2' = u0 for the stack: the last m rows of the stacked Atilde are zero, Btilde = [0; I]
    assert np.all(ext.Ae[-m:] == 0)
    assert np.allclose(ext.Be[-m:], np.eye(m)) and np.all(ext.Be[:-m] == 0)


def test_four_tank_proposition2_gain_is_3_5155(paper_cfg):
    gain = proposition2_gain(MultiModel(paper_cfg.A, paper_cfg.B))
    assert gain == pytest.approx(3.5155, abs=5e-5)
    # the paper's 3.51 is the rounding of this value, slightly below it
    assert paper_cfg.cfg.ism.gain < gain


def test_four_tank_B_unit_reading(paper_cfg):
    expected = np.array([[0.3, 0], [0, 0.4], [0, 0.6], [0.7, 0]]) / (3600 * 0.06)
    assert np.allclose(paper_cfg.B, expected, rtol=1e-14)


def test_four_tank_time_constants_match_paper_range(paper_cfg):
    # tau_i = -1/A_ii: the paper's 103-270 s
    taus = -1.0 / np.array([np.diag(A) for A in paper_cfg.A])
    assert taus.min() == pytest.approx(103.07, abs=0.05)
    assert taus.max() == pytest.approx(269.44, abs=0.05)


def test_paper_config_boxes_follow_table_I(paper_cfg):
    """x box S(0.2 - h_s) <= x <= S(1.2 - h_s) and the printed u0 box, per model."""
    hs = np.array([op.h_s for op in paper_cfg.plant_spec.details["points"]])
    qs = np.array([op.q_s for op in paper_cfg.plant_spec.details["points"]])
    S = paper_cfg.cfg.plant.S
    assert np.allclose(paper_cfg.x_lower, 0.012 - S * hs, atol=1e-12)
    assert np.allclose(paper_cfg.x_upper, 0.072 - S * hs, atol=1e-12)
    assert np.allclose(paper_cfg.x_lower, S * (0.2 - hs), atol=1e-12)
    qmax = np.array([3.26, 4.0])
    assert np.allclose(paper_cfg.u0_lower, (-qs / 2).max(axis=0))
    assert np.allclose(paper_cfg.u0_upper, ((qmax - qs) / 2).min(axis=0))
    assert np.allclose(paper_cfg.u_lower, (-qs).max(axis=0))
    assert np.allclose(paper_cfg.u_upper, (qmax - qs).min(axis=0))


def test_paper_x0_violates_models_3_and_4(paper_cfg):
    x0 = paper_cfg.x0
    inside = (paper_cfg.x_lower <= x0) & (x0 <= paper_cfg.x_upper)
    assert inside[0].all() and inside[1].all()
    assert np.nonzero(~inside[2])[0].tolist() == [0, 2]  # tanks 1 and 3 (docs/paper-notes.md)
    assert np.nonzero(~inside[3])[0].tolist() == [1, 3]  # tanks 2 and 4 (also, see docs)
    assert paper_cfg.x_upper[2, 0] == pytest.approx(0.0204)
    assert paper_cfg.x_upper[2, 2] == pytest.approx(0.021)


def test_paper_disturbance_bound(paper_cfg):
    """sup ||phi||_2 = 0.2515 (one period of 2 s), above the paper's delta = 0.24."""
    exp = build(paper_cfg)
    sup = sup_disturbance_norm(exp, horizon=2.0, points=400_001)
    assert sup == pytest.approx(0.25146, abs=2e-5)
    assert sup > paper_cfg.cfg.disturbance.delta
    # and each component stays within 0.2 (the amplitude)
    phi = exp.disturbance(np.linspace(0, 2, 10_001))
    assert np.abs(phi).max() <= 0.2 + 1e-12
