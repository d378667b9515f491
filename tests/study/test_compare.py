"""mmctl compare: several controllers on one plant, metrics table and overlay figures."""


from __future__ import annotations

import csv
import json

import pytest
from conftest import PAPER_CONFIG, short_paper, write
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import read_yaml


def test_compare_writes_table_and_overlays(paper_raw, tmp_path):
    cfg = write(tmp_path, short_paper(paper_raw, duration=45.0))
    out = tmp_path / "cmp"
    res = CliRunner().invoke(app, ["compare", str(cfg), "-c", "ism_minmax,minmax,nominal",
                                   "-o", str(out), "-w", "2"])
    assert res.exit_code == 0, res.output
    with (out / "compare.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["controller"] for r in rows] == ["ism_minmax", "minmax", "nominal"]
    assert all(r["status"] == "ok" for r in rows)
    by = {r["controller"]: r for r in rows}
    for r in rows:  # the table is the runs' own summaries, not a recomputation
        s = json.loads((out / r["dir"] / "summary.json").read_text())
        assert float(r["ise"]) == s["ise"] and float(r["input_effort"]) == s["input_effort"]
        assert float(r["time_per_sample_ms"]) == 1e3 * s["time_per_sample"]
    assert by["minmax"]["max_abs_s"] == "n/a" and float(by["ism_minmax"]["max_abs_s"]) < 2e-3
    for r in rows:
        assert float(r["time_per_sample_ms"]) > 0 and float(r["input_effort"]) > 0
    md = (out / "compare.md").read_text()
    assert md.count("\n") == 2 + len(rows) and "ISE" in md and "time per sample" in md
    for sig in ("x", "u0", "u", "s", "J"):
        assert (out / f"compare_{sig}.png").stat().st_size > 10_000
    assert not (out / "compare_h.png").exists()  # linear plant: no levels
    # each controller is an ordinary run folder, with the kind recorded
    for r in rows:
        assert read_yaml(out / r["dir"] / "config.yaml")["controller"]["kind"] == r["controller"]


def test_compare_on_the_nonlinear_plant_overlays_levels_and_flows(tmp_path):
    from conftest import ROOT

    raw = read_yaml(ROOT / "configs" / "four_tank_nonlinear.yaml")
    raw["simulation"].update(duration=30.0)
    out = tmp_path / "cmp"
    res = CliRunner().invoke(app, ["compare", str(write(tmp_path, raw)), "-c", "ism_minmax,nominal",
                                   "-o", str(out)])
    assert res.exit_code == 0, res.output
    for sig in ("h", "q"):
        assert (out / f"compare_{sig}.png").stat().st_size > 10_000


@pytest.mark.parametrize("kinds", ["ism_minmax,bogus", "", "minmax,minmax"])
def test_bad_controller_lists_exit_2(kinds, tmp_path):
    res = CliRunner().invoke(app, ["compare", str(PAPER_CONFIG), "-c", kinds, "-o",
                                   str(tmp_path / "x")])
    assert res.exit_code == 2, res.output
    assert "--controllers" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "x").exists()


def test_compare_into_an_existing_file_exits_2(tmp_path):
    f = tmp_path / "afile"
    f.write_text("mine")
    res = CliRunner().invoke(app, ["compare", str(PAPER_CONFIG), "-c", "ism_minmax", "-o", str(f)])
    assert res.exit_code == 2, res.output
    assert "not a folder" in res.output and f.read_text() == "mine"


@pytest.mark.parametrize("config", ["four_tank.yaml", "four_tank_nonlinear.yaml"])
def test_every_controller_kind_runs_through_the_real_compare_cli(config, tmp_path):
    """``mmctl compare -c <every kind>`` as a subprocess, on the linear multi-model and on the
    physical (nonlinear) plant, short runs: every kind completes with an ordinary run folder."""
    import subprocess
    import sys

    from conftest import ROOT

    from mmctl.config import CONTROLLER_KINDS

    out = tmp_path / "cmp"
    res = subprocess.run([sys.executable, "-m", "mmctl", "compare", str(ROOT / "configs" / config),
                          "-c", ",".join(CONTROLLER_KINDS), "-o", str(out), "-w", "2",
                          "--set", "simulation.duration=45", "--set", "simulation.step=0.005"],
                         capture_output=True, text=True, timeout=600, check=False)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    with (out / "compare.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["controller"] for r in rows] == list(CONTROLLER_KINDS)
    for r in rows:
        assert r["status"] == "ok", r
        solved, softened, retried, fallback, failed = map(int, r["samples"].split("/"))
        assert solved + softened + retried == 3 and fallback == failed == 0, r  # t = 0, 15, 30 s
        assert r["why"] == ""
        assert float(r["time_per_sample_ms"]) > 0
        s = json.loads((out / r["dir"] / "summary.json").read_text())
        assert s["controller"] == r["controller"]
