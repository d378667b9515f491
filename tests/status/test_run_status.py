"""A status that tells the truth: ok / degraded / diverged / interrupted, warnings, exit codes,
the new per-fine-step metrics and strict JSON / CSV summaries."""


from __future__ import annotations

import copy
import csv
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import TINY, short_paper, warning_codes, with_each_kernel, write
from typer.testing import CliRunner

from mmctl._io import strict
from mmctl.build import build
from mmctl.cli import app
from mmctl.config import validate
from mmctl.core.simulate import MemoryRecorder, sliding_loss_threshold
from mmctl.status import assess

runner = CliRunner()


def _no_constant(name):
    raise AssertionError(f"non-strict JSON constant {name}")


def read_strict(path):
    """summary.json parsed as strict JSON: NaN, Infinity, -Infinity are refused."""
    return json.loads(path.read_text(), parse_constant=_no_constant)


def tiny(**patch):
    d = copy.deepcopy(TINY)
    for key, value in patch.items():
        section, _, leaf = key.partition("__")
        d.setdefault(section, {})[leaf] = value
    return d


def sliding_lost():  # beta_max far below the disturbance's amplitude 0.2
    return tiny(ism__beta_max=0.01)


def input_left_U():  # U0 given explicitly, so u0 + u1 (|u1| up to beta_max = 1) leaves U
    return tiny(mpc__u0_bounds={"lower": -0.2, "upper": 0.2},
                mpc__u_bounds={"lower": -0.5, "upper": 0.5})


def cli_run(tmp_path, data, *args):
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(write(tmp_path, data)), "--out", str(out), "--no-plots",
                              *args])
    return res, (read_strict(out / "summary.json") if (out / "summary.json").exists() else None)


def simulate(raw):
    exp = build(validate(raw))
    rec = MemoryRecorder()
    return exp, rec, exp.run(rec)


def test_ok_run_exits_0_and_warns_about_softened_samples(tmp_path, paper_raw):
    res, s = cli_run(tmp_path, short_paper(paper_raw, 45.0, 0.005))
    assert res.exit_code == 0, res.output
    assert s["status"] == "ok"
    # x0 violates the boxes of models 3 and 4; the printed phi (sup 0.2515) exceeds the
    # paper's delta = 0.24, so Assumption A2 does not hold (docs/paper-notes.md): both warn only
    assert warning_codes(s) == ["samples_softened", "assumption_a2_violated"]
    assert s["status_reasons"] == [] and s["max_state_excess"] == 0.0
    assert s["failed_samples"] == 0 and s["fallback_samples"] == 0
    assert s["max_input_violation"] == 0.0 and s["sliding_mode_lost_at"] is None
    assert "warning: samples_softened:" in res.output


def test_failed_samples_are_degraded_exit_4(tmp_path, paper_raw):
    res, s = cli_run(tmp_path, short_paper(paper_raw, 45.0, 0.01), "--set",
                     "mpc.soft_constraints=false")
    assert res.exit_code == 4, res.output
    assert s["status"] == "degraded"
    assert s["failed_samples"] >= 1 and "samples_failed" in warning_codes(s)
    assert s["failed_samples"] == s["status_counts"]["failed"]
    assert "warning: samples_failed:" in res.output


def test_input_left_U_is_degraded_exit_4(tmp_path):
    res, s = cli_run(tmp_path, input_left_U())
    assert res.exit_code == 4, res.output
    assert s["status"] == "degraded"
    assert warning_codes(s) == ["input_left_U"]
    assert s["max_input_violation"] > 0.1
    assert "warning: input_left_U:" in res.output


def test_sliding_mode_lost_is_degraded_exit_4(tmp_path):
    res, s = cli_run(tmp_path, sliding_lost())
    assert res.exit_code == 4, res.output
    assert s["status"] == "degraded"
    assert warning_codes(s) == ["sliding_mode_lost"]
    assert s["sliding_loss_threshold"] == pytest.approx(10 * 2 * 0.01 * 0.01)
    assert s["max_abs_s"] > s["sliding_loss_threshold"]
    assert 0 <= s["sliding_mode_lost_at"] < 2.0
    assert "warning: sliding_mode_lost:" in res.output


def test_same_run_with_a_sufficient_beta_is_ok(tmp_path):
    res, s = cli_run(tmp_path, tiny())
    assert res.exit_code == 0, res.output
    assert s["status"] == "ok" and s["warnings"] == []
    assert s["sliding_mode_lost_at"] is None and s["max_abs_s"] < s["sliding_loss_threshold"]


def test_no_ism_never_loses_the_sliding_mode(tmp_path):
    d = sliding_lost()
    d["ism"]["enabled"] = False
    res, s = cli_run(tmp_path, d)
    assert res.exit_code == 0, res.output
    assert s["sliding_mode_lost_at"] is None and s["sliding_loss_threshold"] is None  # inf


def test_diverged_exits_1_with_a_warning_and_strict_json(tmp_path):
    d = tiny(disturbance__expr=["log(t - 1)"], ism__enabled=False)  # NaN from the first step
    d["simulation"]["duration"] = 1.0
    res, s = cli_run(tmp_path, d)
    assert res.exit_code == 1, res.output
    assert s["status"] == "diverged" and "diverged" in warning_codes(s)
    assert "warning: diverged:" in res.output
    assert s["final_norm_x"] is None  # NaN, written as null (read_strict refuses NaN)


def test_interrupted_summary_has_a_warning(tmp_path, monkeypatch):
    import contextlib

    import mmctl.runs.pipeline as pipeline

    @contextlib.contextmanager
    def stop_now():
        yield lambda: "SIGTERM"

    monkeypatch.setattr(pipeline, "graceful_stop", stop_now)
    res, s = cli_run(tmp_path, tiny())
    assert res.exit_code == 143, res.output
    assert s["status"] == "interrupted" and warning_codes(s) == ["interrupted"]


def test_assess_each_code():
    base = dict(status="complete", diverged_at=None, samples=10, max_abs_s=0.0,
                max_input_violation=0.0, sliding_lost_at=None,
                status_counts={"solved": 10, "softened": 0, "fallback": 0, "failed": 0},
                max_box_excess=0.0, box_excess_at=None, max_violation=0.0,
                x_final=np.array([0.1]), norm_x0=1.0, a2_margin=-1.0, max_norm_phi=0.0)

    def status(**kw):
        r = SimpleNamespace(**(base | kw))
        st, warnings = assess(r, sliding_threshold=0.1)
        assert all(set(w) == {"code", "message"} and w["message"] for w in warnings)
        return st, [w["code"] for w in warnings]

    counts = base["status_counts"]
    assert status() == ("ok", [])
    assert status(status_counts=counts | {"softened": 1}) == ("ok", ["samples_softened"])
    assert status(status_counts=counts | {"failed": 2}) == ("degraded", ["samples_failed"])
    assert status(status_counts=counts | {"fallback": 1}) == ("degraded", ["samples_fallback"])
    assert status(max_input_violation=1e-3) == ("degraded", ["input_left_U"])
    assert status(max_input_violation=1e-9) == ("ok", [])  # solver tolerance
    assert status(max_input_violation=float("nan")) == ("degraded", ["input_left_U"])
    assert status(sliding_lost_at=3.0, max_abs_s=0.5) == ("degraded", ["sliding_mode_lost"])
    assert status(status="diverged", diverged_at=1.5, sliding_lost_at=1.0) == (
        "diverged", ["diverged", "sliding_mode_lost"])


def test_max_input_violation_equals_the_trace(tmp_path):
    raw = input_left_U()
    exp, rec, res = simulate(raw)
    u = rec["u"]
    assert len(u) == res.fine_steps  # recorded at every fine step
    lo, hi = exp.config.u_lower, exp.config.u_upper
    expected = max(float(np.max(np.maximum(u - hi, lo - u))), 0.0)
    assert res.max_input_violation == expected > 0.1
    _, _, ok = simulate(tiny())
    assert ok.max_input_violation == 0.0


def test_sliding_loss_time_is_the_first_step_over_the_threshold():
    exp, rec, res = simulate(sliding_lost())
    thr = sliding_loss_threshold(exp.ism, exp.sim.step)
    over = np.nonzero(np.abs(rec["s"]).max(axis=1) > thr)[0]
    assert over.size and res.sliding_lost_at == float(rec["t"][over[0]])
    assert res.max_abs_s == float(np.abs(rec["s"]).max())


def test_sliding_loss_time_across_chunks(monkeypatch):
    """The loss is found in a later chunk of the kernel and its time is still exact."""
    import mmctl.core.simulate as sim

    monkeypatch.setattr(sim, "CHUNK", 7)
    d = tiny(disturbance__expr=["0.2*sin(5*t) + 20*(1 + tanh(50*(t - 1.23)))"])  # late and large
    exp, rec, res = simulate(d)
    thr = sliding_loss_threshold(exp.ism, exp.sim.step)
    over = np.nonzero(np.abs(rec["s"]).max(axis=1) > thr)[0]
    assert over.size and rec["t"][over[0]] > 1.0
    assert res.sliding_lost_at == float(rec["t"][over[0]])


@pytest.mark.parametrize("make", [input_left_U, sliding_lost])
def test_kernels_bit_identical_on_the_new_metrics(monkeypatch, make):
    (_, a, ra), (_, b, rb) = with_each_kernel(monkeypatch, lambda: simulate(make()))
    for k in ("x", "s", "u1", "u"):
        assert np.array_equal(a[k], b[k]), k
    assert ra.max_input_violation == rb.max_input_violation
    assert ra.sliding_lost_at == rb.sliding_lost_at
    assert ra.max_abs_s == rb.max_abs_s


def test_strict_helper():
    v = strict({"a": np.float64("nan"), "b": [np.inf, -np.inf, 1.5, np.int64(3)], "c": np.bool_(True),
                "d": np.array([1.0, np.nan]), "e": None, "f": "x"})
    assert v == {"a": None, "b": [None, None, 1.5, 3], "c": True, "d": [1.0, None], "e": None,
                 "f": "x"}
    assert json.dumps(v, allow_nan=False)
    with pytest.raises(TypeError):
        strict({"x": object()})


def test_sweep_marks_degraded_rows_and_exits_1(tmp_path):
    """summary.csv: degraded rows, strict cells (a NaN metric is empty); exit 1."""
    base = write(tmp_path, tiny(), "tiny.yaml")
    out = tmp_path / "sw"
    res = runner.invoke(app, ["sweep", str(base), "-p", "ism.beta_max=1.0,0.01", "--out", str(out),
                              "--no-plots"])
    assert res.exit_code == 1, res.output
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["ok", "degraded"]
    assert rows[1]["warnings"] == "sliding_mode_lost" and rows[0]["warnings"] == ""
    assert rows[1]["sliding_mode_lost_at"] != "" and rows[0]["sliding_mode_lost_at"] == ""
    for r in rows:
        for v in r.values():
            assert v.lower() not in ("nan", "inf", "-inf", "infinity", "none")
    assert "degraded" in res.output
    # a resume keeps the degraded run (it finished): nothing is rerun
    again = runner.invoke(app, ["sweep", str(base), "-p", "ism.beta_max=1.0,0.01", "--out",
                                str(out), "--no-plots", "--resume"])
    assert again.exit_code == 1 and "0 run now, 2 already done" in again.output


def test_sweep_csv_writes_non_finite_as_empty(tmp_path):
    d = tiny(disturbance__expr=["log(t - 1)"], ism__enabled=False)
    d["simulation"]["duration"] = 1.0
    base = write(tmp_path, d, "div.yaml")
    out = tmp_path / "sw"
    res = runner.invoke(app, ["sweep", str(base), "-p", "mpc.Np=3", "--out", str(out), "--no-plots"])
    assert res.exit_code == 1, res.output
    with open(out / "summary.csv", newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["status"].startswith("diverged") and row["final_norm_x"] == ""
    assert read_strict(out / row["dir"] / "summary.json")["final_norm_x"] is None


def test_compare_table_shows_degraded(tmp_path):
    base = write(tmp_path, sliding_lost(), "c.yaml")
    out = tmp_path / "cmp"
    res = runner.invoke(app, ["compare", str(base), "--controllers", "ism_minmax,minmax", "--out",
                              str(out)])
    assert res.exit_code == 1, res.output
    with open(out / "compare.csv", newline="") as fh:
        rows = {r["controller"]: r for r in csv.DictReader(fh)}
    assert rows["ism_minmax"]["status"] == "degraded"
    assert rows["minmax"]["status"] == "ok"  # no ISM: no sliding mode to lose
    assert "| ism_minmax | degraded |" in (out / "compare.md").read_text()
    assert not math.isnan(float(rows["ism_minmax"]["ise"]))
