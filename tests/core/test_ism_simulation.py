"""ISM invariants and the sampled-data loop: s = O(beta_bar tau), rejection of phi, exact ZOH."""


from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import short_paper, simulate, with_each_kernel
from scipy.linalg import expm


@pytest.fixture(scope="module")
def paper_runs(paper_raw):
    base = short_paper(paper_raw, 60.0, 1e-3)
    nominal = copy.deepcopy(base)
    nominal.pop("disturbance")
    no_ism = copy.deepcopy(base)
    no_ism["ism"]["enabled"] = False
    return {name: simulate(d) for name, d in
            {"ism": base, "nominal": nominal, "no_ism": no_ism}.items()}


@pytest.mark.parametrize("tau", [1e-3, 4e-3])
def test_sliding_variable_stays_of_order_beta_bar_tau(paper_raw, tau):
    """Discrete-time unit-vector ISM: ||s|| <= tau * (beta + ||B+ A x + phi||) <= 2 beta_bar tau."""
    exp, rec, res = simulate(short_paper(paper_raw, 30.0, tau))
    beta_bar = exp.ism.beta_max
    s = rec["s"]
    assert np.sqrt((s * s).sum(axis=1)).max() <= 2 * beta_bar * tau
    # and it really is of that order (not identically zero): the law is switching
    assert res.max_abs_s >= 0.25 * beta_bar * tau


def test_sliding_variable_scales_linearly_with_tau(paper_raw):
    _, _, r1 = simulate(short_paper(paper_raw, 30.0, 1e-3))
    _, _, r2 = simulate(short_paper(paper_raw, 30.0, 5e-3))
    assert 3.0 < r2.max_abs_s / r1.max_abs_s < 7.0


def test_ism_rejects_matched_disturbance(paper_runs):
    """With ISM the disturbed loop follows the undisturbed one; without ISM it does not.

    The deviation on the sliding mode is B (s_dist - s_nominal), bounded by 2 ||B|| beta_bar tau.
    """
    exp, rec, _ = paper_runs["ism"]
    _, rec0, _ = paper_runs["nominal"]
    _, rec_off, _ = paper_runs["no_ism"]
    bound = 2 * np.linalg.norm(exp.model.B, 2) * exp.ism.beta_max * exp.sim.step
    dev_ism = np.abs(rec["x"] - rec0["x"]).max()
    dev_off = np.abs(rec_off["x"] - rec0["x"]).max()
    assert dev_ism <= bound
    assert dev_off >= 100 * bound


def test_recorded_signals_are_consistent(paper_runs):
    exp, rec, _ = paper_runs["ism"]
    u, u0, u1, s, x = rec["u"], rec["u0"], rec["u1"], rec["s"], rec["x"]
    assert np.allclose(u, u0 + u1, atol=1e-15)
    # ||u1|| = beta(x) where s != 0, capped at beta_max (6)
    beta = np.minimum(exp.ism.gain * np.linalg.norm(x, axis=1) + exp.ism.offset, exp.ism.beta_max)
    nz = np.linalg.norm(s, axis=1) > 0
    assert np.allclose(np.linalg.norm(u1[nz], axis=1), beta[nz], rtol=1e-12)
    # u0 is held over each sample and equals the controller's first move
    t = rec["t"]
    for tk, _, step in rec.samples:
        inside = (t >= tk - 1e-9) & (t < tk + exp.sim.Ts - 1e-9)
        assert np.all(u0[inside] == step.u0)
        assert np.all(step.u0 >= exp.mpc.u0_lower - 1e-9)
        assert np.all(step.u0 <= exp.mpc.u0_upper + 1e-9)
        assert step.mu.min() >= 0 and abs(step.mu.sum() - 1) < 1e-12
    # s(0) = 0 (5)
    assert np.all(s[0] == 0)


def test_alpha_follows_schedule(paper_raw):
    d = short_paper(paper_raw, 30.0, 0.01)
    d["switching"] = {"times": [0, 10, 20], "models": [2, 4, 3]}
    _, rec, _ = simulate(d)
    t, alpha = rec["t"], rec["alpha"]
    assert set(alpha[t < 10]) == {2}
    assert set(alpha[(t >= 10) & (t < 20)]) == {4}
    assert set(alpha[t >= 20]) == {3}


def test_open_loop_integration_is_exact_zoh(small_linear_cfg):
    """ISM off, no disturbance, u0 held: the plant state equals the matrix exponential solution."""
    raw = copy.deepcopy(small_linear_cfg.raw)
    raw["ism"]["enabled"] = False
    raw["simulation"].update(duration=0.5, step=0.01)  # a single sample
    exp, rec, res = simulate(raw)
    (_, _, step), = rec.samples
    A, B = exp.model.A[0], exp.model.B
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * 0.5)
    x_exact = E[:n, :n] @ exp.config.x0 + E[:n, n:] @ step.u0
    assert np.allclose(res.x_final, x_exact, rtol=1e-10, atol=1e-13)


def test_record_every_keeps_every_kth_step(small_linear_cfg):
    raw = copy.deepcopy(small_linear_cfg.raw)
    raw["simulation"]["record_every"] = 7
    _, rec, res = simulate(raw)
    t = rec["t"]
    assert np.allclose(np.diff(t), 7 * 0.01)
    assert len(t) == -(-res.fine_steps // 7)


def test_compiled_kernel_is_bit_identical_to_interpreted(paper_raw, monkeypatch):
    """The numba kernel performs exactly the interpreted arithmetic (no reordering, no FMA)."""
    (_, a, ra), (_, b, rb) = with_each_kernel(
        monkeypatch, lambda: simulate(short_paper(paper_raw, 15.0, 1e-3)))
    for k in ("x", "s", "u1", "u"):
        assert np.array_equal(a[k], b[k]), k
    assert np.array_equal(ra.x_final, rb.x_final)


def test_input_effort_is_the_integral_of_the_applied_input(paper_raw):
    """input_effort = sum over every fine step of ||u0 + u1||^2 tau (from the trace, recorded at
    every step); input_effort_u0 = sum over samples of ||u0||^2 Ts."""
    raw = short_paper(paper_raw, 30.0, 1e-3)
    raw["simulation"]["record_every"] = 1
    exp, rec, res = simulate(raw)
    tau = exp.sim.step
    assert res.input_effort == pytest.approx(float(np.sum(rec["u"] ** 2)) * tau, rel=1e-10)
    u0 = np.array([st.u0 for _, _, st in rec.samples])
    assert res.input_effort_u0 == pytest.approx(float(np.sum(u0**2)) * exp.sim.Ts, rel=1e-10)
    assert res.input_effort != pytest.approx(res.input_effort_u0, rel=1e-3)  # u1 counts


def test_ism_law_is_the_kernels(paper_raw, monkeypatch):
    """ISMLaw's methods and the fine-step kernel (compiled and interpreted) share one ISM law:
    from the recorded x, s they reproduce the recorded s and u1 bit for bit."""
    raw = short_paper(paper_raw, 3.0, 1e-3)
    raw["simulation"]["record_every"] = 1
    for exp, rec, _ in with_each_kernel(monkeypatch, lambda: simulate(raw)):
        law = exp.ism
        x, s, u0, u1 = rec["x"], rec["s"], rec["u0"], rec["u1"]
        x0 = np.asarray(exp.config.x0, dtype=float)
        int_u0 = np.zeros(u0.shape[1])
        for j in range(len(x)):  # int u0 accumulated as the kernel does, step by step
            if j % 97 == 0:
                assert np.array_equal(law.sliding_variable(x[j], x0, int_u0), s[j])
                assert np.array_equal(law.u1(x[j], s[j]), u1[j])
            for i in range(len(int_u0)):
                int_u0[i] += u0[j, i] * exp.sim.step
        assert np.isclose(np.linalg.norm(law.u1(x[-1], s[-1])), law.beta(x[-1]), rtol=1e-12)
        assert not np.any(type(law)(law.Bplus, law.gain, law.offset, law.beta_max, False).u1(x[5], s[5]))
