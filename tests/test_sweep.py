"""mmctl sweep / summarize: grammar, sweep files, executors, failure policy, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import BROKEN_A, SLOW, TINY, summary_rows
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.errors import ConfigError
from mmctl.study.grammar import parse_param, parse_values, read_sweep_file, split_values
from mmctl.study.spec import build_sweep
from mmctl.study.table import TIMING

runner = CliRunner()


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump(TINY))
    return p


# ---------------------------------------------------------------------------- grammar
@pytest.mark.parametrize(
    ("text", "values"),
    [
        ("4,6,8", [4, 6, 8]),
        ("true,false", [True, False]),
        ("0.1, 1e-2", [0.1, "1e-2"]),  # YAML 1.1: 1e-2 without a dot is a string ...
        ("[1, 2],[2, 1]", [[1, 2], [2, 1]]),
        ("'a,b',c", ["a,b", "c"]),
        ("{lower: -1, upper: 1},{lower: -2, upper: 2}",
         [{"lower": -1, "upper": 1}, {"lower": -2, "upper": 2}]),
        ("range(3)", [0, 1, 2]),
        ("range(2,10,3)", [2, 5, 8]),
        ("range(10, 4, -3)", [10, 7]),
        ("range(0,1,0.25)", [0.0, 0.25, 0.5, 0.75]),
        ("linspace(0,1,5)", [0.0, 0.25, 0.5, 0.75, 1.0]),
        ("linspace(2, 2, 1)", [2.0]),
    ],
)
def test_values_grammar(text, values):
    assert parse_values(text, "k") == values


@pytest.mark.parametrize("text", ["1,,2", "[1,2", "range(1,2,0)", "range(a)", "linspace(0,1,2.5)",
                                  "linspace(0,1)", "range(__import__('os'))", "'abc"])
def test_values_grammar_errors(text):
    with pytest.raises(ConfigError):
        parse_values(text, "k")


def test_param_needs_key():
    with pytest.raises(ConfigError, match="-p"):
        parse_param("4,6")
    assert parse_param("mpc.Np=4,6") == ("mpc.Np", [4, 6])
    assert split_values("a, [b, c]") == ["a", "[b, c]"]


def test_sweep_file_grid_and_seeded_random():
    grid, random = read_sweep_file({
        "grid": {"mpc.Np": "range(2,6,2)", "ism.enabled": [True, False]},
        "random": {"samples": 3, "seed": 7,
                   "params": {"ism.gain": {"uniform": [2.0, 4.0]}, "mpc.R": {"loguniform": [0.01, 1]},
                              "mpc.Ts": {"choice": [0.1, 0.2]}, "mpc.slack_penalty": {"randint": [10, 20]}}},
    })
    spec = build_sweep(TINY, grid, random)
    assert len(spec.runs) == 2 * 2 * 3
    again = build_sweep(TINY, grid, random)
    assert [r.overrides for r in spec.runs] == [r.overrides for r in again.runs]
    assert spec.fingerprint == again.fingerprint
    gains = {r.overrides["ism.gain"] for r in spec.runs}
    assert len(gains) == 3 and all(2 <= g <= 4 for g in gains)
    assert all(10 <= r.overrides["mpc.slack_penalty"] <= 20 for r in spec.runs)
    # every grid point gets the same three draws
    by_point = {}
    for r in spec.runs:
        by_point.setdefault((r.overrides["mpc.Np"], r.overrides["ism.enabled"]), []).append(
            r.overrides["ism.gain"])
    assert len({tuple(v) for v in by_point.values()}) == 1
    other = build_sweep(TINY, grid, {**random, "seed": 8})
    assert other.fingerprint != spec.fingerprint


@pytest.mark.parametrize(
    ("doc", "key"),
    [
        ({"grid": {"mpc.Np": []}}, "grid.mpc.Np"),
        ({"grids": {}}, "<sweep-file>.grids"),
        ({"random": {"samples": 0, "params": {"a": {"uniform": [0, 1]}}}}, "random.samples"),
        ({"random": {"samples": 2, "params": {"a": {"normal": [0, 1]}}}}, "random.params.a"),
        ({"random": {"samples": 2, "params": {"a": {"uniform": [1, 0]}}}}, "random.params.a.uniform"),
        ({"random": {"samples": 2, "params": {"a": {"loguniform": [0, 1]}}}},
         "random.params.a.loguniform"),
        ([1, 2], "<sweep-file>"),
    ],
)
def test_sweep_file_errors(doc, key):
    with pytest.raises(ConfigError) as err:
        read_sweep_file(doc)
    assert err.value.key == key


def test_invalid_run_config_is_recorded_not_fatal():
    spec = build_sweep(TINY, {"mpc.Np": [3, 0]}, None)
    assert spec.runs[0].error is None
    assert spec.runs[1].error.startswith("invalid config: mpc.Np")


def test_dry_run_lists_runs(tiny):
    res = runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,4,6", "-p", "ism.enabled=true,false",
                              "--dry-run"])
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 7 and "6 runs" in lines[-1]
    assert "mpc.Np=4,ism.enabled=false" in res.output


@pytest.mark.parametrize("args", [["-p", "mpc.Np"], ["-p", "mpc.Np=1,,2"],
                                  ["--executor", "slurm", "-p", "mpc.Np=2"],
                                  [], ["-p", "mpc.Np=2", "-p", "mpc.Np=3"]])
def test_bad_sweep_arguments_exit_2(tiny, args):
    res = runner.invoke(app, ["sweep", str(tiny), *args, "--dry-run"])
    assert res.exit_code == 2, res.output
    assert len(res.output.strip().splitlines()) == 1


# ---------------------------------------------------------------------------- executing
GRID = ["-p", "mpc.Np=2,4,6", "-p", "ism.enabled=true,false"]


@pytest.fixture(scope="module")
def local_and_dask(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweeps")
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = {}
    for ex in ("local", "dask"):
        res = runner.invoke(app, ["sweep", str(cfg), *GRID, "--out", str(d / ex), "--workers", "2",
                                  "--executor", ex, "--no-plots"])
        assert res.exit_code == 0, res.output
        out[ex] = d / ex
    return out


def test_local_sweep_outputs(local_and_dask):
    d = local_and_dask["local"]
    rs = summary_rows(d)
    assert len(rs) == 6 and all(r["status"] == "ok" for r in rs)
    assert {"run_id", "mpc.Np", "ism.enabled", "status", "ise", "final_norm_x", "wall_time"} <= set(rs[0])
    assert sorted((r["mpc.Np"], r["ism.enabled"]) for r in rs) == sorted(
        (a, b) for a in ("2", "4", "6") for b in ("true", "false"))
    meta = yaml.safe_load((d / "sweep.yaml").read_text())
    assert meta["fingerprint"] and len(meta["runs"]) == 6
    for r in rs:
        run_dir = d / r["dir"]
        assert (run_dir / "traces.h5").is_file() and (run_dir / "config.yaml").is_file()
        s = json.loads((run_dir / "summary.json").read_text())
        assert s["ise"] == pytest.approx(float(r["ise"]), rel=1e-12)
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
        assert str(cfg["mpc"]["Np"]) == r["mpc.Np"]


def test_dask_and_local_give_identical_metrics(local_and_dask):
    a, b = summary_rows(local_and_dask["local"]), summary_rows(local_and_dask["dask"])
    strip = [{k: v for k, v in r.items() if k not in TIMING} for r in a]
    assert strip == [{k: v for k, v in r.items() if k not in TIMING} for r in b]


def test_summarize(local_and_dask):
    res = runner.invoke(app, ["summarize", str(local_and_dask["local"]), "--sort", "ise",
                              "--only-changed"])
    assert res.exit_code == 0, res.output
    assert "mpc.Np" in res.output and "ise" in res.output
    assert "status" not in res.output  # the same (ok) in every row: hidden
    res = runner.invoke(app, ["summarize", str(local_and_dask["local"]), "--sort", "nope"])
    assert res.exit_code == 2 and "--sort" in res.output


def test_existing_sweep_needs_resume_and_resume_skips_completed(tmp_path, tiny):
    out = tmp_path / "s"
    assert runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,3", "--out", str(out),
                               "--no-plots"]).exit_code == 0
    res = runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,3", "--out", str(out), "--no-plots"])
    assert res.exit_code == 2 and "--resume" in res.output
    stamp = {p: p.stat().st_mtime_ns for p in out.glob("*/traces.h5")}
    res = runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,3", "--out", str(out), "--no-plots",
                              "--resume"])
    assert res.exit_code == 0 and "0 run now, 2 already done" in res.output
    assert stamp == {p: p.stat().st_mtime_ns for p in out.glob("*/traces.h5")}
    res = runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,4", "--out", str(out), "--no-plots",
                              "--resume"])
    assert res.exit_code == 2 and "definition changed" in res.output


def test_failed_run_is_recorded_and_others_go_on(tmp_path, tiny):
    sweep_file = tmp_path / "sw.yaml"
    sweep_file.write_text(yaml.safe_dump({"grid": {"plant.A": [TINY["plant"]["A"], BROKEN_A],
                                                   "mpc.Np": [2, 3]}}, sort_keys=False))
    out = tmp_path / "s"
    res = runner.invoke(app, ["sweep", str(tiny), "--sweep-file", str(sweep_file), "--out", str(out),
                              "--no-plots", "--workers", "2"])
    assert res.exit_code == 1
    rs = summary_rows(out)
    assert [r["status"] == "ok" for r in rs] == [True, True, False, False]
    assert all("DesignError" in r["status"] for r in rs[2:])
    assert all(r["ise"] == "" for r in rs[2:])
    # the failures are recorded on disk: --resume does not rerun them (only --retry-failed)
    res = runner.invoke(app, ["sweep", str(tiny), "--sweep-file", str(sweep_file), "--out", str(out),
                              "--no-plots", "--resume"])
    assert res.exit_code == 1 and "0 run now, 4 already done" in res.output
    # fail-fast stops before running everything
    out2 = tmp_path / "s2"
    sweep_file.write_text(yaml.safe_dump({"grid": {"plant.A": [BROKEN_A, TINY["plant"]["A"]],
                                                   "mpc.Np": [2, 3, 4]}}, sort_keys=False))
    res = runner.invoke(app, ["sweep", str(tiny), "--sweep-file", str(sweep_file), "--out", str(out2),
                              "--no-plots", "--fail-fast"])
    assert res.exit_code == 1
    statuses = [r["status"] for r in summary_rows(out2)]
    assert statuses[0].startswith("failed") and "not run" in statuses


def slow_sweep(tmp_path, np_values: str, duration: float = 20.0) -> tuple[list[str], Path]:
    """The command line of a 2-worker sweep over mpc.Np of a slow config, and its folder."""
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump({**SLOW, "simulation": {**SLOW["simulation"], "duration": duration}}))
    out = tmp_path / "s"
    return [sys.executable, "-m", "mmctl", "sweep", str(cfg), "-p", f"mpc.Np={np_values}", "--out",
            str(out), "--no-plots", "--workers", "2"], out


def test_sigkill_then_resume_completes_without_rerunning(tmp_path):
    from mmctl.runs.directory import run_is_complete

    cmd, out = slow_sweep(tmp_path, "2,3,4,5,6")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:  # wait on the condition: two runs past their commit point
        if sum(run_is_complete(d) for d in out.glob("0*")) >= 2:
            break
        time.sleep(0.05)
    workers = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True,
                             text=True).stdout.split()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    while time.time() < deadline and any(  # the workers die with the sweep (parent-death signal)
            os.path.exists(f"/proc/{w}") and "zombie" not in open(f"/proc/{w}/status").read().lower()
            for w in workers):
        time.sleep(0.05)
    # what is complete is decided exactly as --resume decides it, once nothing writes any more
    completed = {d.name: ((d / "traces.h5").stat().st_ino, (d / "traces.h5").stat().st_mtime_ns)
                 for d in out.glob("0*") if run_is_complete(d)}
    assert 2 <= len(completed) <= 5
    assert not any(r["status"] == "ok" for r in summary_rows(out) if r["dir"] not in completed)
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    rs = summary_rows(out)
    assert len(rs) == 5 and all(r["status"] == "ok" for r in rs)
    for name, stamp in completed.items():
        p = out / name / "traces.h5"
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stamp  # never rerun or rewritten
    assert not list(out.glob("*/*.partial"))
    # and the resumed metrics are those of an uninterrupted run
    ref = tmp_path / "ref"
    subprocess.run([*cmd[:-5], "--out", str(ref), "--no-plots"], check=True, capture_output=True)
    a = {r["run_id"]: r["ise"] for r in rs}
    b = {r["run_id"]: r["ise"] for r in summary_rows(ref)}
    assert a == b


def test_worker_processes_die_with_a_killed_sweep(tmp_path):
    cmd, out = slow_sweep(tmp_path, "2,3", duration=60.0)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("*/traces.h5.partial"))) < 2:
        time.sleep(0.05)
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert children
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(1.0)
    alive = [c for c in children if os.path.exists(f"/proc/{c}") and
             "zombie" not in open(f"/proc/{c}/status").read().lower()]
    assert not alive
    assert not list(out.glob("*/traces.h5"))  # nothing incomplete carries the final name


def test_sigint_then_resume_reruns_the_interrupted_runs(tmp_path):
    cmd, out = slow_sweep(tmp_path, "2,3,4,5")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not any(
            json.loads(p.read_text())["status"] == "ok" for p in out.glob("*/summary.json")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C does: the whole process group
    proc.wait(timeout=60)
    statuses = [json.loads(p.read_text())["status"] for p in out.glob("*/summary.json")]
    assert "failed" not in statuses
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert all(r["status"] == "ok" for r in summary_rows(out)) and len(summary_rows(out)) == 4
