"""mmctl info CONFIG --json and mmctl.info / mmctl.validate (issue 21, part 6), for every plant
kind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import mmctl
from mmctl.cli import app
from mmctl.plants import PLANTS

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = {"four_tank": ROOT / "configs" / "four_tank.yaml",
           "equations": ROOT / "configs" / "four_tank_equations.yaml"}
LINEAR = {
    "name": "lin", "controller": {"kind": "minmax"},
    "plant": {"kind": "linear", "A": [[[0.0, 1.0], [-1.0, -0.5]], [[0.0, 1.0], [-2.0, -0.5]]],
              "B": [[0.0], [1.0]]},
    "x0": [1.0, 0.0], "mpc": {"Np": 4, "Ts": 0.5}, "simulation": {"duration": 2.0, "step": 0.05},
}


def _cli_json(path: Path) -> dict:
    res = CliRunner().invoke(app, ["info", str(path), "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_every_plant_kind_is_covered():
    assert set(PLANTS) == {"linear", *CONFIGS}


@pytest.mark.parametrize("kind", sorted(CONFIGS))
def test_info_json_has_the_models_in_deviation_variables(kind):
    d = _cli_json(CONFIGS[kind])
    cfg = mmctl.load_config(CONFIGS[kind])
    assert (d["n"], d["m"], d["N"]) == (cfg.n, cfg.m, cfg.N)
    assert d["plant_kind"] == kind
    assert len(d["states"]) == cfg.n and len(d["inputs"]) == cfg.m
    assert len(d["models"]) == cfg.N
    for a, model in enumerate(d["models"]):
        assert set(model) == {"name", "x_op", "u_op", "A", "B", "residual"}
        assert np.array_equal(model["A"], cfg.A[a]) and np.array_equal(model["B"], cfg.B)
        assert len(model["x_op"]) == cfg.n and len(model["u_op"]) == cfg.m
        assert model["residual"] >= 0.0
    assert d == mmctl.info(CONFIGS[kind])  # the API gives the same values


def test_four_tank_kinds_agree_on_points_and_residuals():
    """Table I's rows in both kinds: the same x_op, u_op; the residuals of the same equations
    (computed by the four-tank's own rhs and by the expressions) agree to rounding."""
    a, b = _cli_json(CONFIGS["four_tank"]), _cli_json(CONFIGS["equations"])
    for ma, mb in zip(a["models"], b["models"], strict=True):
        assert ma["x_op"] == mb["x_op"] and ma["u_op"] == mb["u_op"]
        assert mb["residual"] == pytest.approx(ma["residual"], rel=1e-9)
        np.testing.assert_allclose(mb["A"], ma["A"], rtol=1e-12)
    assert [s["unit"] for s in b["states"]] == ["m"] * 4
    assert [s["name"] for s in b["inputs"]] == ["qa", "qb"]


def test_linear_plant_defaults(tmp_path):
    d = mmctl.info(LINEAR)
    assert [s["name"] for s in d["states"]] == ["x1", "x2"]
    assert [m["name"] for m in d["models"]] == ["model 1", "model 2"]
    assert all(m["residual"] == 0.0 and m["x_op"] == [0.0, 0.0] for m in d["models"])
    assert d["models"][1]["A"] == LINEAR["plant"]["A"][1]


def test_validate_returns_the_findings_validate_prints(tmp_path):
    findings = mmctl.validate(CONFIGS["four_tank"])
    res = CliRunner().invoke(app, ["validate", str(CONFIGS["four_tank"])])
    printed = [ln for ln in res.stdout.splitlines() if ln.startswith("warning: ")]
    assert printed == [f"warning: {f.key}: {f.message} [{f.code}]" for f in findings]
    assert all(f.severity in ("warning", "error") for f in findings)
    codes = {f["code"] for f in mmctl.info(CONFIGS["equations"])["findings"]}
    assert "plant-equilibrium" in codes  # row 3 of Table I is 2.7e-3 m/s off


def test_info_json_of_a_bad_config_is_one_line_exit_2(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\nplant: {kind: equations}\n")
    res = CliRunner().invoke(app, ["info", str(p), "--json"])
    assert res.exit_code == 2 and "Traceback" not in res.output
