"""Uncertainty: phi(t, x) run in the kernel, the unmatched d(t, x), seeded noise on phi
(clipped to Assumption A2), random switching, model mismatch, one seed for all of them."""


from __future__ import annotations

import copy
import functools
import importlib.util
import json
import math

import numpy as np
import pytest
import yaml
from conftest import ROOT, short_paper, simulate, with_each_kernel
from scipy.linalg import expm
from typer.testing import CliRunner

import mmctl.core.simulate as simulate_module
from mmctl.build import build
from mmctl.cli import app
from mmctl.config import read_yaml, validate
from mmctl.core import program as pm
from mmctl.core.disturbance import Disturbance, parse_expression, run
from mmctl.core.simulate import MemoryRecorder
from mmctl.core.uncertainty import (
    NoiseGenerator,
    NoiseSpec,
    RandomSwitching,
    random_schedule,
    stream,
)
from mmctl.errors import ExpressionError
from mmctl.runs.summary import build_summary
from mmctl.trace import read_trace

UNCERTAIN = ROOT / "configs" / "four_tank_uncertain.yaml"


runner = CliRunner()


@pytest.fixture(scope="module")
def uncertain_raw() -> dict:
    return read_yaml(UNCERTAIN)


def short_uncertain(raw: dict, duration: float = 20.0, seed: int = 1) -> dict:
    """The example config on a short horizon: dwell 3-6 s, so that it switches a few times."""
    d = short_paper(raw, duration, 1e-3)
    d["switching"]["random"]["dwell"] = [3.0, 6.0]
    d["seed"] = seed
    return d


def double_integrator(**over) -> dict:
    """x1' = x2, x2' = -x1 - x2 + u + phi: B+ = [0, 1], ||B+|| max||A|| = 1.618."""
    d = {
        "name": "oscillator",
        "plant": {"kind": "linear", "A": [[[0.0, 1.0], [-1.0, -1.0]]], "B": [[0.0], [1.0]]},
        "x0": [0.5, 0.5],
        "ism": {"enabled": True, "gain": 4.0, "offset": 0.3, "beta_max": 10.0},
        "mpc": {"Np": 5, "Ts": 0.5, "Q": 1.0, "R": 0.1},
        "simulation": {"duration": 2.0, "step": 0.001, "record_every": 1},
    }
    d.update(over)
    return d


X = np.random.default_rng(5).normal(size=(50, 3))


T = np.linspace(0.0, 3.0, 50)


STATE_CASES = [
    ("0.5*norm(x)*sin(t) + x1 - x2**2",
     0.5 * np.linalg.norm(X, axis=1) * np.sin(T) + X[:, 0] - X[:, 1] ** 2),
    ("2 - x3/(1 + abs(x1)) - 3*t", 2 - X[:, 2] / (1 + np.abs(X[:, 0])) - 3 * T),
    ("exp(-t)*tanh(x2) / 4 + sqrt(1 + x1**2) - log(2 + cos(x3))",
     np.exp(-T) * np.tanh(X[:, 1]) / 4 + np.sqrt(1 + X[:, 0] ** 2) - np.log(2 + np.cos(X[:, 2]))),
    ("-(x1*x2) + 1/(2 + x3**2) + tan(0.1*x1) - (t - x2)", -(X[:, 0] * X[:, 1])
     + 1 / (2 + X[:, 2] ** 2) + np.tan(0.1 * X[:, 0]) - (T - X[:, 1])),
    ("x1**-2 + (pi*x2)**3", X[:, 0] ** -2.0 + (np.pi * X[:, 1]) ** 3),
]


@functools.cache
def _compiled_run_program():
    numba = pytest.importorskip("numba")
    from mmctl.core.kernel import _bind

    njit = numba.njit(cache=False)
    return _bind(pm.run_program, njit=njit, unary=njit(pm.unary), power=njit(pm.power),
                 divide=njit(pm.divide))


SPECIAL = [0.0, -0.0, 1.0, -1.0, 2.5, -8.0, 1e300, -1e300, math.inf, -math.inf, math.nan]


def _noise(kind: str, m: int = 2, tau: float = 1e-3, seed: int = 7, **spec) -> NoiseGenerator:
    return NoiseGenerator(NoiseSpec(kind, **spec), m, tau, stream(seed, "noise"))


def _blocks(gen: NoiseGenerator, t: np.ndarray, sizes) -> np.ndarray:
    out, i = [], 0
    for k in sizes:
        out.append(gen.block(t[i:i + k]))
        i += k
    out.append(gen.block(t[i:]))
    return np.concatenate(out)


def _write(tmp_path, data, name="c.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data), encoding="utf-8")
    return p


_DEL = object()


BAD = {
    "unknown state variable": ("disturbance.expr", ["0.1*x9", "0"], "disturbance.expr[0]"),
    "unknown variable in d": ("disturbance.unmatched", ["0", "0", "0", "x5"],
                              "disturbance.unmatched[3]"),
    "wrong count of unmatched": ("disturbance.unmatched", ["0", "0", "0"], "disturbance.unmatched"),
    "dwell min > max": ("switching.random.dwell", [300, 50], "switching.random.dwell"),
    "dwell of three": ("switching.random.dwell", [1, 2, 3], "switching.random.dwell"),
    "noise kind unknown": ("disturbance.noise.kind", "pink", "disturbance.noise.kind"),
    "noise without seed": ("seed", _DEL, "seed"),
    "std of random steps": ("disturbance.noise", {"kind": "random_steps", "std": 0.1,
                                                  "amplitude": 0.1, "dwell": 1},
                            "disturbance.noise.std"),
    "band limited without bandwidth": ("disturbance.noise.bandwidth", _DEL,
                                       "disturbance.noise.bandwidth"),
    "std of the wrong length": ("disturbance.noise.std", [0.1, 0.1, 0.1], "disturbance.noise.std"),
    "negative std": ("disturbance.noise.std", -0.1, "disturbance.noise.std"),
    "text std": ("disturbance.noise.std", [0.1, "big"], "disturbance.noise.std[1]"),
    "dwell below the fine step": ("disturbance.noise", {"kind": "random_steps", "amplitude": 0.1,
                                                        "dwell": 1e-4}, "disturbance.noise.dwell"),
    "random and times": ("switching.times", [0, 100], "switching.times"),
    "random model out of range": ("switching.random.models", [1, 5], "switching.random.models[1]"),
    "random models repeated": ("switching.random.models", [1, 2, 2], "switching.random.models"),
    "one random model": ("switching.random.models", [2], "switching.random.models"),
    "first out of range": ("switching.random.first", 0, "switching.random.first"),
    "negative mismatch": ("plant.mismatch.relative", -0.1, "plant.mismatch.relative"),
    "mismatch and true_A": ("plant.true_A", [[[0.0]]], "plant.true_A"),
}


def _set(d, dotted, value):
    d = copy.deepcopy(d)
    node = d
    parts = dotted.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    if value is _DEL:
        node.pop(parts[-1], None)
    else:
        node[parts[-1]] = value
    return d


@pytest.mark.parametrize(("text", "ref"), STATE_CASES)
def test_state_expressions_evaluate_like_numpy(text, ref):
    """The numpy closure and the stack machine (the interpreter the kernel runs) both compute
    the expression (libm and numpy may differ in the last bit: not compared bit for bit)."""
    e = parse_expression(text, 3)
    assert e.uses_state
    np.testing.assert_allclose(e(T, X), ref, rtol=1e-13, atol=1e-15)
    d = Disturbance([text], 1, 3)
    for j in range(0, 50, 7):
        assert run(d.program, 0, T[j], X[j]) == pytest.approx(ref[j], rel=1e-13, abs=1e-15)


@pytest.mark.parametrize(
    ("text", "n", "needle"),
    [("x9 + t", 4, "n = 4"), ("x0", 4, "x0"), ("x01", 4, "x01"), ("x", 4, "state vector"),
     ("norm(t)", 4, "norm(x)"), ("norm(x1)", 4, "norm(x)"), ("x1", None, "x1"),
     ("norm(x)", None, "norm"), ("x1.real", 4, "Attribute"), ("x1**x2", 4, "exponents")],
)
def test_state_names_are_checked(text, n, needle):
    with pytest.raises(ExpressionError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        parse_expression(text, n)


def test_t_only_parts_of_a_state_expression_are_precomputed_columns():
    """sin(3 pi t) in x1 sin(3 pi t) + sin(3 pi t) x2 - t is one column (a maximal sub-expression
    in t alone, once), computed as an expression in t alone would be (the same numpy
    operations, bit for bit); the kernel's code only multiplies and adds."""
    d = Disturbance(["x1*sin(3*pi*t) + sin(3*pi*t)*x2 - t", "x2 + 2*cos(t)"], 2, 2)
    p = d.program
    assert len(p.columns) == 2  # sin(3 pi t) and 2 cos(t)
    t = np.linspace(0, 1, 11)
    assert np.array_equal(p.tcols(t)[:, 0], parse_expression("sin(3*pi*t)").fn(t))
    assert np.array_equal(p.tcols(t)[:, 1], parse_expression("2*cos(t)").fn(t))
    assert pm.OP_FUNC not in p.ops[:, 0]
    x = np.array([0.3, -1.0])
    assert run(p, 0, t[4], x) == pytest.approx(-0.7 * np.sin(3 * np.pi * t[4]) - t[4], rel=1e-14)
    assert run(p, 1, t[4], x) == pytest.approx(-1.0 + 2 * np.cos(t[4]), rel=1e-14)


def test_t_only_expressions_keep_the_vectorised_path():
    """An expression in t alone is precomputed as before (no program); one in x is not."""
    d = Disturbance(["0.2*sin(3*t)", "x2 + t"], 2, 2)
    assert d.state_dependent == (False, True)
    t = np.array([0.0, 0.5])
    pre = d.precompute(t)
    assert np.array_equal(pre[:, 0], 0.2 * np.sin(3 * t)) and np.all(pre[:, 1] == 0)
    assert Disturbance(["t", "2"], 2, 2).program is None
    with pytest.raises(ExpressionError, match="uses the state"):
        d(t)


@pytest.mark.parametrize("text", ["log(x1)", "sqrt(x1)", "exp(x1)", "sin(x1)", "cos(x1)",
                                  "tan(x1)", "tanh(x1)", "abs(x1)", "x1**0.5", "x1**-1",
                                  "x1**-3", "x1**3", "x1**2.5", "1/x1", "x1/0", "x2/x1",
                                  "-x1", "0.5 - x1", "3/x1", "x1 - x2"])
def test_compiled_and_interpreted_stack_machine_agree_bit_for_bit(text):
    """Where Python's math raises (log 0, sqrt -1, exp overflow, pow domain, 1/0), the
    interpreted machine returns what libm (the compiled one) returns: IEEE numbers."""
    compiled = _compiled_run_program()
    d = Disturbance([text], 1, 2)
    p = d.program
    start, stop = (int(v) for v in p.ranges[0])
    for a in SPECIAL:
        for b in (0.0, -2.0, 3.0):
            x = np.array([a, b])
            tc = p.tcols(np.array([0.5]))
            got = compiled(p.ops, p.consts, start, stop, 0.5, x, tc, 0, np.empty(p.depth))
            want = pm._interpreted(p.ops, p.consts, start, stop, 0.5, x, tc, 0, np.empty(p.depth))
            assert np.array_equal(np.float64(got), np.float64(want), equal_nan=True), (a, b)
            assert math.copysign(1, got) == math.copysign(1, want) or math.isnan(got), (a, b)


def test_state_dependent_phi_is_rejected_within_the_bound():
    """phi = norm(x) sin(3t) + 0.2 cos t: gamma = 1, delta = 0.2; the ISM (gain 4 > 1.618 + 1,
    offset 0.3 > 0.2, cap 10 never reached) keeps |s| at its chattering floor and the loop
    follows the undisturbed one within 2 ||B|| beta_bar tau."""
    phi = "1.0*norm(x)*sin(3*t) + 0.2*cos(t)"
    exp, rec, res = simulate(double_integrator(disturbance={"expr": [phi], "gamma": 1.0,
                                                            "delta": 0.2}))
    _, rec0, _ = simulate(double_integrator())
    tau, bmax = exp.sim.step, exp.ism.beta_max
    assert res.sliding_lost_at is None
    assert res.max_abs_s <= 2 * bmax * tau and res.max_abs_s > 0
    assert np.abs(rec["x"] - rec0["x"]).max() <= 2 * bmax * tau
    # the recorded phi is the expression at the recorded state (held over the step)
    x, t = rec["x"], rec["t"]
    ref = np.linalg.norm(x, axis=1) * np.sin(3 * t) + 0.2 * np.cos(t)
    np.testing.assert_allclose(rec["phi"][:, 0], ref, rtol=1e-12, atol=1e-15)
    assert res.a2_margin <= 0 and res.max_norm_phi == pytest.approx(np.abs(ref).max(), rel=1e-12)


def test_state_dependent_phi_beyond_the_ism_gain_loses_the_sliding_mode():
    """phi = 8 norm(x): at x0 ||phi|| + ||B+ A x|| exceeds beta(x0) = 4|x0| + 0.3, s grows,
    the run records when the sliding mode was lost and is degraded."""
    exp, _, res = simulate(double_integrator(disturbance={"expr": ["8*norm(x)"], "gamma": 8.0}))
    assert res.sliding_lost_at is not None and res.sliding_lost_at < 0.5
    summary = build_summary(exp.config, exp, res, prov={})
    assert summary["status"] == "degraded"
    assert "sliding_mode_lost" in [w["code"] for w in summary["warnings"]]


def test_recorded_phi_and_d_are_what_the_plant_received():
    """x_{j+1} = Ad x_j + Bd (u_j + phi_j) + Ed d_j from the recorded rows (every step kept)."""
    raw = double_integrator(disturbance={
        "expr": ["0.3*x1*cos(5*t) - 0.1*norm(x)"], "unmatched": ["0.05*x2", "-0.02*sin(t)"],
        "noise": {"kind": "white", "std": 0.05}}, seed=4)
    exp, rec, _ = simulate(raw)
    tau = exp.sim.step
    A, B = exp.model.A[0], exp.model.B
    n, m = B.shape
    M = np.zeros((2 * n + m, 2 * n + m))
    M[:n, :n], M[:n, n:n + m], M[:n, n + m:] = A, B, np.eye(n)
    E = expm(M * tau)
    Ad, Bd, Ed = E[:n, :n], E[:n, n:n + m], E[:n, n + m:]
    x, u, phi, d = rec["x"], rec["u"], rec["phi"], rec["d"]
    pred = x[:-1] @ Ad.T + (u[:-1] + phi[:-1]) @ Bd.T + d[:-1] @ Ed.T
    np.testing.assert_allclose(x[1:], pred, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(d[:, 0], 0.05 * x[:, 1], rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(d[:, 1], -0.02 * np.sin(rec["t"]), rtol=1e-13, atol=1e-16)


def test_constant_unmatched_d_is_the_exact_open_loop(small_linear_cfg):
    """ISM off, one sample (u0 held), d constant: x(T) = e^{AT} x0 + int_0^T e^{As} ds (B u0 + d),
    over 50 fine steps of the exact ZOH of d."""
    raw = copy.deepcopy(small_linear_cfg.raw)
    raw["ism"]["enabled"] = False
    raw["simulation"].update(duration=0.5, step=0.01)
    dvec = [0.3, -0.2, 0.05]
    raw["disturbance"] = {"unmatched": [str(v) for v in dvec]}
    exp, rec, res = simulate(raw)
    (_, _, step), = rec.samples
    A, B = exp.model.A[0], exp.model.B
    n, m = B.shape
    M = np.zeros((n + m + 1, n + m + 1))
    M[:n, :n], M[:n, n:n + m], M[:n, -1] = A, B, dvec  # d as an input held at 1
    E = expm(M * 0.5)
    x_exact = E[:n, :n] @ exp.config.x0 + E[:n, n:n + m] @ step.u0 + E[:n, -1]
    np.testing.assert_allclose(res.x_final, x_exact, rtol=1e-10, atol=1e-13)
    assert np.all(rec["d"] == dvec)
    _, _, r0 = simulate(small_linear_cfg.raw | {"ism": raw["ism"], "simulation": raw["simulation"]})
    assert not np.allclose(r0.x_final, res.x_final)  # d did something


def test_unmatched_d_of_the_nonlinear_plant_is_a_level_rate():
    """plant.simulate: nonlinear: d_k in m/s adds tau d_k to level k over a step."""
    nl = read_yaml(ROOT / "configs" / "four_tank_nonlinear.yaml")
    raw = copy.deepcopy(nl)
    raw["simulation"].update(duration=15.0, record_every=1)
    _, rec0, _ = simulate(raw)
    raw["disturbance"]["unmatched"] = ["2e-5", "0", "0", "-1e-5"]
    exp, rec, _ = simulate(raw)
    tau = exp.sim.step
    dx = rec["x"][1] - rec0["x"][1]
    np.testing.assert_allclose(dx, [2e-5 * tau, 0, 0, -1e-5 * tau], rtol=1e-6, atol=1e-18)
    assert np.all(rec["h"] >= 0)


@pytest.mark.parametrize("spec", [
    {"kind": "white", "std": (0.1, 0.2)},
    {"kind": "band_limited", "std": (0.1, 0.05), "bandwidth": 2.0},
    {"kind": "random_steps", "amplitude": (0.3, 0.1), "dwell": 0.0105},
])
def test_noise_does_not_depend_on_the_chunk_size(spec):
    t = np.arange(20_000) * 1e-3
    whole = _noise(**spec).block(t)
    rng = np.random.default_rng(0)
    sizes = rng.integers(1, 3000, size=10)
    assert np.array_equal(_blocks(_noise(**spec), t, sizes), whole)
    assert np.array_equal(_blocks(_noise(**spec), t, [1] * 50 + [7, 11, 10_500]), whole)
    assert not np.array_equal(_noise(seed=8, **spec).block(t), whole)


def test_white_noise_mean_and_std():
    K = 400_000
    w = _noise("white", std=(0.1, 0.3)).block(np.arange(K) * 1e-3)
    for i, std in enumerate((0.1, 0.3)):
        assert abs(w[:, i].mean()) < 4 * std / math.sqrt(K)
        assert w[:, i].std() == pytest.approx(std, rel=4 * math.sqrt(0.5 / K))
        rho1 = np.corrcoef(w[:-1, i], w[1:, i])[0, 1]
        assert abs(rho1) < 4 / math.sqrt(K)  # white at the fine step
    assert abs(np.corrcoef(w[:, 0], w[:, 1])[0, 1]) < 4 / math.sqrt(K)


def test_band_limited_noise_std_and_bandwidth():
    """Stationary std as asked, autocorrelation exp(-2 pi f_c |lag|) (the first-order low-pass
    of cutoff f_c), and the -3 dB point of the spectrum at f_c."""
    tau, fc, std, K = 1e-3, 5.0, 0.2, 2_000_000
    w = _noise("band_limited", m=1, tau=tau, std=(std,), bandwidth=fc).block(np.arange(K) * tau)[:, 0]
    # the effective sample count: K tau / (correlation time 1 / (2 pi fc)), halved
    k_eff = K * tau * 2 * math.pi * fc / 2
    assert abs(w.mean()) < 4 * std / math.sqrt(k_eff)
    assert w.std() == pytest.approx(std, rel=4 / math.sqrt(k_eff))
    for lag_s in (0.01, 1 / (2 * math.pi * fc), 0.05):
        L = round(lag_s / tau)
        rho = np.mean(w[:-L] * w[L:]) / np.mean(w * w)
        assert rho == pytest.approx(math.exp(-2 * math.pi * fc * L * tau), abs=0.03), lag_s
    L = round(1 / (2 * math.pi * fc) / tau)
    rho = np.mean(w[:-L] * w[L:]) / np.mean(w * w)
    f_est = -math.log(rho) / (2 * math.pi * L * tau)
    assert f_est == pytest.approx(fc, rel=0.08)
    # spectrum (Welch-like average of periodograms): the power at fc is half that at DC
    seg = 1 << 14
    P = np.mean(np.abs(np.fft.rfft(w[: K // seg * seg].reshape(-1, seg), axis=1)) ** 2, axis=0)
    f = np.fft.rfftfreq(seg, tau)
    low = P[(f > 0) & (f < 0.2 * fc)].mean()
    at_fc = P[(f > 0.9 * fc) & (f < 1.1 * fc)].mean()
    assert at_fc / low == pytest.approx(0.5, abs=0.08)


def test_random_steps_are_uniform_and_held_for_the_dwell():
    tau, dwell, amp, K = 1e-3, 0.25, 0.4, 400_000
    t = np.arange(K) * tau
    w = _noise("random_steps", m=1, tau=tau, amplitude=(amp,), dwell=dwell).block(t)[:, 0]
    k = np.floor(t / dwell).astype(int)
    for hold in range(0, k[-1], 97):  # constant within a hold
        assert np.ptp(w[k == hold]) == 0
    values = w[np.r_[0, np.nonzero(np.diff(k))[0] + 1]]  # one per hold
    assert len(values) == k[-1] + 1 and np.all(np.abs(values) <= amp)
    assert np.all(np.diff(w)[np.diff(k) == 0] == 0)
    H = len(values)
    assert values.std() == pytest.approx(amp / math.sqrt(3), rel=5 / math.sqrt(H))
    assert abs(values.mean()) < 4 * amp / math.sqrt(3 * H)


def test_noise_in_a_run_does_not_depend_on_the_chunk_size(uncertain_raw, monkeypatch):
    """The fine-step loop in chunks of 977 steps (not dividing Ts/tau) gives the same trace."""
    raw = short_uncertain(uncertain_raw, 20.0)
    raw["disturbance"]["noise"] = {"kind": "random_steps", "amplitude": 0.05, "dwell": 0.0333}
    raw["disturbance"]["unmatched"] = ["1e-6*sin(t)", "0", "0", "-1e-6"]
    _, a, ra = simulate(raw)
    monkeypatch.setattr(simulate_module, "CHUNK", 977)
    _, b, rb = simulate(raw)
    for k in ("x", "phi", "s", "u1", "d", "alpha"):
        assert np.array_equal(a[k], b[k]), k
    assert ra.a2_margin == rb.a2_margin and ra.clipped_steps == rb.clipped_steps
    assert ra.max_norm_phi == rb.max_norm_phi


@pytest.mark.parametrize("gamma", [0.5, 0.0])
def test_clip_to_delta_holds_on_every_fine_step(gamma):
    """Large white noise, clip on: the kernel's A2 margin (over every fine step) is <= 0, every
    recorded phi is within gamma ||x|| + delta, and phi is the expression plus the noise where
    that is within the bound, its radial scaling onto the bound where it is not (gamma = 0
    takes the kernel's path without a square root per step)."""
    raw = double_integrator(disturbance={
        "expr": ["0.1*sin(5*t) + 0.5*x1"], "gamma": gamma, "delta": 0.15,
        "noise": {"kind": "white", "std": 0.1, "clip_to_delta": True}}, seed=11)
    exp, rec, res = simulate(raw)
    assert res.a2_margin <= 0.0
    assert 0 < res.clipped_steps < res.fine_steps
    x, t, phi = rec["x"], rec["t"], rec["phi"][:, 0]
    bound = gamma * np.linalg.norm(x, axis=1) + 0.15
    assert np.all(np.abs(phi) <= bound * (1 + 1e-15))
    noise = exp.noise_generator().block(t)[:, 0]  # the same draws, from the seed
    raw_phi = 0.1 * np.sin(5 * t) + 0.5 * x[:, 0] + noise
    inside = np.abs(raw_phi) <= bound * (1 - 1e-12)
    outside = np.abs(raw_phi) > bound * (1 + 1e-12)
    assert inside.sum() > 100 and outside.sum() > 100
    np.testing.assert_allclose(phi[inside], raw_phi[inside], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(phi[outside], np.sign(raw_phi[outside]) * bound[outside],
                               rtol=1e-12)
    # without the clip A2 fails (the margin says by how much)
    raw["disturbance"]["noise"]["clip_to_delta"] = False
    _, _, r2 = simulate(raw)
    assert r2.a2_margin > 0 and r2.clipped_steps == 0


def test_random_switching_respects_the_dwell_bounds_and_the_models():
    spec = RandomSwitching(dwell=(50.0, 300.0), models=(1, 3, 4), first=3)
    times, models = random_schedule(spec, 200_000.0, 4, stream(9, "switching"))
    dwell = np.diff(times)
    assert len(times) > 500 and times[0] == 0 and times[-1] < 200_000
    assert dwell.min() >= 50 and dwell.max() <= 300
    assert dwell.mean() == pytest.approx(175, rel=4 * (250 / math.sqrt(12)) / 175 / math.sqrt(len(dwell)))
    assert models[0] == 2 and set(models + 1) == {1, 3, 4}
    assert np.all(np.diff(models) != 0)  # the next model is never the current one
    counts = np.bincount(models + 1, minlength=5)[[1, 3, 4]]
    assert np.all(np.abs(counts / counts.sum() - 1 / 3) < 0.05)
    # after model a, each of the two others equally likely
    after1 = models[1:][models[:-1] == 0]
    assert abs(np.mean(after1 == 2) - 0.5) < 0.1


def test_random_switching_in_a_run(uncertain_raw):
    raw = short_uncertain(uncertain_raw, 30.0)
    cfg = validate(raw)
    assert cfg.declared_schedule is None  # validating draws nothing: build draws it
    exp, rec, _ = simulate(raw)
    times, models = exp.schedule.times, exp.schedule.models
    assert exp.switching_random and len(times) >= 4
    assert np.array_equal(build(cfg).schedule.times, times)  # the same draw from the seed
    with pytest.warns(DeprecationWarning, match="build"):  # the former name, the same draw
        assert np.array_equal(cfg.switch_times, times)
    t, alpha = rec["t"], rec["alpha"]
    for i, (t0, a) in enumerate(zip(times, models, strict=True)):
        t1 = times[i + 1] if i + 1 < len(times) else np.inf
        sel = (t >= t0 + 1e-9) & (t < t1 - 1e-9)
        assert set(alpha[sel]) <= {a + 1}
    summary = build_summary(cfg, exp, exp.run(MemoryRecorder()), prov={})
    assert summary["uncertainty"]["switching"]["times"] == times.tolist()
    assert summary["uncertainty"]["switching"]["models"] == (models + 1).tolist()


@pytest.mark.parametrize("eps", [0.05, 0.3])
def test_mismatch_has_the_asked_relative_norm(uncertain_raw, eps):
    raw = short_uncertain(uncertain_raw)
    raw["plant"]["mismatch"] = {"relative": eps}
    cfg = validate(raw)
    exp = build(cfg)
    for a in range(cfg.N):
        E = exp.A_true[a] - cfg.A[a]
        assert np.linalg.norm(E, 2) == pytest.approx(eps * np.linalg.norm(cfg.A[a], 2), rel=1e-12)
    np.testing.assert_allclose(exp.mismatch_relative, eps, rtol=1e-12)
    assert np.array_equal(exp.model.A, cfg.A)  # the controller keeps the nominal models
    assert np.array_equal(exp.plant_model.A, exp.A_true) and np.array_equal(exp.plant_model.B, cfg.B)


def test_the_simulated_models_are_the_true_ones(small_linear_cfg):
    """plant.true_A: the open loop over one sample is the exact solution with A_true."""
    raw = copy.deepcopy(small_linear_cfg.raw)
    raw["ism"]["enabled"] = False
    raw["simulation"].update(duration=0.5, step=0.01)
    A_true = small_linear_cfg.A * 1.1 + 0.01
    raw["plant"]["true_A"] = A_true.tolist()
    exp, rec, res = simulate(raw)
    (_, _, step), = rec.samples
    n, m = exp.model.B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A_true[0], exp.model.B
    E = expm(M * 0.5)
    np.testing.assert_allclose(res.x_final, E[:n, :n] @ exp.config.x0 + E[:n, n:] @ step.u0,
                               rtol=1e-10, atol=1e-13)
    rel = np.linalg.norm(A_true[0] - small_linear_cfg.A[0], 2) / np.linalg.norm(small_linear_cfg.A[0], 2)
    assert exp.mismatch_relative[0] == pytest.approx(rel, rel=1e-14)


def test_same_seed_same_trace_other_seed_other_trace(uncertain_raw):
    raw = short_uncertain(uncertain_raw, 20.0, seed=1)
    raw["disturbance"]["expr"][0] += " + 0.5*norm(x)"
    raw["disturbance"]["unmatched"] = ["1e-6*x2", "0", "0", "-1e-6"]
    _, a, ra = simulate(raw)
    _, b, rb = simulate(raw)
    _, c, _ = simulate(short_uncertain(uncertain_raw, 20.0, seed=2) | {
        "disturbance": raw["disturbance"]})
    for k in a._fine[0]:
        assert a[k].tobytes() == b[k].tobytes(), k
    assert ra.a2_margin == rb.a2_margin and np.array_equal(ra.x_final, rb.x_final)
    for k in ("phi", "x", "alpha"):
        assert not np.array_equal(a[k], c[k]), k


def test_one_element_does_not_change_the_draws_of_another(uncertain_raw):
    """Each element draws from its own child of SeedSequence(seed)."""
    base = short_uncertain(uncertain_raw, 60.0)
    only_switching = copy.deepcopy(base)
    del only_switching["plant"]["mismatch"]
    del only_switching["disturbance"]["noise"]
    e1, sw = build(validate(base)), build(validate(only_switching))
    assert np.array_equal(e1.schedule.times, sw.schedule.times)
    assert np.array_equal(e1.schedule.models, sw.schedule.models)
    only_mismatch = copy.deepcopy(base)
    del only_mismatch["switching"]
    e2 = build(validate(only_mismatch))
    assert np.array_equal(e2.A_true, e1.A_true)
    # the noise of a run is its stream's, whatever else is random
    t = np.arange(1000) * 1e-3
    assert np.array_equal(e1.noise_generator().block(t), e2.noise_generator().block(t))


def test_runs_without_random_elements_do_not_depend_on_the_seed(paper_raw):
    a = short_paper(paper_raw, 15.0, 1e-3)
    b = copy.deepcopy(a)
    b["seed"] = 12345
    _, ra, _ = simulate(a)
    _, rb, _ = simulate(b)
    for k in ra._fine[0]:
        assert ra[k].tobytes() == rb[k].tobytes(), k


def test_compiled_kernel_is_bit_identical_to_interpreted_with_the_new_features(uncertain_raw,
                                                                               monkeypatch):
    """MMCTL_JIT=0 and numba: the same trace with phi(t, x), d(t, x), clipped band-limited
    noise, random switching and a mismatch (the linear plant)."""
    raw = short_uncertain(uncertain_raw, 6.0)
    raw["switching"]["random"]["dwell"] = [1.0, 2.0]
    raw["disturbance"]["expr"] = [
        "0.2*sin(pi/8*cos(3*pi*t) + pi/7*sin(5*pi*t) + 0.04) + 0.5*norm(x)*cos(t)",
        "-0.2*cos(pi/8*cos(4*pi*t) + pi/9*cos(3*pi*t) - 0.03) - 2*x3/(1 + x1**2)"]
    raw["disturbance"]["unmatched"] = ["1e-6*tanh(x1/0.01)", "0", "-1e-6*sin(t)", "1e-5*x1"]
    (_, a, ra), (_, b, rb) = with_each_kernel(monkeypatch, lambda: simulate(raw))
    assert ra.extra["kernel"] != rb.extra["kernel"]
    for k in a._fine[0]:
        assert a[k].tobytes() == b[k].tobytes(), k
    for f in ("max_norm_phi", "a2_margin", "clipped_steps", "ise", "max_abs_s"):
        assert getattr(ra, f) == getattr(rb, f), f


def test_compiled_kernel_is_bit_identical_to_interpreted_nonlinear(monkeypatch):
    nl = read_yaml(ROOT / "configs" / "four_tank_nonlinear.yaml")
    raw = copy.deepcopy(nl)
    raw["simulation"].update(duration=4.0, record_every=3)
    raw["disturbance"]["expr"][1] += " + 3*x2"
    raw["disturbance"]["unmatched"] = ["1e-5*cos(t)", "-norm(x)*1e-4", "0", "x4*1e-3"]
    raw["disturbance"]["noise"] = {"kind": "white", "std": [0.01, 0.02], "clip_to_delta": True}
    (_, a, _), (_, b, _) = with_each_kernel(monkeypatch, lambda: simulate(raw))
    for k in a._fine[0]:
        assert a[k].tobytes() == b[k].tobytes(), k


def test_run_of_the_uncertain_example_records_everything(tmp_path, uncertain_raw):
    raw = short_uncertain(uncertain_raw, 30.0)
    raw["disturbance"]["unmatched"] = ["1e-6", "0", "0", "-1e-6*x1"]
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(_write(tmp_path, raw)), "--out", str(out), "--no-plots"])
    assert res.exit_code in (0, 4), res.output
    s = json.loads((out / "summary.json").read_text())
    u = s["uncertainty"]
    assert u["seed"] == 1 and s["provenance"]["seed"] == 1
    assert u["random_elements"] == ["disturbance.noise", "switching.random", "plant.mismatch"]
    assert u["a2_holds"] and u["a2_margin"] <= 0 and s["a2_margin"] == u["a2_margin"]
    assert 0 < s["max_norm_phi"] <= 0.24 and u["noise"]["clipped_steps"] > 0
    np.testing.assert_allclose(u["mismatch"]["realised_relative"], 0.05, rtol=1e-12)
    tr = read_trace(out / "traces.h5")
    assert tr["d"].shape == tr["x"].shape
    assert tr.units("d") == "m/s" and "unmatched" in tr.var_attrs["d"]["description"]
    np.testing.assert_allclose(tr["d"][:, 3], -1e-6 * tr["x"][:, 0], rtol=1e-12)
    if importlib.util.find_spec("xarray") is not None and importlib.util.find_spec("h5netcdf"):
        assert tr.to_xarray()["d"].dims == ("t", "state")
    times, models = u["switching"]["times"], u["switching"]["models"]
    for t0, a in zip(times, models, strict=True):
        after = tr["t"] >= t0 + 0.05
        assert tr["alpha"][np.argmax(after)] == a
    assert not (tmp_path / "plain" / "traces.h5").exists()
    # a run without unmatched d has no dataset d
    raw2 = short_uncertain(uncertain_raw, 15.0)
    res = runner.invoke(app, ["run", str(_write(tmp_path, raw2, "p.yaml")), "--out",
                              str(tmp_path / "plain"), "--no-plots"])
    assert "d" not in read_trace(tmp_path / "plain" / "traces.h5").data


def test_info_and_validate_report_the_new_elements(tmp_path, uncertain_raw):
    raw = short_uncertain(uncertain_raw, 30.0)
    raw["disturbance"]["expr"][0] += " + 2*norm(x)"
    raw["disturbance"]["unmatched"] = ["1e-6", "0", "0", "0"]
    raw["disturbance"]["noise"]["clip_to_delta"] = False
    p = _write(tmp_path, raw)
    res = runner.invoke(app, ["info", str(p)])
    assert res.exit_code == 0, res.output
    for needle in ("phi depends on the state", "unmatched disturbance d", "noise on phi: band-limited",
                   "switching.random (drawn from the seed)", "model mismatch (plant.mismatch)",
                   "seed: 1"):
        assert needle in res.output, needle
    # between max||B+ A^a|| = 2.7585 of the controller's models and 2.8251 of the simulated
    # (mismatched) ones: only the mismatch finds the gain short (the tight Proposition 2 bound)
    raw["ism"]["gain"] = 2.79
    p = _write(tmp_path, raw)
    res = runner.invoke(app, ["validate", str(p)])
    assert "[ism-gain]" not in res.output
    for code in ("disturbance-gamma", "ism-gain-phi-state", "ism-gain-mismatch",
                 "noise-unbounded"):
        assert f"[{code}]" in res.output, code
    raw["disturbance"]["gamma"] = 2.0  # the sampled state gain of 2 norm(x) is 2: covered
    res = runner.invoke(app, ["validate", str(_write(tmp_path, raw, "g.yaml"))])
    assert "[disturbance-gamma]" not in res.output


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_uncertainty_config_exits_2_naming_the_key(tmp_path, uncertain_raw, case):
    path, value, key = BAD[case]
    d = _set(short_uncertain(uncertain_raw, 15.0), path, value)
    p = _write(tmp_path, d)
    for cmd in ("validate", "run", "info"):
        args = [cmd, str(p), "--out", str(tmp_path / "o")] if cmd == "run" else [cmd, str(p)]
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (cmd, res.output)
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in res.output, res.output
        assert f" {key}:" in lines[0], lines[0]


def test_mismatch_with_the_nonlinear_plant_is_refused(tmp_path):
    nl = read_yaml(ROOT / "configs" / "four_tank_nonlinear.yaml")
    for key, value in (("mismatch", {"relative": 0.05}), ("true_A", [[[0.0] * 4] * 4] * 4)):
        d = copy.deepcopy(nl)
        d["plant"][key] = value
        res = runner.invoke(app, ["validate", str(_write(tmp_path, d))])
        assert res.exit_code == 2 and f"plant.{key}:" in res.output and "nonlinear" in res.output


def test_the_former_config_names_of_the_draws_are_deprecated_aliases(uncertain_raw):
    """Config.A_true, mismatch_relative and switching_random (docs/api.md before the draws
    moved to build) still give what build draws, with a DeprecationWarning."""
    raw = short_uncertain(uncertain_raw)
    raw["plant"]["mismatch"] = {"relative": 0.1}
    cfg = validate(raw)
    exp = build(cfg)
    with pytest.warns(DeprecationWarning):
        assert np.array_equal(cfg.A_true, exp.A_true)
    with pytest.warns(DeprecationWarning):
        assert np.array_equal(cfg.mismatch_relative, exp.mismatch_relative)
    with pytest.warns(DeprecationWarning):
        assert cfg.switching_random == exp.switching_random
