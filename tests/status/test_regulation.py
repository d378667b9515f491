"""A run that does not regulate or leaves its box is not ok: the regulation and box metrics,
assess's codes and their precedence, a violated Assumption A2 warns, max |s| is null without an
ISM, sweep and compare exit 1 and say why. Reference: docs/status.md."""

from __future__ import annotations

import copy
import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from conftest import TINY, simulate_summary, warning_codes, write
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.core.controller import STATUSES
from mmctl.status import DEGRADING, assess, status_reasons

runner = CliRunner()


# x' = x + u (or 1.2 x + u) with |u| <= 0.1 from x0 = 1 cannot be
# brought back; mmctl said `ok`, exit 0, final |x| 1.98e4
UNRECOVERABLE = yaml.safe_load("""
name: repro_ok_unstable
plant: {kind: linear, A: [[[1.0]], [[1.2]]], B: [[1.0]]}
x0: [1.0]
controller: {kind: minmax}
mpc: {Np: 5, Ts: 0.1, Q: 1.0, R: 0.1, x_bounds: {lower: -2, upper: 2}, u_bounds: {lower: -0.1, upper: 0.1}}
simulation: {duration: 10.0, step: 0.01, record_every: 1}
""")


def cli_run(tmp_path, data, *args):
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(write(tmp_path, data)), "--out", str(out), "--no-plots",
                              *args])
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    return res, s


BASE = dict(status="complete", diverged_at=None, samples=10, max_abs_s=0.0,
            max_input_violation=0.0, sliding_lost_at=None,
            status_counts=dict.fromkeys(STATUSES, 0) | {"solved": 10},
            max_box_excess=0.0, box_excess_at=None, max_violation=0.0,
            x_final=np.array([0.1]), norm_x0=1.0, a2_margin=-1.0, max_norm_phi=0.0)


def status(bound=(0.0, 0.1), **kw):
    r = SimpleNamespace(**(BASE | kw))
    st, warnings = assess(r, sliding_threshold=0.1, bound=bound)
    assert all(set(w) == {"code", "message"} and w["message"] for w in warnings)
    return st, [w["code"] for w in warnings]


def test_an_unstable_plant_the_input_box_cannot_bring_back_is_degraded_exit_4(tmp_path):
    res, s = cli_run(tmp_path, UNRECOVERABLE)
    assert res.exit_code == 4, res.output
    assert s["status"] == "degraded"
    assert s["status_reasons"] == ["state_constraints_violated", "not_regulated"]
    assert s["final_to_initial"] > 1e3 and s["settling_time"] is None
    assert s["max_state_excess"] == pytest.approx(s["max_state_violation"])  # x0 inside the box
    assert 0 < s["state_excess_at"] <= 10.0
    assert "warning: not_regulated:" in res.output
    assert "warning: state_constraints_violated:" in res.output
    assert "max |s| = n/a" in res.output  # minmax has no ISM


def test_the_same_plant_with_a_wide_input_box_is_regulated_ok(tmp_path):
    d = copy.deepcopy(UNRECOVERABLE)
    d["mpc"]["u_bounds"] = {"lower": -10, "upper": 10}
    res, s = cli_run(tmp_path, d)
    assert res.exit_code == 0, res.output
    assert s["status"] == "ok" and s["warnings"] == [] and s["status_reasons"] == []
    assert s["final_to_initial"] < 1e-3 and 0 < s["settling_time"] < 10.0


def test_fraction_key_sets_not_regulated(tmp_path):
    d = copy.deepcopy(UNRECOVERABLE)
    d["mpc"]["x_bounds"] = {"lower": -1e9, "upper": 1e9}  # only the regulation can fail
    d["simulation"]["regulation"] = {"fraction": 1e9}
    res, s = cli_run(tmp_path, d)
    assert res.exit_code == 0, res.output
    assert s["status"] == "ok" and "not_regulated" not in warning_codes(s)
    res, s = cli_run(tmp_path / "b", d, "--set", "simulation.regulation.fraction=0.5")
    assert res.exit_code == 4 and s["status_reasons"] == ["not_regulated"]


@pytest.mark.parametrize(("setting", "key"), [
    ("simulation.regulation.fraction=-1", "simulation.regulation.fraction"),
    ("simulation.regulation.settle=2", "simulation.regulation.settle"),
    ("simulation.regulation.box_tol=-1e-3", "simulation.regulation.box_tol"),
    ("simulation.regulation.frac=1", "simulation.regulation.frac"),
])
def test_regulation_keys_are_validated(tmp_path, setting, key):
    res = runner.invoke(app, ["validate", str(write(tmp_path, UNRECOVERABLE)), "--set", setting])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.startswith("mmctl:")]
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in res.output


def test_x0_outside_a_box_is_not_a_violation_when_the_state_goes_in(tmp_path):
    """x0 outside a box (as the paper's, for models 3 and 4) is no violation by itself; going
    further out than x0 was is."""
    d = copy.deepcopy(TINY)
    d["mpc"]["x_bounds"] = {"lower": -1, "upper": [0.4, 1, 1]}  # x0[0] = 0.5: 0.1 outside
    exp, rec, _res, s = simulate_summary(d)
    assert s["max_state_violation"] == pytest.approx(0.1)
    assert s["max_state_excess"] <= 1e-6 and "state_constraints_violated" not in warning_codes(s)
    # the trace agrees (record_every = 1: every fine step is recorded)
    x, alpha = rec["x"], rec["alpha"] - 1
    cfg = exp.config
    v0 = np.maximum(np.maximum(cfg.x0 - cfg.x_upper, cfg.x_lower - cfg.x0), 0.0)
    excess = np.maximum(x - cfg.x_upper[alpha], cfg.x_lower[alpha] - x) - v0[alpha]
    assert s["max_state_excess"] == excess.max()  # 0 exactly, at t = 0
    d["x0"] = [0.6, -0.3, 0.2]  # not from a box further out than x0: still fine
    assert "state_constraints_violated" not in warning_codes(simulate_summary(d)[3])


def test_box_excess_and_its_time_equal_the_trace():
    d = copy.deepcopy(UNRECOVERABLE)
    d["simulation"]["duration"] = 3.0
    _exp, rec, _res, s = simulate_summary(d)
    x, t = rec["x"][:, 0], rec["t"]
    excess = np.abs(x) - 2.0
    assert s["max_state_excess"] == excess.max() > 0
    assert s["state_excess_at"] == t[excess.argmax()]
    assert "state_constraints_violated" in s["status_reasons"]
    tol = excess.max() * 1.01
    d["simulation"]["regulation"] = {"box_tol": float(tol), "fraction": 1e9}
    assert simulate_summary(d)[3]["status"] == "ok"


def test_settling_time_is_over_every_fine_step():
    """settling_time: first time after which |x| <= settle |x0| to the end; equal to the
    recorded trace with record_every = 1 and unchanged by record_every."""
    d = copy.deepcopy(TINY)
    d["simulation"]["duration"] = 4.0
    exp, rec, res, s = simulate_summary(d)
    nx = np.linalg.norm(rec["x"], axis=1)
    thr = 0.05 * np.linalg.norm(exp.config.x0)
    above = np.flatnonzero(nx > thr)
    assert np.linalg.norm(res.x_final) <= thr
    assert s["settling_time"] == rec["t"][above[-1]] + 0.01
    d["simulation"]["record_every"] = 7
    assert simulate_summary(d)[3]["settling_time"] == s["settling_time"]
    d["simulation"]["regulation"] = {"settle": 1e-9}  # never that close within 4 s
    assert simulate_summary(d)[3]["settling_time"] is None


def test_assess_new_codes_and_precedence():
    counts = BASE["status_counts"]
    assert status() == ("ok", [])
    assert status(max_box_excess=2e-6, box_excess_at=1.0) == (
        "degraded", ["state_constraints_violated"])
    assert status(max_box_excess=1e-6) == ("ok", [])  # the default tolerance
    assert status(max_box_excess=float("nan")) == ("degraded", ["state_constraints_violated"])
    assert status(x_final=np.array([0.51])) == ("degraded", ["not_regulated"])
    assert status(x_final=np.array([0.5])) == ("ok", [])  # fraction 0.5: above it, not at it
    assert status(x_final=np.array([1.0]), norm_x0=0.0) == ("ok", [])  # no |x0| to compare with
    assert status(status_counts=counts | {"retried": 3}) == ("ok", ["samples_retried"])
    assert status(a2_margin=1.12) == ("ok", ["assumption_a2_violated"])  # a warning only
    assert status(a2_margin=1.12, bound=(0.0, 0.0)) == ("ok", [])  # no bound declared
    # diverged overrides degraded; not_regulated is not added to a diverged run
    st, c = status(status="diverged", diverged_at=1.0, x_final=np.array([1e9]),
                   max_box_excess=1e9, box_excess_at=0.9)
    assert st == "diverged" and c == ["diverged", "state_constraints_violated"]


def test_status_reasons():
    w = [{"code": c, "message": "m"} for c in ("samples_softened", "not_regulated",
                                                 "assumption_a2_violated", "input_left_U")]
    assert status_reasons("ok", w) == []
    assert status_reasons("degraded", w) == ["not_regulated", "input_left_U"]
    assert status_reasons("diverged", w) == ["diverged"]
    assert set(DEGRADING) >= {"state_constraints_violated", "not_regulated"}
    assert "samples_retried" not in DEGRADING and "assumption_a2_violated" not in DEGRADING


def test_white_noise_violating_a2_is_a_warning(tmp_path):
    d = copy.deepcopy(TINY)
    d["seed"] = 3
    d["disturbance"]["noise"] = {"kind": "white", "std": 0.5}
    _res, s = cli_run(tmp_path, d)
    assert s["uncertainty"]["a2_holds"] is False and s["a2_margin"] > 0
    assert "assumption_a2_violated" in warning_codes(s)
    assert "assumption_a2_violated" not in s["status_reasons"]
    assert f"{s['a2_margin']:.3g}" in next(w["message"] for w in s["warnings"]
                                           if w["code"] == "assumption_a2_violated")
    d["disturbance"]["noise"]["clip_to_delta"] = True  # A2 then holds at every step
    _res, s = cli_run(tmp_path / "b", d)
    assert s["uncertainty"]["a2_holds"] is True and "assumption_a2_violated" not in warning_codes(s)


@pytest.mark.parametrize("kind", ["minmax", "nominal", "multistage"])
def test_max_abs_s_is_null_without_an_ism(kind):
    d = copy.deepcopy(TINY)
    d["controller"] = {"kind": kind}
    assert simulate_summary(d)[3]["max_abs_s"] is None


def test_max_abs_s_is_null_with_the_ism_disabled():
    d = copy.deepcopy(TINY)
    d["ism"]["enabled"] = False
    assert simulate_summary(d)[3]["max_abs_s"] is None
    assert simulate_summary(copy.deepcopy(TINY))[3]["max_abs_s"] > 0


def test_sweep_exits_1_and_says_why(tmp_path):
    d = copy.deepcopy(UNRECOVERABLE)
    d["mpc"]["u_bounds"]["upper"] = 10
    d["simulation"]["duration"] = 3.0
    out = tmp_path / "sw"
    res = runner.invoke(app, ["sweep", str(write(tmp_path, d)), "-o", str(out), "--no-plots",
                              "-p", "mpc.u_bounds.lower=-10,-0.1"])
    assert res.exit_code == 1, res.output
    with (out / "summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["ok", "degraded"]
    assert rows[0]["why"] == "" and rows[1]["why"] == "state_constraints_violated,not_regulated"
    assert rows[0]["max_abs_s"] == "" and float(rows[1]["final_to_initial"]) > 1
    assert float(rows[0]["settling_time"]) > 0 and rows[1]["settling_time"] == ""
    assert "degraded (state_constraints_violated, not_regulated)" in res.output
    # summarize --stats derives its metrics from the same columns
    res = runner.invoke(app, ["summarize", str(out), "--stats"])
    assert res.exit_code in (0, 1), res.output
    stats = (out / "stats.csv").read_text()
    assert "settling_time" in stats and "final_to_initial" in stats and ",why," not in stats


def test_compare_exits_1_and_says_why(tmp_path):
    d = copy.deepcopy(UNRECOVERABLE)
    d["simulation"]["duration"] = 3.0
    out = tmp_path / "cmp"
    res = runner.invoke(app, ["compare", str(write(tmp_path, d)), "-o", str(out), "-c",
                              "minmax,nominal"])
    assert res.exit_code == 1, res.output
    with (out / "compare.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        assert r["status"] == "degraded" and "not_regulated" in r["why"].split(",")
        assert r["max_abs_s"] == "n/a"
    md = (out / "compare.md").read_text()
    assert "| why |" in md and "not_regulated" in md
