"""x0 against the unstable modes the loop meets (``x0-unrecoverable``): the region x0 can be
brought back from, checked against an LP, vertex enumeration and bang-bang simulation; with the
ISM the sliding dynamics meet U0, not U."""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
from conftest import PAPER_CONFIG, linear_raw, random_multimodel, write
from scipy.linalg import expm
from scipy.optimize import linprog
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import validate
from mmctl.core.modes import max_abs_image, unstable_modes
from mmctl.diagnostics import diagnose

runner = CliRunner()


UNRECOVERABLE = {
    "name": "repro_ok_unstable",
    "plant": {"kind": "linear", "A": [[[1.0]], [[1.2]]], "B": [[1.0]]},
    "x0": [1.0],
    "controller": {"kind": "minmax"},
    "mpc": {"Np": 5, "Ts": 0.1, "Q": 1.0, "R": 0.1, "x_bounds": {"lower": -2, "upper": 2},
            "u_bounds": {"lower": -0.1, "upper": 0.1}},
    "simulation": {"duration": 10.0, "step": 0.01, "record_every": 1},
}


def codes(d: dict) -> list[str]:
    return [f.code for f in diagnose(validate(d)).findings]


def _null_controllable(A, B, x0, lo, hi, Ts=0.05, K=120) -> bool:
    """An LP that knows nothing of eigenvectors: is there a ZOH input u_k in [lo, hi]
    (k < K) with x_K = 0 for x' = A x + B u, x(0) = x0?"""
    n, m = B.shape
    M = expm(np.block([[A, B], [np.zeros((m, n + m))]]) * Ts)
    Ad, Bd = M[:n, :n], M[:n, n:]
    cols = [np.linalg.matrix_power(Ad, K - 1 - k) @ Bd for k in range(K)]
    res = linprog(np.zeros(m * K), A_eq=np.hstack(cols),
                  b_eq=-np.linalg.matrix_power(Ad, K) @ x0,
                  bounds=[(lo[i], hi[i]) for _ in range(K) for i in range(m)], method="highs")
    return res.status == 0


def test_x0_on_an_unstable_mode_beyond_the_input_box_warns_and_strict_refuses(tmp_path):
    # no switching: model 1 (lambda = 1) is the one the run meets; |w'x0| = 1 >= 0.1 / 1
    p = write(tmp_path, UNRECOVERABLE)
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 0, res.output
    [ln] = [ln for ln in res.output.splitlines() if "[x0-unrecoverable]" in ln]
    assert ln.startswith("warning: x0: ") and "under model 1:" in ln and "lambda = 1:" in ln
    assert "A^1" in ln and f"= {0.1:.4g} " in ln and "|w'x0| = 1 " in ln
    res = runner.invoke(app, ["validate", str(p), "--strict"])
    assert res.exit_code == 2 and "ok (" not in res.output
    res = runner.invoke(app, ["info", str(p)])
    assert res.exit_code == 0
    assert res.output.count("x0 recoverable NO") == 2, res.output
    assert "x0 recoverable NO (model never active in this run)" in res.output
    assert f"below {0.1 / 1.2:.4g} (what the inputs" in res.output


@pytest.mark.parametrize(("models", "warned"), [([2, 1], 2), ([1, 2], 1)])
def test_the_model_active_at_t0_is_the_one_x0_meets(tmp_path, models, warned):
    d = copy.deepcopy(UNRECOVERABLE)
    d["switching"] = {"times": [0.0, 5.0], "models": models}
    p = write(tmp_path, d)
    res = runner.invoke(app, ["validate", str(p)])
    [ln] = [ln for ln in res.output.splitlines() if "[x0-unrecoverable]" in ln]
    lam = {1: "1", 2: "1.2"}[warned]
    assert f"under model {warned}:" in ln and f"lambda = {lam}:" in ln
    assert f"model {warned} is active from t = 0" in ln
    res = runner.invoke(app, ["info", str(p)])
    assert "(model active from t = 5 s: it meets x(t) there, not x0)" in res.output


def test_battery_a_warned_mode_never_comes_back():
    """Seeded random unstable systems without ISM and without disturbance: whenever the linter
    warns, the run's |w'x| never drops below |w'x0| (the mode cannot be brought back), and the
    final |x| exceeds |x0|; a warning is never a false alarm."""
    import mmctl

    warned = 0
    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        n = int(rng.integers(2, 5))
        A, B = random_multimodel(rng, n, 1, 2, unstable=float(rng.uniform(1.5, 4.0)))
        d = linear_raw(A, B, controller={"kind": "minmax"})
        d.pop("ism")
        d["x0"] = rng.uniform(-2, 2, n).tolist()
        d["mpc"]["u_bounds"] = {"lower": -float(rng.uniform(0.2, 2)),
                                "upper": float(rng.uniform(0.2, 2))}
        d["simulation"] = {"duration": 10.0, "step": 0.01, "record_every": 1}
        cfg = validate(d)
        dg = diagnose(cfg)
        bad = [ck for ck in dg.mode_checks if not ck.recoverable and ck.active_from == 0]
        assert bool(bad) == ("x0-unrecoverable" in {f.code for f in dg.findings})
        if not bad:
            continue
        warned += 1
        x = np.asarray(mmctl.simulate(cfg).trace.data["x"])
        [md] = [md for md in unstable_modes(A[0], B, cfg.u0_lower, cfg.u0_upper)
                if md.eigenvalue == bad[0].eigenvalue]
        z = np.abs(x @ md.w)
        assert z.min() >= md.coordinate(cfg.x0) * (1 - 1e-9), seed
        assert np.linalg.norm(x[-1]) > np.linalg.norm(cfg.x0), seed
    assert warned >= 4  # the battery exercises the warning


def test_the_boundary_is_not_recoverable_and_just_inside_is():
    # lambda = 2, |u| <= 0.5: radius 0.25 exactly in floating point
    d = copy.deepcopy(UNRECOVERABLE)
    d["plant"]["A"] = [[[2.0]]]
    d["mpc"]["u_bounds"] = {"lower": -0.5, "upper": 0.5}
    for x0, warned in ((0.25, True), (-0.25, True), (0.2499, False), (0.0, False)):
        d["x0"] = [x0]
        dg = diagnose(validate(d))
        assert ("x0-unrecoverable" in [f.code for f in dg.findings]) is warned, x0
        [ck] = dg.mode_checks
        assert ck.radius == 0.25 and ck.recoverable is not warned


def test_bang_bang_simulation_agrees_with_the_region():
    # z' = 1.2 z + u, |u| <= 0.1, the best input u = -0.1 sign(z): below 0.1/1.2 it reaches 0,
    # from the boundary on it grows (independent of the modal formula: plain Euler)
    lam, umax, dt = 1.2, 0.1, 1e-4
    [md] = unstable_modes(np.array([[lam]]), np.array([[1.0]]), np.array([-umax]),
                          np.array([umax]))

    def final(z0: float) -> float:
        z = z0
        for _ in range(200_000):
            z += dt * (lam * z - umax * np.sign(z))
            if abs(z) < 1e-9 or abs(z) > 10:
                break
        return abs(z)

    r = md.radius_at(np.array([1.0]))
    assert r == pytest.approx(umax / lam)
    assert final(0.98 * r) < 1e-3 and final(-0.98 * r) < 1e-3
    assert final(1.001 * r) > 1.0 and final(-1.001 * r) > 1.0
    assert md.recoverable_from(np.array([0.98 * r]))
    assert not md.recoverable_from(np.array([1.001 * r]))
    assert not md.recoverable_from(np.array([-1.001 * r]))


@pytest.mark.parametrize("seed", range(6))
def test_max_abs_image_equals_vertex_enumeration_and_lp(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 6))
    lo = -rng.uniform(0.1, 2.0, m)
    hi = rng.uniform(-0.05, 2.0, m)
    hi = np.maximum(hi, lo + 0.05)
    c = rng.standard_normal(m) + 1j * rng.standard_normal(m)
    verts = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    assert max_abs_image(c, lo, hi) == pytest.approx(np.abs(verts @ c).max(), rel=1e-12)
    cr = c.real  # a real mode: max |c^T u| by two LPs
    top = -linprog(-cr, bounds=list(zip(lo, hi, strict=True))).fun
    bot = linprog(cr, bounds=list(zip(lo, hi, strict=True))).fun
    assert max_abs_image(cr, lo, hi) == pytest.approx(max(top, -bot), rel=1e-9, abs=1e-12)
    assert max_abs_image(c, lo, np.append(hi[:-1], np.inf)) == np.inf


@pytest.mark.parametrize(("Ts", "K"), [(0.05, 120), (0.5, 30)])
def test_real_mode_region_against_an_lp(Ts, K):
    # one unstable real mode (lambda = 1) and one stable, non-normal, one input in an
    # asymmetric box: the region is [-up, down] / lambda in z = w'x, one bound per side
    A = np.array([[1.0, 0.0], [3.0, -2.0]])
    B = np.array([[1.0], [0.5]])
    lo, hi = np.array([-0.4]), np.array([0.7])
    [md] = unstable_modes(A, B, lo, hi)
    assert md.eigenvalue == pytest.approx(1.0) and md.real
    w = md.w
    direction = w / (w @ w)  # w^T direction = 1
    c = float(B[:, 0] @ w)
    assert sorted([md.up, md.down]) == pytest.approx([0.4 * abs(c), 0.7 * abs(c)])
    for side in (1.0, -1.0):
        r = md.radius_at(side * direction)
        for scale, feasible in ((0.9, True), (1.02, False)):
            x0 = side * scale * r * direction
            assert md.recoverable_from(x0) is feasible
            # the sampled system (u held over Ts, as the run holds u0) has the same region
            assert _null_controllable(A, B, x0, lo, hi, Ts, K) is feasible, (side, scale)
    # beyond the boundary no horizon helps (the LP is not limited by K)
    x0 = 1.02 * md.radius_at(direction) * direction
    assert not _null_controllable(A, B, x0, lo, hi, Ts, 2 * K)


def test_complex_pair_warning_is_never_a_false_alarm():
    # lambda = 0.5 +- 2j, two inputs in a box: beyond the disc the LP finds no input
    A = np.array([[0.5, 2.0], [-2.0, 0.5]])
    B = np.array([[1.0, 0.3], [0.2, 1.0]])
    lo, hi = np.array([-0.3, -0.2]), np.array([0.4, 0.25])
    [md] = unstable_modes(A, B, lo, hi)
    assert md.eigenvalue.real == pytest.approx(0.5) and abs(md.eigenvalue.imag) == pytest.approx(2)
    rng = np.random.default_rng(3)
    r = md.radius_at(np.ones(2))
    assert md.up == md.down and r == pytest.approx(md.up / 0.5)
    for _ in range(3):
        v = rng.standard_normal(2)
        x0 = v / abs(md.w @ v) * r * 1.02
        assert not md.recoverable_from(x0)
        assert not _null_controllable(A, B, x0, lo, hi, Ts=0.02, K=300)
    # well inside (a tenth of the radius) the LP brings it back, and nothing is flagged
    x0 = v / abs(md.w @ v) * r * 0.1
    assert md.recoverable_from(x0) and _null_controllable(A, B, x0, lo, hi, Ts=0.02, K=300)
    d = linear_raw(A[None], B, controller={"kind": "minmax"})
    d["mpc"]["u_bounds"] = {"lower": lo.tolist(), "upper": hi.tolist()}
    d["x0"] = (v / abs(md.w @ v) * r * 1.02).tolist()
    assert "x0-unrecoverable" in codes(d)
    d["x0"] = x0.tolist()
    assert "x0-unrecoverable" not in codes(d)


def test_with_the_ism_the_sliding_dynamics_meet_u0_not_u():
    # Abar = (I - B B+) A = [[0, 0], [1, 0.5]]: unstable 0.5, w = (2, 1)/sqrt5, w'B = 2/sqrt5
    A = np.array([[[-3.0, -1.0], [1.0, 0.5]]])
    B = np.array([[1.0], [0.0]])
    d = linear_raw(A, B)
    bmax = 2.0
    d["ism"] = {"enabled": True, "gain": 10.0, "offset": 0.3, "beta_max": bmax}
    d["mpc"]["u_bounds"] = {"lower": -3.0, "upper": 3.0}  # U0 = [-1, 1] by (11)
    w = np.array([2.0, 1.0]) / np.sqrt(5)
    r_u0, r_u = 1.0 * (2 / np.sqrt(5)) / 0.5, 3.0 * (2 / np.sqrt(5)) / 0.5
    x0 = 0.5 * (r_u0 + r_u) * w  # |w'x0| between the two radii
    d["x0"] = x0.tolist()
    dg = diagnose(validate(d))
    sliding = [ck for ck in dg.mode_checks if ck.view == "sliding"]
    assert len(sliding) == 1 and sliding[0].radius == pytest.approx(r_u0)
    assert not sliding[0].recoverable
    [f] = [f for f in dg.findings if f.code == "x0-unrecoverable"]
    assert "Abar^1" in f.message and "U0 (mpc.u_bounds)" in f.message
    # the plant's own unstable mode (lambda = 0.186) with u = u0 + u1 is checked too: it is
    # recoverable with u1's help, but in sliding mode u1 cancels B+ A x and only U0 is left
    plant = [ck for ck in dg.mode_checks if ck.view == "plant"]
    assert plant and all(ck.recoverable for ck in plant)
    # closer in, the sliding dynamics can bring it back with U0: no warning
    d["x0"] = (0.9 * r_u0 * w).tolist()
    assert "x0-unrecoverable" not in codes(d)


def test_ism_plant_view_when_u1_cannot_help():
    # scalar A = 1.2 with the ISM: Abar = 0, but u0 + u1 in [-0.1, 0.1] cannot stop x0 = 1
    d = copy.deepcopy(UNRECOVERABLE)
    d["plant"]["A"] = [[[1.2]]]
    d["controller"] = {"kind": "ism_minmax"}
    d["ism"] = {"enabled": True, "gain": 1.5, "offset": 0.01, "beta_max": 0.05}
    dg = diagnose(validate(d))
    [f] = [f for f in dg.findings if f.code == "x0-unrecoverable"]
    assert "A^1 (the plant)" in f.message and "beta_max = 0.05" in f.message
    assert "sliding mode" in f.message
    assert [ck.view for ck in dg.mode_checks] == ["plant"]


@pytest.mark.parametrize("path", ["four_tank.yaml", "four_tank_uncertain.yaml",
                                  "four_tank_nonlinear.yaml"])
def test_paper_configs_meet_no_unstable_mode(path):
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG.parent / path)])
    assert res.exit_code == 0 and "[x0-unrecoverable]" not in res.output, res.output
    res = runner.invoke(app, ["info", str(PAPER_CONFIG.parent / path)])
    assert "unstable modes the loop meets: none" in res.output
