"""mmctl sweep / summarize: the grammar, sweep files, executors (local pool and Dask, a failed
Dask start), the failure policy, the run-count cap."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest
import yaml
from conftest import BROKEN_A, MMCTL, ROOT, TINY, summary_rows
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.errors import ConfigError
from mmctl.study.grammar import parse_param, parse_values, read_sweep_file, split_values
from mmctl.study.spec import build_sweep
from mmctl.study.table import TIMING

runner = CliRunner()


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def test_failed_dask_start_leaves_nothing_then_the_retry_runs(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    args = ["sweep", str(cfg), "-p", "mpc.Np=2,3", "--out", str(out), "--no-plots",
            "--executor", "dask", "--workers", "2"]
    env = {**os.environ, "MMCTL_DASK_TIMEOUT": "2"}
    res = subprocess.run([*MMCTL, *args, "--scheduler", f"tcp://127.0.0.1:{_free_port()}"],
                         capture_output=True, text=True, check=False, env=env)
    assert res.returncode == 2 and "Dask scheduler" in res.stderr, res.stdout + res.stderr
    assert not out.exists()
    no_dask = ("import sys; sys.modules['dask'] = None; sys.modules['dask.distributed'] = None; "
               "from mmctl.cli import main; sys.argv = ['mmctl', *sys.argv[1:]]; main()")
    out.mkdir()  # an empty folder given by the user stays as it was
    res = subprocess.run([sys.executable, "-c", no_dask, *args], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 2 and "mmctl[dask]" in res.stderr, res.stdout + res.stderr
    assert out.is_dir() and not any(out.iterdir())
    res = subprocess.run([*MMCTL, *args], capture_output=True, text=True, check=False)  # a real LocalCluster
    assert res.returncode == 0, res.stdout + res.stderr
    assert [r["status"] for r in summary_rows(out)] == ["ok", "ok"]


def test_run_count_cap_is_checked_before_the_grid_is_built(tmp_path):
    t0 = time.monotonic()
    res = subprocess.run([*MMCTL, "sweep", "configs/four_tank.yaml", "-p", "seed=range(100000)", "-p",
                          "mpc.Np=range(1,1000)", "--dry-run"], capture_output=True, text=True,
                         check=False, timeout=60, cwd=ROOT)
    assert res.returncode == 2 and "at most 100000 runs" in res.stderr and "99900000" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    for text in ("range(10000000000000)", "range(0, 1, 1e-300)", "linspace(0, 1, 10000000000)",
                 "range(" + "9" * 5000 + ")"):
        res = subprocess.run([*MMCTL, "sweep", "configs/four_tank.yaml", "-p", f"seed={text}", "--dry-run"],
                             capture_output=True, text=True, check=False, timeout=60,
                             cwd=ROOT)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert time.monotonic() - t0 < 30
