"""Issue 20, item 16: ``summarize`` and ``--stats`` read the disk (a run whose trace or
summary was deleted or damaged is not ``ok``), and the ensemble skips a trace whose ``t`` is
reversed, huge or NaN with a clear line."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import TINY, summary_rows
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory) -> Path:
    """A real sweep of four ok runs of the TINY config."""
    base = tmp_path_factory.mktemp("stale")
    cfg = base / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(copy.deepcopy(TINY)))
    out = base / "S"
    res = runner.invoke(app, ["sweep", str(cfg), "-p", "mpc.Np=3,4,5,6", "--out", str(out),
                              "--no-plots"])
    assert res.exit_code == 0, res.output
    rows = summary_rows(out)
    assert [r["status"] for r in rows] == ["ok"] * 4
    return out


@pytest.fixture
def sweep(sweep_dir, tmp_path) -> tuple[Path, list[dict]]:
    out = tmp_path / "S"
    shutil.copytree(sweep_dir, out)
    return out, summary_rows(out)


def _damage(run: Path, how: str) -> None:
    if how == "trace deleted":
        (run / "traces.h5").unlink()
    elif how == "summary deleted":
        (run / "summary.json").unlink()
    elif how == "summary damaged":
        (run / "summary.json").write_text('{"status": "ok", "ise": ')
    elif how == "summary of another status":
        s = json.loads((run / "summary.json").read_text())
        s["status"] = "diverged"
        (run / "summary.json").write_text(json.dumps(s))
    else:
        shutil.rmtree(run)


HOW = ["trace deleted", "summary deleted", "summary damaged", "summary of another status",
       "folder deleted"]


@pytest.mark.parametrize("how", HOW)
def test_summarize_reports_a_run_the_disk_no_longer_holds_as_stale(sweep, how):
    out, rows = sweep
    _damage(out / rows[1]["dir"], how)
    res = runner.invoke(app, ["summarize", str(out), "--columns", "name,status"])
    assert res.exit_code == 0, res.output
    assert f"mmctl: note: stale run {rows[1]['name']}: " in res.output
    table = [line for line in res.output.splitlines() if rows[1]["name"] in line
             and "note" not in line]
    assert table and "stale" in table[0] and " ok " not in table[0]


@pytest.mark.parametrize("how", HOW)
def test_stats_count_a_stale_run_as_failed_not_ok(sweep, how):
    out, rows = sweep
    _damage(out / rows[2]["dir"], how)
    res = runner.invoke(app, ["summarize", str(out), "--stats"])
    assert res.exit_code == 0, res.output
    assert "stale run" in res.output
    stats = summary_rows(out, "stats.csv")
    assert stats
    for r in stats:  # one group per mpc.Np: the stale run's is failed, the others ok
        stale = r["mpc.Np"] == rows[2]["mpc.Np"]
        assert float(r["frac_ok"]) == (0.0 if stale else 1.0)
        assert float(r["frac_failed"]) == (1.0 if stale else 0.0)
        if r["metric"] == "ise":
            assert int(r["count"]) == (0 if stale else 1)


def test_the_ensemble_names_a_stale_run_it_does_not_draw(sweep, tmp_path):
    out, rows = sweep
    _damage(out / rows[3]["dir"], "trace deleted")
    res = runner.invoke(app, ["plot", str(out), "--ensemble", "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    assert f"mmctl: note: {rows[3]['name']} is not drawn (stale: traces.h5 is missing" \
        in res.output


def test_an_intact_sweep_has_no_stale_run(sweep):
    out, _ = sweep
    res = runner.invoke(app, ["summarize", str(out), "--stats"])
    assert res.exit_code == 0 and "stale" not in res.output
    assert all(float(r["frac_ok"]) == 1.0 for r in summary_rows(out, "stats.csv"))


def _set_t(path: Path, how: str) -> None:
    with h5py.File(path, "r+") as f:
        t = f["t"][()]
        if how == "reversed":
            t = t[::-1].copy()
        elif how == "1e300":
            t[-1] = 1e300
        elif how == "scaled":
            t = t * 1e300
        else:
            t[len(t) // 2] = np.nan
        f["t"][...] = t


@pytest.mark.parametrize("how", ["reversed", "1e300", "scaled", "nan"])
def test_the_ensemble_skips_a_trace_whose_t_is_not_a_time_axis(sweep, how, tmp_path):
    out, rows = sweep
    _set_t(out / rows[0]["dir"] / "traces.h5", how)
    res = runner.invoke(app, ["plot", str(out), "--ensemble", "--out", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    notes = [line for line in res.output.splitlines() if line.startswith("mmctl: note:")]
    assert len(notes) == 1 and rows[0]["name"] in notes[0] and "is not drawn (t " in notes[0]
    assert (tmp_path / "e" / "ensemble.png").is_file()
    from mmctl.api import ensemble_bands

    ens = ensemble_bands(out)
    assert ens.runs == 3 and np.isfinite(ens.t).all() and ens.t[-1] <= TINY["simulation"][
        "duration"]
