"""Residuals of the defining equations: ZOH, Van Loan cost, CARE, DARE, recursion (28)."""


from __future__ import annotations

import numpy as np
import pytest
from conftest import random_multimodel
from scipy.integrate import quad_vec
from scipy.linalg import expm

from mmctl.core.condense import condense
from mmctl.core.discretize import paper_cost, zoh, zoh_cost
from mmctl.core.ism import left_inverse, projected_dynamics
from mmctl.core.riccati import care, care_residual, dare, dare_residual, riccati_recursion


def test_zoh_matches_integral(rng):
    A, B = random_multimodel(rng, 4, 2, 1)
    A = A[0]
    Ts = 0.7
    Ad, Bd = zoh(A, B, Ts)
    assert np.allclose(Ad, expm(A * Ts), rtol=1e-12, atol=1e-14)
    integral, _ = quad_vec(lambda t: expm(A * t) @ B, 0.0, Ts, epsabs=1e-13, epsrel=1e-12)
    assert np.allclose(Bd, integral, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("with_cross", [False, True])
def test_exact_cost_matches_fine_quadrature(rng, with_cross):
    n, m, Ts = 4, 2, 1.3
    A, B = random_multimodel(rng, n, m, 1)
    A = A[0]
    M = rng.standard_normal((n, n))
    Q = M @ M.T
    S = 0.3 * rng.standard_normal((n, m)) if with_cross else np.zeros((n, m))
    R = np.eye(m) * 2.0
    Qd, Md, Rd = zoh_cost(A, B, Q, S, R, Ts)
    x0 = rng.standard_normal(n)
    u = rng.standard_normal(m)

    def integrand(t):
        x = expm(A * t) @ x0 + zoh(A, B, t)[1] @ u if t > 0 else x0
        return x @ Q @ x - 2 * x @ S @ u + u @ R @ u

    exact, _ = quad_vec(integrand, 0.0, Ts, epsabs=1e-13, epsrel=1e-12)
    discrete = x0 @ Qd @ x0 + 2 * x0 @ Md @ u + u @ Rd @ u
    assert discrete == pytest.approx(float(exact), rel=1e-9)


def test_paper_cost_is_right_end_point_rule(rng):
    n, m, Ts = 3, 1, 0.4
    A, B = random_multimodel(rng, n, m, 1)
    Ad, Bd = zoh(A[0], B, Ts)
    Q, S, R = np.eye(n), 0.1 * np.ones((n, m)), np.eye(m)
    Qd, Md, Rd = paper_cost(Ad, Bd, Q, S, R, Ts)
    x, u = rng.standard_normal(n), rng.standard_normal(m)
    x1 = Ad @ x + Bd @ u
    rhs = Ts * (x1 @ Q @ x1 - 2 * x1 @ S @ u + u @ R @ u)
    assert x @ Qd @ x + 2 * x @ Md @ u + u @ Rd @ u == pytest.approx(rhs, rel=1e-12)


def test_care_residual_and_stability(rng):
    A, B = random_multimodel(rng, 5, 2, 3)
    Bp = left_inverse(B)
    for Ab in projected_dynamics(A, B, Bp):
        Q, R = np.eye(5), 0.05 * np.eye(2)
        S = np.zeros((5, 2))
        P = care(Ab, B, Q, S, R)
        res = care_residual(P, Ab, B, Q, S, R)
        assert np.abs(res).max() < 1e-8 * max(1.0, np.abs(P).max())
        assert np.linalg.eigvalsh(P).min() > 0
        K = np.linalg.solve(R, B.T @ P)
        assert np.linalg.eigvals(Ab - B @ K).real.max() < 0


def test_care_with_cross_term_residual(rng):
    A, B = random_multimodel(rng, 4, 2, 1)
    S = 0.1 * rng.standard_normal((4, 2))
    Q, R = np.eye(4) * 2, np.eye(2)
    P = care(A[0], B, Q, S, R)
    assert np.abs(care_residual(P, A[0], B, Q, S, R)).max() < 1e-9


def test_dare_residual(rng):
    A, B = random_multimodel(rng, 4, 2, 1)
    Ad, Bd = zoh(A[0], B, 0.5)
    Qd, Md, Rd = zoh_cost(A[0], B, np.eye(4), 0.05 * np.ones((4, 2)), np.eye(2), 0.5)
    P = dare(Ad, Bd, Qd, Md, Rd)
    assert np.abs(dare_residual(P, Ad, Bd, Qd, Md, Rd)).max() < 1e-10 * np.abs(P).max()


def test_riccati_recursion_equals_condensed_minimum(rng):
    """(28) with the corrected factor gives min_U J(U): 1/2 w^T Pi(0) w = min of the condensed cost."""
    n, m, Np = 4, 2, 7
    A, B = random_multimodel(rng, n, m, 1)
    Ad, Bd = zoh(A[0], B, 0.3)
    Qd, Md, Rd = zoh_cost(A[0], B, np.eye(n), 0.1 * rng.standard_normal((n, m)), np.eye(m), 0.3)
    P = np.eye(n) * 3.0
    c = condense(Ad, Bd, Qd, Md, Rd, P, np.eye(n), Np)
    w = rng.standard_normal(n)
    U = -np.linalg.solve(c.H, c.F @ w)
    condensed_min = 0.5 * U @ c.H @ U + U @ c.F @ w + 0.5 * w @ c.Y @ w
    Pi = riccati_recursion(Ad, Bd, Qd, Md, Rd, P, Np)
    assert 0.5 * w @ Pi @ w == pytest.approx(condensed_min, rel=1e-10)
    # the paper's printed factor (R + Ad^T Pi Bd)^-1 does not even have matching dimensions
    assert (Ad.T @ P @ Bd).shape != Rd.shape


def test_condensed_cost_equals_rollout(rng):
    n, m, Np = 3, 2, 5
    A, B = random_multimodel(rng, n, m, 1)
    Ad, Bd = zoh(A[0], B, 0.2)
    Qd, Md, Rd = zoh_cost(A[0], B, np.eye(n), 0.2 * np.ones((n, m)), np.eye(m), 0.2)
    P = 2 * np.eye(n)
    C = rng.standard_normal((n, n))
    c = condense(Ad, Bd, Qd, Md, Rd, P, C, Np)
    w0, U = rng.standard_normal(n), rng.standard_normal(m * Np)
    w, J, xs = w0.copy(), 0.0, []
    for j in range(Np):
        u = U[j * m : (j + 1) * m]
        J += 0.5 * (w @ Qd @ w + 2 * w @ Md @ u + u @ Rd @ u)
        w = Ad @ w + Bd @ u
        xs.append(C @ w)
    J += 0.5 * w @ P @ w
    assert 0.5 * U @ c.H @ U + U @ c.F @ w0 + 0.5 * w0 @ c.Y @ w0 == pytest.approx(J, rel=1e-12)
    assert np.allclose(c.Phi @ w0 + c.Gam @ U, np.concatenate(xs), rtol=1e-12, atol=1e-14)
