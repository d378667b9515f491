"""plant.kind: equations (issue 21, part 1): exact Jacobians, equilibria, errors, the
simulated plant and its agreement with the built-in four-tank."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

import mmctl
from mmctl.core.disturbance import Scope, parse_expression
from mmctl.core.symbolic import derivative, evaluate
from mmctl.errors import ConfigError, ExpressionError

ROOT = Path(__file__).resolve().parents[2]

# Johansson (2000), the quadruple-tank process: Table 1 and the two points P-, P+ (here with
# P+ sharing P-'s k and gamma: one B for all models; per-model B is issue 21 part 2)
PARAMS = {"A1": 28.0, "A2": 32.0, "A3": 28.0, "A4": 32.0, "a1": 0.071, "a2": 0.057,
          "a3": 0.071, "a4": 0.057, "g": 981.0, "k1": 3.33, "k2": 3.35, "gamma1": 0.7,
          "gamma2": 0.6}
F = ["-a1/A1*sqrt(2*g*h1) + a3/A1*sqrt(2*g*h3) + gamma1*k1/A1*v1",
     "-a2/A2*sqrt(2*g*h2) + a4/A2*sqrt(2*g*h4) + gamma2*k2/A2*v2",
     "-a3/A3*sqrt(2*g*h3) + (1-gamma2)*k2/A3*v2",
     "-a4/A4*sqrt(2*g*h4) + (1-gamma1)*k1/A4*v1"]
POINTS = [{"name": "P-", "x": [12.4, 12.7, 1.8, 1.4], "u": [3.0, 3.0]},
          {"name": "P+", "x": [12.6, 13.0, 4.8, 4.9], "u": [3.15, 3.15]}]


def quadruple(**plant) -> dict:
    cfg = {
        "name": "quadruple",
        "plant": {"kind": "equations",
                  "states": [{"name": f"h{i}", "unit": "cm"} for i in range(1, 5)],
                  "inputs": [{"name": "v1", "unit": "V"}, {"name": "v2", "unit": "V"}],
                  "params": dict(PARAMS), "f": list(F), "operating_points": copy.deepcopy(POINTS)},
        "x0": [1.0, 1.0, 0.5, 0.5],
        "controller": {"kind": "minmax"},
        "mpc": {"Np": 4, "Ts": 1.0},
        "simulation": {"duration": 4.0, "step": 0.01},
    }
    cfg["plant"].update(plant)
    return cfg


def johansson_jacobian(p: dict, h: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """A, B of Johansson's linearisation (his eq. (2)-(3)), written out by hand:
    T_i = A_i / a_i sqrt(2 h_i / g), A = [[-1/T1, 0, A3/(A1 T3), 0], [0, -1/T2, 0,
    A4/(A2 T4)], [0, 0, -1/T3, 0], [0, 0, 0, -1/T4]], B = [[g1 k1/A1, 0], [0, g2 k2/A2],
    [0, (1-g2) k2/A3], [(1-g1) k1/A4, 0]]."""
    Ai = [p["A1"], p["A2"], p["A3"], p["A4"]]
    ai = [p["a1"], p["a2"], p["a3"], p["a4"]]
    T = [Ai[i] / ai[i] * math.sqrt(2 * h[i] / p["g"]) for i in range(4)]
    A = np.array([[-1 / T[0], 0, Ai[2] / (Ai[0] * T[2]), 0],
                  [0, -1 / T[1], 0, Ai[3] / (Ai[1] * T[3])],
                  [0, 0, -1 / T[2], 0],
                  [0, 0, 0, -1 / T[3]]])
    g1, g2, k1, k2 = p["gamma1"], p["gamma2"], p["k1"], p["k2"]
    B = np.array([[g1 * k1 / Ai[0], 0], [0, g2 * k2 / Ai[1]], [0, (1 - g2) * k2 / Ai[2]],
                  [(1 - g1) * k1 / Ai[3], 0]])
    return A, B


def config_error(cfg: dict) -> ConfigError:
    with pytest.raises(ConfigError) as exc:
        mmctl.load_config(cfg)
    return exc.value


# ---- the Jacobians ---------------------------------------------------------------------------
def test_jacobians_equal_johanssons_hand_derived_ones():
    info = mmctl.info(quadruple())
    assert [m["name"] for m in info["models"]] == ["P-", "P+"]
    for model, point in zip(info["models"], POINTS, strict=True):
        A, B = johansson_jacobian(PARAMS, point["x"])
        np.testing.assert_allclose(model["A"], A, rtol=0, atol=1e-10 * np.abs(A).max())
        np.testing.assert_allclose(model["B"], B, rtol=0, atol=1e-10 * np.abs(B).max())
        assert model["x_op"] == point["x"] and model["u_op"] == point["u"]


def test_point_params_override_and_per_model_b_is_refused_naming_the_points():
    cfg = quadruple()
    cfg["plant"]["operating_points"][1]["params"] = {"k1": 3.14, "k2": 3.29, "gamma1": 0.43,
                                                     "gamma2": 0.34}
    err = config_error(cfg)
    assert err.key == "plant.operating_points"
    text = str(err)
    assert "not supported yet" in text and "P+" in text and "P-" in text
    _, B1 = johansson_jacobian(PARAMS, POINTS[0]["x"])
    _, B2 = johansson_jacobian({**PARAMS, "k1": 3.14, "k2": 3.29, "gamma1": 0.43,
                                "gamma2": 0.34}, POINTS[1]["x"])
    assert f"{np.abs(B2 - B1).max():.4g}" in text  # the largest difference, named
    # an override that keeps B (only the outlet area of tank 1 changes) linearises with it
    cfg = quadruple()
    cfg["plant"]["operating_points"][1]["params"] = {"a1": 0.08}
    A, _ = johansson_jacobian({**PARAMS, "a1": 0.08}, POINTS[1]["x"])
    got = np.array(mmctl.info(cfg)["models"][1]["A"])
    np.testing.assert_allclose(got, A, rtol=0, atol=1e-10 * np.abs(A).max())


def _random_polynomial(rng: np.random.Generator, n: int, m: int) -> tuple[list[str], list[str]]:
    names = [f"s{i}" for i in range(n)] + [f"w{j}" for j in range(m)]
    exprs = []
    for _ in range(n):
        terms = []
        for _ in range(rng.integers(1, 5)):
            c = round(float(rng.uniform(-2, 2)), 3)
            factors = [f"{names[k]}**{int(rng.integers(1, 4))}" if rng.random() < 0.4
                       else names[k] for k in rng.choice(n + m, size=rng.integers(1, 3))]
            terms.append(f"({c})*" + "*".join(factors))
        exprs.append(" + ".join(terms) + (f" + sin({names[0]})" if rng.random() < 0.3 else ""))
    return names, exprs


@pytest.mark.parametrize("seed", range(25))
def test_random_polynomial_jacobians_match_central_differences_and_sympy(seed):
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 5)), int(rng.integers(1, 3))
    names, exprs = _random_polynomial(rng, n, m)
    scope = Scope(tuple(names), {})
    z = rng.uniform(-1.5, 1.5, n + m)
    sympy = pytest.importorskip("sympy") if seed % 5 == 0 else None
    for text in exprs:
        tree = parse_expression(text, scope=scope).tree
        grad = evaluate([derivative(tree, k) for k in range(n + m)], z)
        h = 1e-6
        for k in range(n + m):
            e = np.zeros(n + m)
            e[k] = h
            fd = (evaluate([tree], z + e)[0] - evaluate([tree], z - e)[0]) / (2 * h)
            assert abs(grad[k] - fd) <= 1e-5 * max(1.0, abs(fd)), (text, names[k])
        if sympy is not None:  # an independent symbolic derivative of the same text
            syms = sympy.symbols(names)
            expr = sympy.sympify(text, locals=dict(zip(names, syms, strict=True)))
            for k, s in enumerate(syms):
                want = float(sympy.diff(expr, s).subs(dict(zip(syms, z, strict=True))))
                assert abs(grad[k] - want) <= 1e-10 * max(1.0, abs(want)), (text, names[k])


def test_derivative_rules_of_every_function():
    scope = Scope(("y",), {})
    y = 0.7
    cases = {"sin(y)": math.cos(y), "cos(y)": -math.sin(y), "tan(y)": 1 / math.cos(y) ** 2,
             "exp(2*y)": 2 * math.exp(2 * y), "log(y)": 1 / y, "sqrt(y)": 0.5 / math.sqrt(y),
             "abs(-3*y)": 3.0, "tanh(y)": 1 - math.tanh(y) ** 2, "y**-2": -2 * y ** -3,
             "1/y": -1 / y ** 2, "y/(1+y)": 1 / (1 + y) ** 2, "4": 0.0}
    for text, want in cases.items():
        tree = parse_expression(text, scope=scope).tree
        assert evaluate([derivative(tree, 0)], np.array([y]))[0] == pytest.approx(want,
                                                                                  rel=1e-14)


# ---- equilibria and their finding ------------------------------------------------------------
def test_residual_is_a_validate_finding_and_solve_x_finds_the_equilibrium():
    findings = mmctl.validate(quadruple())
    eq = [f for f in findings if f.code == "plant-equilibrium"]
    assert [f.key for f in eq] == ["plant.operating_points[0]", "plant.operating_points[1]"]
    assert all(f.severity == "warning" for f in eq)
    cfg = quadruple()
    for p in cfg["plant"]["operating_points"]:
        p["solve"] = "x"
    info = mmctl.info(cfg)
    assert not [f for f in info["findings"] if f["code"] == "plant-equilibrium"]
    p = PARAMS
    for model in info["models"]:
        # the closed form of the equilibrium (a_i sqrt(2 g h_i) = inflow_i), by hand
        v1, v2 = model["u_op"]
        f3 = (1 - p["gamma2"]) * p["k2"] * v2
        f4 = (1 - p["gamma1"]) * p["k1"] * v1
        flows = [p["gamma1"] * p["k1"] * v1 + f3, p["gamma2"] * p["k2"] * v2 + f4, f3, f4]
        a = [p["a1"], p["a2"], p["a3"], p["a4"]]
        h = [(flows[i] / a[i]) ** 2 / (2 * p["g"]) for i in range(4)]
        np.testing.assert_allclose(model["x_op"], h, rtol=1e-10)
        assert model["residual"] < 1e-9
        A, _ = johansson_jacobian(p, h)
        np.testing.assert_allclose(model["A"], A, rtol=0, atol=1e-10 * np.abs(A).max())


# ---- bad input: one line naming the key ------------------------------------------------------
@pytest.mark.parametrize("edit, key, words", [
    (lambda c: c["plant"]["f"].__setitem__(2, "-a3/A3*sqrt(2*g*h3) + k9*v2"), "plant.f[2]",
     "unknown name 'k9'"),
    (lambda c: c["plant"]["f"].__setitem__(0, "h1*t"), "plant.f[0]", "unknown name 't'"),
    (lambda c: c["plant"]["f"].__setitem__(0, "__import__('os')"), "plant.f[0]", "function"),
    (lambda c: c["plant"]["f"].pop(), "plant.f", "4 expressions"),
    (lambda c: c["plant"]["operating_points"][1].__setitem__("x", [1.0, 2.0]),
     "plant.operating_points[1].x", "4 numbers"),
    (lambda c: c["plant"]["operating_points"][0].__setitem__("u", [1.0]),
     "plant.operating_points[0].u", "2 numbers"),
    (lambda c: c["plant"]["operating_points"][0].__setitem__("x", [0.0, 12.7, 1.8, 1.4]),
     "plant.operating_points[0]", "d f[0] / d h1"),
    (lambda c: c["plant"]["operating_points"][0].__setitem__("x", [-1.0, 12.7, 1.8, 1.4]),
     "plant.operating_points[0].x", "f is finite"),
    (lambda c: c["plant"]["operating_points"][0].__setitem__("params", {"zz": 1.0}),
     "plant.operating_points[0].params.zz", "declared in plant.params"),
    (lambda c: c["plant"]["states"][1].__setitem__("name", "h1"), "plant.states[1].name",
     "not already used"),
    (lambda c: c["plant"]["inputs"][0].__setitem__("name", "sqrt"), "plant.inputs[0].name",
     "an identifier"),
    (lambda c: c["plant"]["operating_points"][0].__setitem__("what", 1),
     "plant.operating_points[0].what", "known key"),
    (lambda c: c["plant"].pop("f"), "plant.f", "required for equations"),
    (lambda c: c["plant"].__setitem__("A", [[1.0]]), "plant.A", "plant.kind: linear"),
    (lambda c: c["plant"].__setitem__("reference", 1), "plant.reference", "nonlinear"),
])
def test_bad_input_is_one_config_error_naming_the_key(edit, key, words):
    cfg = quadruple()
    edit(cfg)
    err = config_error(cfg)
    assert err.key == key, str(err)
    assert words in str(err) and "\n" not in str(err)


def test_no_root_is_a_config_error_on_solve():
    cfg = quadruple()
    cfg["plant"]["f"][0] = "1 + h1**2 + v1*0"  # f_1 > 0 everywhere: no equilibrium
    cfg["plant"]["operating_points"][0]["solve"] = "x"
    assert config_error(cfg).key == "plant.operating_points[0].solve"


def test_bad_input_from_the_cli_exits_2_with_one_line(tmp_path):
    from typer.testing import CliRunner

    from mmctl.cli import app

    cfg = quadruple()
    cfg["plant"]["f"][1] = "-a2/A2*sqrt(2*g*h2) + bogus*v2"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(cfg))
    res = CliRunner().invoke(app, ["validate", str(path)])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "plant.f[1]" in lines[0] and "bogus" in lines[0]
    assert "Traceback" not in res.output


def test_the_language_stays_closed_with_a_scope():
    scope = Scope(("h1",), {"k": 2.0})
    for text in ("h1.real", "open('x')", "[h1]", "h1 if h1 else 1", "lambda: 1", "norm(x)",
                 "x1", "h1**h1"):
        with pytest.raises(ExpressionError):
            parse_expression(text, scope=scope)
    assert parse_expression("k*h1 + pi", scope=scope).tree[0] == "bin"


# ---- the simulated plant ---------------------------------------------------------------------
def _nonlinear(duration: float, **over) -> dict:
    cfg = quadruple(simulate="nonlinear", reference=1,
                    inputs=[{"name": "v1", "unit": "V", "lower": 0.0, "upper": 6.0},
                            {"name": "v2", "unit": "V", "lower": 0.0, "upper": 6.0}])
    for p in cfg["plant"]["operating_points"]:
        p["solve"] = "x"
    cfg["simulation"] = {"duration": duration, "step": 0.01}
    cfg["mpc"]["u_bounds"] = {"lower": [-3.0, -3.0], "upper": [3.0, 3.0]}  # u_ref = [3, 3]
    cfg.update(over)
    return cfg


def test_nonlinear_plant_runs_with_names_units_and_saturation():
    res = mmctl.simulate(_nonlinear(4.0))
    assert res.status != "diverged", res.warnings
    tr = res.trace
    assert list(tr.attrs["state_names"]) == ["h1", "h2", "h3", "h4"]
    assert list(tr.attrs["state_units"]) == ["cm"] * 4
    assert list(tr.attrs["input_names"]) == ["v1", "v2"]
    assert tr.attrs["state_unit"] == "cm" and tr.attrs["input_unit"] == "V"
    x_ref = np.asarray(tr.plant_attrs["x_ref"])
    np.testing.assert_allclose(tr.data["x_abs"], x_ref + tr.data["x"], rtol=0, atol=1e-12)
    u_abs = tr.data["u_abs"]
    assert np.all(u_abs >= 0.0) and np.all(u_abs <= 6.0)
    from mmctl.plots.paper import fig1, fig2

    fig = fig1(tr)
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels[:4] == ["h1 [cm]", "h2 [cm]", "h3 [cm]", "h4 [cm]"]
    assert [ax.get_ylabel() for ax in fig2(tr).axes][:2] == ["u₀ v1 [V]", "u₀ v2 [V]"]


def test_sqrt_of_a_negative_level_during_the_run_is_diverged_with_a_warning():
    """A draining tank h' = -sqrt(h) + 0.01 v, its pump held near off: explicit Euler takes
    the level below 0, sqrt gives NaN, and the run stops as diverged (no traceback)."""
    cfg = {
        "name": "drain", "controller": {"kind": "minmax"},
        "plant": {"kind": "equations", "simulate": "nonlinear", "reference": 1,
                  "states": [{"name": "h", "unit": "m"}],
                  "inputs": [{"name": "v", "unit": "V", "lower": 0.0, "upper": 200.0}],
                  "f": ["-sqrt(h) + 0.01*v"],
                  "operating_points": [{"x": [1.0], "u": [100.0]}]},
        "x0": [-0.99],  # h = 0.01
        "mpc": {"Np": 4, "Ts": 1.0, "u_bounds": {"lower": [-100.0], "upper": [-99.9]}},
        "simulation": {"duration": 4.0, "step": 0.01},
    }
    assert mmctl.info(cfg)["models"][0]["residual"] == 0.0
    res = mmctl.simulate(cfg)
    assert res.status == "diverged"
    assert any(w["code"] == "diverged" for w in res.warnings)


def test_x0_where_f_is_not_finite_is_refused():
    cfg = _nonlinear(4.0)
    cfg["x0"] = [-20.0, 1.0, 0.5, 0.5]
    assert config_error(cfg).key == "x0"


def test_u0_box_outside_the_input_limits_is_refused():
    cfg = _nonlinear(4.0)
    cfg["mpc"]["u0_bounds"] = {"lower": [-10.0, -1.0], "upper": [1.0, 1.0]}
    assert config_error(cfg).key == "mpc.u0_bounds"


def _compare(a: mmctl.Result, b: mmctl.Result, pairs, rtol: float) -> None:
    for ka, kb in pairs:
        xa, xb = np.asarray(a.trace.data[ka]), np.asarray(b.trace.data[kb])
        assert xa.shape == xb.shape
        assert np.max(np.abs(xa - xb)) <= rtol * np.max(np.abs(xa)), (ka, kb)


PAIRS = [("x", "x"), ("u", "u"), ("u0", "u0"), ("s", "s"), ("h", "x_abs"), ("q", "u_abs")]


def test_four_tank_from_equations_equals_the_built_in_plant_to_1e9():
    """Without the sliding mode the closed loop is continuous in its data: the two plants (the
    same equations, rounded differently) agree to 1e-9 relative over 2 minutes, 120 000 fine
    steps and 8 MPC samples."""
    over = {"controller.kind": "minmax", "simulation.duration": 120.0}
    a = mmctl.simulate(mmctl.load_config(ROOT / "configs" / "four_tank_nonlinear.yaml", over))
    b = mmctl.simulate(mmctl.load_config(ROOT / "configs" / "four_tank_equations.yaml", over))
    np.testing.assert_allclose(a.trace.mpc["U"], b.trace.mpc["U"], rtol=0,
                               atol=1e-9 * np.abs(a.trace.mpc["U"]).max())
    _compare(a, b, PAIRS, 1e-9)
    assert a.status == b.status


def test_four_tank_from_equations_with_the_ism_stays_within_the_chattering_band():
    """With the ISM, u1 = -beta s/||s|| is discontinuous at s = 0: rounding differences of the
    two plants flip its direction at some fine steps, so the traces agree to the chattering
    band, not to 1e-9: the state within the reach of the ISM over a few fine steps,
    ||B|| 2 beta_max tau each."""
    over = {"simulation.duration": 60.0}
    ca = mmctl.load_config(ROOT / "configs" / "four_tank_nonlinear.yaml", over)
    a = mmctl.simulate(ca)
    b = mmctl.simulate(mmctl.load_config(ROOT / "configs" / "four_tank_equations.yaml", over))
    step = np.linalg.norm(ca.B, 2) * 2 * ca.cfg.ism.beta_max * ca.cfg.simulation.step
    dx = np.abs(np.asarray(a.trace.data["x"]) - np.asarray(b.trace.data["x"])).max()
    assert dx <= 10 * step
    assert np.abs(a.trace.mpc["u0"] - b.trace.mpc["u0"]).max() <= 1e-3
    assert a.status == b.status and a.warnings == b.warnings
