"""The real CLI (typer's CliRunner): a run, --set, validate, info, and every class of bad config."""


from __future__ import annotations

import copy
import json

import h5py
import numpy as np
import pytest
import yaml
from conftest import PAPER_CONFIG, linear_raw, random_multimodel, write
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


def _bad(paper_raw, path, value):
    d = copy.deepcopy(paper_raw)
    node = d
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last = keys[-1]
    if value is _DELETE:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return d


_DELETE = object()


RNG = np.random.default_rng(3)


_A, _B = random_multimodel(RNG, 3, 2, 2)


BAD = {
    "unknown key": ("mpc.Nq", 5, "mpc.Nq"),
    "unknown top-level key": ("simulations", {}, "simulations"),
    "missing key": ("mpc.Np", _DELETE, "mpc.Np"),
    "wrong shape x0": ("x0", [0.1, 0.2], "x0"),
    "wrong type": ("mpc.Ts", "fast", "mpc.Ts"),
    "Np < 1": ("mpc.Np", 0, "mpc.Np"),
    "step >= Ts": ("simulation.step", 15.0, "simulation.step"),
    "step not dividing Ts": ("simulation.step", 0.0007, "simulation.step"),
    "R not positive definite": ("mpc.R", [[0.01, 0], [0, -0.01]], "mpc.R"),
    "R wrong size": ("mpc.R", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "mpc.R"),
    "Q not symmetric": ("mpc.Q", [[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "mpc.Q"),
    "model index out of range": ("switching.models", [1, 3, 2, 4, 5], "switching.models[4]"),
    "model index zero": ("switching.models", [0, 3, 2, 4, 1], "switching.models[0]"),
    "switching not increasing": ("switching.times", [0, 150, 100, 450, 600], "switching.times[2]"),
    "bad expression": ("disturbance.expr", ["0.2*sin(t", "0"], "disturbance.expr[0]"),
    "unsafe expression": ("disturbance.expr", ["__import__('os').system('true')", "0"],
                          "disturbance.expr[0]"),
    "attribute expression": ("disturbance.expr", ["t.real", "0"], "disturbance.expr[0]"),
    "huge exponent": ("disturbance.expr", ["9**9**9", "0"], "disturbance.expr[0]"),
    "unknown function": ("disturbance.expr", ["erf(t)", "0"], "disturbance.expr[0]"),
    "wrong number of expressions": ("disturbance.expr", ["t"], "disturbance.expr"),
    "bounds lower > upper": ("mpc.u_bounds", {"lower": [1, 0], "upper": [0, 1]},
                             "mpc.u_bounds.lower[0]"),
    "per-model bounds lower > upper": ("mpc.x_bounds.1", {"lower": [0.1] * 4, "upper": [0] * 4},
                                       "mpc.x_bounds[1].lower[0]"),
    "wrong number of boxes": ("mpc.x_bounds", [{"lower": [0] * 4, "upper": [1] * 4}] * 3,
                              "mpc.x_bounds"),
    "nan": ("mpc.Ts", float("nan"), "mpc.Ts"),
    "bad enum": ("mpc.cost_discretization", "trapezoid", "mpc.cost_discretization"),
    "bad terminal": ("mpc.terminal", "lyapunov", "mpc.terminal"),
    "bad scenario cost": ("controller", {"kind": "multistage", "scenario_cost": "median"},
                          "controller.scenario_cost"),
    "negative gamma": ("disturbance.gamma", -1, "disturbance.gamma"),
    "bad plant kind": ("plant.kind", "pendulum", "plant.kind"),
    "missing operating points": ("plant.operating_points", _DELETE, "plant.operating_points"),
}


ALIAS_BOMB = "".join(
    [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}" if i else "1"] * 10) + "]\n" for i in range(8)]
)


def test_run_writes_the_run_directory(tmp_path, small_paper):
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(out)])
    assert res.exit_code == 0, res.output
    for f in ("config.yaml", "traces.h5", "summary.json", "fig1.png", "fig2.png", "fig3.png",
              "fig4.png"):
        assert (out / f).is_file(), f
    assert not (out / "traces.h5.partial").exists()
    summary = json.loads((out / "summary.json").read_text())
    for key in ("ise", "final_norm_x", "max_abs_s", "max_state_violation", "status_counts",
                "wall_time"):
        assert key in summary
    assert summary["status_counts"]["softened"] >= 1  # x0 outside models 3/4 boxes
    assert summary["samples"] == 3
    with h5py.File(out / "traces.h5") as f:
        assert f.attrs["complete"]
        for k in ("t", "x", "u", "u0", "u1", "s", "phi", "alpha"):
            assert k in f
        g = f["mpc"]
        for k in ("t", "x", "u0", "mu", "J", "J_models", "status", "slack", "iterations",
                  "solve_time"):
            assert g[k].shape[0] == 3, k
        assert np.allclose(g.attrs["u0_lower"], [-0.52, -0.64])
        mu = g["mu"][()]
        assert np.all(mu >= 0) and np.allclose(mu.sum(axis=1), 1)
        assert yaml.safe_load(f.attrs["config"])["name"] == "four_tank_paper"
        assert f.attrs["mmctl_version"]
        status = [s.decode() for s in g["status"][()]]
        assert status[0] == "softened"
    # the resolved config is itself a valid config that reproduces the run
    again = runner.invoke(app, ["validate", str(out / "config.yaml")])
    assert again.exit_code == 0, again.output


def test_run_without_out_creates_fresh_folder(tmp_path, small_paper, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r1 = runner.invoke(app, ["run", str(small_paper), "--no-plots"])
    r2 = runner.invoke(app, ["run", str(small_paper), "--no-plots"])
    assert r1.exit_code == 0 and r2.exit_code == 0
    runs = sorted(p for p in (tmp_path / "runs").iterdir())
    assert len(runs) == 2 and all((p / "traces.h5").is_file() for p in runs)


def test_set_overrides(tmp_path, small_paper):
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots",
                              "--set", "mpc.Np=3", "--set", "ism.enabled=false",
                              "-s", "switching.models=[2, 2, 2, 2, 2]"])
    # without the ISM the paper's disturbance pushes the state out of model 2's box (x0 is
    # inside it): a true state_constraints_violated, so degraded (docs/status.md)
    assert res.exit_code == 4, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["status_reasons"] == ["state_constraints_violated"]
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["mpc"]["Np"] == 3 and cfg["ism"]["enabled"] is False
    with h5py.File(out / "traces.h5") as f:
        assert f["mpc/U"].shape[1] == 2 * 3
        assert np.all(f["u1"][()] == 0)
        assert set(f["alpha"][()]) == {2}


def test_validate_and_info_on_paper_config():
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG)])
    assert res.exit_code == 0 and "ok" in res.output
    res = runner.invoke(app, ["info", str(PAPER_CONFIG)])
    assert res.exit_code == 0, res.output
    out = res.output
    assert "reduced (n-m)N+m = 10" in out and "full nN = 16" in out
    assert "3.5155" in out
    assert "model 3: OUTSIDE (components [1, 3])" in out
    assert "0.2515" in out


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_config_exits_2_with_one_line_naming_the_key(tmp_path, paper_raw, case):
    path, value, key = BAD[case]
    d = _bad(paper_raw, path, value)
    p = write(tmp_path, d)
    for cmd in ("validate", "run", "info"):
        res = runner.invoke(app, [cmd, str(p), "--out", str(tmp_path / "o")] if cmd == "run"
                            else [cmd, str(p)])
        assert res.exit_code == 2, (cmd, res.output)
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        assert len(lines) == 1, res.output
        assert "Traceback" not in res.output
        assert f" {key}:" in lines[0], lines[0]
    assert not (tmp_path / "o" / "traces.h5").exists()


def test_empty_u0_box_is_named(tmp_path, paper_raw):
    # per-model boxes that are each fine but whose intersection is empty
    d = _bad(paper_raw, "mpc.u0_bounds", [{"lower": [0.5, 0], "upper": [0.6, 0.1]},
                                          {"lower": [0.7, 0], "upper": [0.8, 0.1]}] + [{}] * 2)
    res = runner.invoke(app, ["validate", str(write(tmp_path, d))])
    assert res.exit_code == 2 and "mpc.u0_bounds:" in res.output and "non-empty" in res.output
    # and U0 derived by (11) from a box narrower than 2 beta_max
    d = _bad(paper_raw, "mpc.u0_bounds", _DELETE)
    d["mpc"]["u_bounds"] = {"lower": [-0.5, -0.5], "upper": [0.5, 0.5]}
    res = runner.invoke(app, ["validate", str(write(tmp_path, d))])
    assert res.exit_code == 2 and "mpc.u_bounds:" in res.output


def test_B_not_full_column_rank(tmp_path):
    B = np.array([[1.0, 2.0], [2.0, 4.0], [0.0, 0.0]])
    res = runner.invoke(app, ["validate", str(write(tmp_path, linear_raw(_A, B)))])
    assert res.exit_code == 2
    assert "plant.B:" in res.output and "full column rank" in res.output


def test_A_wrong_shape(tmp_path):
    res = runner.invoke(app, ["validate", str(write(tmp_path, linear_raw(_A[:, :, :2], _B)))])
    assert res.exit_code == 2 and "plant.A:" in res.output


@pytest.mark.parametrize("text", ["name: [unclosed", "just a string", "- a\n- list", "",
                                  "a: 1\na: 2", "!!python/object/apply:os.system ['true']"])
def test_not_yaml_or_not_a_mapping(tmp_path, text):
    res = runner.invoke(app, ["validate", str(write(tmp_path, text))])
    assert res.exit_code == 2, res.output
    assert "<file>:" in res.output and "Traceback" not in res.output


def test_missing_file(tmp_path):
    res = runner.invoke(app, ["validate", str(tmp_path / "nope.yaml")])
    assert res.exit_code == 2 and "nope.yaml" in res.output


@pytest.mark.parametrize(("setting", "key"), [("mpc.Np", "--set"), ("=3", "--set"),
                                              ("x0.7=1", "x0.7"), ("mpc.Np=[", "mpc.Np")])
def test_bad_set(tmp_path, small_paper, setting, key):
    res = runner.invoke(app, ["validate", str(small_paper), "--set", setting])
    assert res.exit_code == 2 and f"{key}:" in res.output, res.output


def test_linear_plant_run(tmp_path):
    d = linear_raw(_A, _B)
    d["disturbance"] = {"expr": ["0.1*sin(3*t)", "0.05"], "delta": 0.2}
    d["switching"] = {"times": [0, 1.0], "models": [1, 2]}
    d["mpc"]["x_bounds"] = {"lower": -2, "upper": 2}
    d["mpc"]["u_bounds"] = {"lower": [-5, -5], "upper": [5, 5]}
    out = tmp_path / "lin"
    res = runner.invoke(app, ["run", str(write(tmp_path, d)), "--out", str(out)])
    assert res.exit_code == 0, res.output
    with h5py.File(out / "traces.h5") as f:
        assert np.allclose(f["mpc"].attrs["u0_lower"], [-3, -3])  # (11): -5 + beta_max
        assert set(f["alpha"][()]) == {1, 2}


@pytest.mark.parametrize(
    ("text_or_patch", "key"),
    [
        (ALIAS_BOMB, "<file>:"),
        ({"mpc.Q": [[1e308, 1e308, 0, 0], [1e308, 1e308, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "mpc.Q:"),
        ({"disturbance.expr": ["1" + "0" * 400, "0"]}, "disturbance.expr[0]:"),
        ({"mpc.x_bounds": {"lower": [float("inf")] * 4, "upper": [1] * 4}}, "mpc.x_bounds.lower:"),
        ({"mpc.u_bounds": {"lower": [0, 0], "upper": [float("-inf"), 1]}}, "mpc.u_bounds.upper:"),
    ],
)
def test_pathological_inputs_are_clean_errors(tmp_path, paper_raw, text_or_patch, key):
    if isinstance(text_or_patch, str):
        p = write(tmp_path, text_or_patch)
    else:
        d = copy.deepcopy(paper_raw)
        for k, v in text_or_patch.items():
            sec, name = k.split(".")
            d[sec][name] = v
        p = write(tmp_path, d)
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 2, res.output
    assert key in res.output and len(res.output.strip().splitlines()) == 1


def test_set_with_a_non_ascii_digit_index(tmp_path, small_paper):
    res = runner.invoke(app, ["validate", str(small_paper), "--set", "x0.\u00b2=1"])
    assert res.exit_code == 2 and "x0.\u00b2:" in res.output
