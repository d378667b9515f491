"""mmctl plot: figures from a lone traces.h5, sweep metric plots, run comparisons."""


from __future__ import annotations

import json
import shutil
import subprocess
import sys

import matplotlib.image as mpimg
import pytest
import yaml
from conftest import PAPER_CONFIG, TINY
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("plots")
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    runs = []
    for np_ in (2, 6):
        out = d / f"run{np_}"
        res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots", "--set",
                                  f"mpc.Np={np_}"])
        assert res.exit_code == 0, res.output
        runs.append(out)
    return d, runs


def test_plot_redraws_from_a_lone_trace_png_and_pdf(two_runs, tmp_path):
    _, runs = two_runs
    lone = tmp_path / "elsewhere" / "traces.h5"
    lone.parent.mkdir()
    shutil.copy(runs[0] / "traces.h5", lone)  # no config.yaml, no summary: the trace alone
    out = tmp_path / "figs"
    res = runner.invoke(app, ["plot", str(lone), "--out", str(out), "--format", "png,pdf"])
    assert res.exit_code == 0, res.output
    for k in range(1, 5):
        assert (out / f"fig{k}.png").stat().st_size > 10_000
        pdf = (out / f"fig{k}.pdf").read_bytes()
        assert pdf.startswith(b"%PDF") and len(pdf) > 5_000
        img = mpimg.imread(out / f"fig{k}.png")
        assert img[..., :3].std() > 0.05


def test_plot_selected_figures_into_run_dir(two_runs):
    _, runs = two_runs
    res = runner.invoke(app, ["plot", str(runs[1]), "--fig", "2,4", "--format", "svg"])
    assert res.exit_code == 0, res.output
    assert (runs[1] / "fig2.svg").is_file() and (runs[1] / "fig4.svg").is_file()
    assert not (runs[1] / "fig1.svg").exists()


def test_compare(two_runs, tmp_path):
    _, runs = two_runs
    res = runner.invoke(app, ["plot", "--compare", str(runs[0]), str(runs[1]), "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert mpimg.imread(tmp_path / "compare.png").shape[0] > 400


def test_sweep_metric_plot(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    sweep = tmp_path / "s"
    res = runner.invoke(app, ["sweep", str(cfg), "-p", "mpc.Np=2,4", "-p", "ism.enabled=true,false",
                              "--out", str(sweep), "--no-plots", "--workers", "2"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["plot", str(sweep), "--x", "mpc.Np", "--metric", "ise", "--hue",
                              "ism.enabled", "--format", "png,pdf"])
    assert res.exit_code == 0, res.output
    assert (sweep / "ise_vs_mpc.Np_by_ism.enabled.png").is_file()
    assert (sweep / "ise_vs_mpc.Np_by_ism.enabled.pdf").is_file()
    res = runner.invoke(app, ["plot", str(sweep), "--x", "mpc.Np", "--metric", "nope"])
    assert res.exit_code == 2 and "--metric" in res.output


@pytest.mark.parametrize(("args", "key"), [(["/nonexistent/traces.h5"], "PATH"),
                                           (["--format", "gif", "X"], "--format"),
                                           (["--fig", "7", "X"], "--fig")])
def test_plot_errors(tmp_path, two_runs, args, key):
    _, runs = two_runs
    args = [str(runs[0]) if a == "X" else a for a in args]
    res = runner.invoke(app, ["plot", *args])
    assert res.exit_code == 2 and key in res.output, res.output


def test_plot_refuses_a_non_trace(tmp_path):
    bad = tmp_path / "traces.h5"
    bad.write_text("not hdf5")
    res = runner.invoke(app, ["plot", str(bad)])
    assert res.exit_code == 2 and "PATH" in res.output and "Traceback" not in res.output


def test_the_run_draws_the_same_figures_as_mmctl_plot(tmp_path):
    """``mmctl run`` draws its figures in its own process from the committed trace: the same
    bytes as ``mmctl plot`` of that run, and no staging folder left behind."""
    out, redrawn = tmp_path / "r", tmp_path / "p"
    res = subprocess.run([sys.executable, "-m", "mmctl", "run", str(PAPER_CONFIG), "--set",
                          "simulation.duration=60", "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert "plot_error" not in s and s["plot_time"] > 0
    assert sorted(p.name for p in out.iterdir()) == [
        "config.yaml", "fig1.png", "fig2.png", "fig3.png", "fig4.png", "summary.json", "traces.h5"]
    res = subprocess.run([sys.executable, "-m", "mmctl", "plot", str(out), "--out", str(redrawn)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    for k in (1, 2, 3, 4):
        assert (out / f"fig{k}.png").read_bytes() == (redrawn / f"fig{k}.png").read_bytes(), k
