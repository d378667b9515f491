"""Faults handled and visible: fallback ladder, divergence, signals, SIGKILL, reproducibility."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import yaml
from conftest import TINY, short_paper
from typer.testing import CliRunner

from mmctl.build import build
from mmctl.cli import app
from mmctl.config import validate
from mmctl.core.simulate import MemoryRecorder
from mmctl.trace import read_trace

runner = CliRunner()
TIMING = {"solve_time", "mu_time", "qp_time"}


def simulate(raw):
    exp = build(validate(raw))
    rec = MemoryRecorder()
    return exp, rec, exp.run(rec)


def statuses(rec):
    return [(s.status, s.rung) for _, _, s in rec.samples]


def test_solver_failure_forced_by_a_setting_is_retried(paper_raw):
    d = short_paper(paper_raw, 60.0, 0.01, qp_max_iter=1)
    _, rec, res = simulate(d)
    st = statuses(rec)
    # samples whose unconstrained minimiser is feasible call no solver (qp_status
    # "unconstrained"); every sample that calls it fails at 1 iteration and is retried
    solver = [s.qp_status != "unconstrained" for _, _, s in rec.samples]
    assert solver[0]  # x0 violates two boxes: the QP is needed
    # a retry that solved is `retried` (issue 18), not `fallback`
    assert all(s == (("retried", "retry") if used else ("solved", ""))
               for s, used in zip(st, solver, strict=True))
    assert res.status_counts["retried"] == sum(solver) and res.status_counts["fallback"] == 0
    # the retried solves are real solves: same moves as an unconstrained-iteration run
    _, rec_ok, _ = simulate(short_paper(paper_raw, 60.0, 0.01))
    for (_, _, a), (_, _, b) in zip(rec.samples, rec_ok.samples, strict=True):
        assert np.allclose(a.u0, b.u0, atol=1e-5)


def test_ladder_without_retry_shifts_then_holds(paper_raw):
    d = short_paper(paper_raw, 150.0, 0.05, qp_max_iter=1, qp_retry=False)
    _, rec, res = simulate(d)
    st = statuses(rec)
    # no plan at the first sample: hold (zero input clipped into U0) -> failed
    assert st[0] == ("failed", "hold")
    assert all(s == ("failed", "hold") for s in st)
    assert res.status_counts["failed"] == len(st)
    for _, _, s in rec.samples:
        assert np.all(s.u0 == 0.0) and np.isnan(s.slack)


def test_shifted_plan_rung_after_a_good_solve(paper_raw):
    """A plan from a solve is shifted for at most Np failed samples, then the input is held."""
    exp = build(validate(short_paper(paper_raw, 15.0, 0.05)))
    ctrl = exp.controller()
    x = exp.config.x0
    good = ctrl.step(x)
    assert good.rung == ""
    ctrl.qp_settings.max_iter = 1
    object.__setattr__(ctrl.design.settings, "qp_retry", False)  # frozen dataclass
    m, Np = 2, exp.mpc.Np
    rungs = []
    for k in range(Np + 2):
        s = ctrl.step(x)
        rungs.append((s.status, s.rung))
        if k < Np:
            expected = np.clip(good.U[(k + 1) * m : (k + 2) * m] if k + 1 < Np else good.U[-m:],
                               exp.mpc.u0_lower, exp.mpc.u0_upper)
            assert np.allclose(s.u0, expected)
    assert rungs[:Np] == [("fallback", "shifted_plan")] * Np
    assert rungs[Np:] == [("failed", "hold")] * 2


def test_infeasible_hard_constraints_are_handled(paper_raw):
    """Hard state constraints: x0 violates models 3 and 4, the QP is infeasible at t = 0."""
    d = short_paper(paper_raw, 60.0, 0.01, soft_constraints=False)
    _, rec, res = simulate(d)
    first = rec.samples[0][2]
    assert first.qp_status == "primal_infeasible"
    assert (first.status, first.rung) == ("failed", "hold")
    assert res.status == "complete"
    assert all(s.status in ("solved", "retried", "fallback", "failed") for _, _, s in rec.samples)


@pytest.mark.parametrize(("expr", "bound"), [("log(t - 1)", 1e6), ("exp(t)", 1e3)])
def test_divergence_stops_the_run_and_keeps_the_trace(tmp_path, expr, bound):
    d = json.loads(json.dumps(TINY))
    d["disturbance"] = {"expr": [expr]}
    d["ism"]["enabled"] = False
    d["simulation"].update(duration=30.0, divergence_bound=bound)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert "diverged" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged"
    tr = read_trace(out / "traces.h5")
    assert tr.attrs["status"] == "diverged" and tr.attrs["complete"] is True
    x = tr["x"]
    assert np.all(np.isfinite(x)) and np.abs(x).max() <= bound
    assert tr["t"][-1] < summary["diverged_at"] <= 30.0
    if expr.startswith("log"):
        assert summary["diverged_at"] <= 0.02  # NaN from the first steps on
    assert (out / "fig1.png").is_file()


def _start_run(tmp_path, duration=400.0):
    d = json.loads(json.dumps(TINY))
    d["simulation"].update(duration=duration, step=0.001, record_every=1)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "mmctl", "run", str(cfg), "--out", str(out),
                             "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    partial = out / "traces.h5.partial"
    while time.time() < deadline and not (partial.exists() and partial.stat().st_size > 200_000):
        time.sleep(0.02)
    assert partial.exists(), proc.communicate()
    return proc, out


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_sigterm_stop_cleanly_with_a_marked_partial_trace(tmp_path, sig, code):
    proc, out = _start_run(tmp_path)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err and "partial trace" in err
    assert not (out / "traces.h5").exists()
    with h5py.File(out / "traces.h5.partial") as f:
        assert f.attrs["complete"] == False  # noqa: E712 - numpy bool
        assert str(f.attrs["status"]).startswith("interrupted")
        assert f["t"].shape[0] > 0
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"


def test_sigkill_leaves_no_file_named_traces_h5(tmp_path):
    proc, out = _start_run(tmp_path)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (out / "traces.h5").exists()
    assert (out / "traces.h5.partial").exists()


def _datasets(path):
    out = {}
    with h5py.File(path) as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and name.split("/")[-1] not in TIMING:
                out[name] = obj[()]
        f.visititems(visit)
    return out


def test_same_config_gives_bit_identical_traces_and_from_reruns_exactly(tmp_path, paper_raw):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(short_paper(paper_raw, 60.0, 0.001)))
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert runner.invoke(app, ["run", str(cfg), "--out", str(a), "--no-plots"]).exit_code == 0
    assert runner.invoke(app, ["run", str(cfg), "--out", str(b), "--no-plots"]).exit_code == 0
    res = runner.invoke(app, ["run", "--from", str(a), "--out", str(c), "--no-plots"])
    assert res.exit_code == 0, res.output
    da, db, dc = (_datasets(p / "traces.h5") for p in (a, b, c))
    assert da.keys() == db.keys() == dc.keys()
    for k in da:
        assert np.array_equal(da[k], db[k]), k
        assert np.array_equal(da[k], dc[k]), k
    prov = json.loads((a / "summary.json").read_text())["provenance"]
    assert prov["seed"] == 0 and prov["packages"]["numpy"] and prov["python"] and prov["platform"]
    assert "git_commit" in prov
    with h5py.File(a / "traces.h5") as f:
        assert json.loads(f.attrs["provenance"])["mmctl_version"] == prov["mmctl_version"]


def test_from_refuses_config_and_set(tmp_path):
    res = runner.invoke(app, ["run", "--from", str(tmp_path)])
    assert res.exit_code == 2 and "--from" in res.output
    res = runner.invoke(app, ["run", "x.yaml", "--from", str(tmp_path)])
    assert res.exit_code == 2 and "--from" in res.output


def test_overwrite_replaces_only_a_run_directory(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "run"
    assert runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots"]).exit_code == 0
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots", "--overwrite",
                              "--set", "mpc.Np=3"])
    assert res.exit_code == 0, res.output
    assert yaml.safe_load((out / "config.yaml").read_text())["mpc"]["Np"] == 3
    precious = tmp_path / "home"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    res = runner.invoke(app, ["run", str(cfg), "--out", str(precious), "--overwrite"])
    assert res.exit_code == 2 and "not an mmctl run directory" in res.output
    assert (precious / "thesis.tex").read_text() == "years of work"


def test_run_names_cannot_escape_the_runs_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    d = json.loads(json.dumps(TINY))
    d["name"] = "../../../etc/evil"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    res = runner.invoke(app, ["run", str(cfg), "--no-plots"])
    assert res.exit_code == 0, res.output
    made = [p for p in (tmp_path / "runs").iterdir()]
    assert len(made) == 1 and made[0].parent == tmp_path / "runs"
    assert ".." not in made[0].name and "/" not in made[0].name


@pytest.mark.parametrize("scale", [1e-12, 1e-30])
def test_tiny_states_are_solved_cleanly(paper_raw, scale):
    """The QP is rescaled by the cost scale, with a floor: no solver trouble near the origin."""
    d = short_paper(paper_raw, 150.0, 0.05)
    d["x0"] = [scale] * 4
    d.pop("disturbance")
    d["ism"]["enabled"] = False
    _, rec, res = simulate(d)
    assert res.status_counts["solved"] == len(rec.samples)


def test_overwrite_refuses_a_run_another_process_is_writing(paper_raw, tmp_path):
    """Every run holds an flock on its directory while it writes; --overwrite honours it."""
    from mmctl.config import to_yaml

    cfg = tmp_path / "c.yaml"
    cfg.write_text(to_yaml(short_paper(paper_raw, duration=15.0)))
    out = tmp_path / "run"
    assert CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots"]).exit_code == 0
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDONLY); "
        "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(30)"), str(out)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        res = CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots",
                                       "--overwrite"])
        assert res.exit_code == 2, res.output
        assert "being written by another mmctl process" in res.output
        assert (out / "traces.h5").is_file()  # untouched
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.1)
    res = CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots", "--overwrite"])
    assert res.exit_code == 0, res.output
