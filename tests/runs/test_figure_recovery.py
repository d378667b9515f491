"""Issue 20, items 8 and 9: figures after a kill. A run SIGKILLed while it draws its figures is
complete but says ``plot_error``; a figure folder a killed run left (``.figures.partial-PID``)
does not stop ``--overwrite`` from recognising the run, ``mmctl plot RUN`` redraws, removes the
folders of dead processes and clears ``plot_error``; ``sweep --resume`` completes the missing
figures of complete runs that drew figures, and clears their ``plot_error``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import yaml
from conftest import PAPER_CONFIG, TINY, summary_rows, wait_for
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.runs.pipeline import NOT_DRAWN

PY = [sys.executable, "-m", "mmctl"]
runner = CliRunner()
FIGS = {"fig1.png", "fig2.png", "fig3.png", "fig4.png"}


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def _codes(s: dict) -> list[str]:
    return [w["code"] for w in s["warnings"]]


def test_a_run_killed_while_drawing_is_redrawn_by_plot_and_overwritable(tmp_path):
    run = tmp_path / "r"
    proc = subprocess.Popen([*PY, "run", str(PAPER_CONFIG), "--set", "simulation.duration=200",
                             "--out", str(run)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: proc.poll() is not None or (run / "fig1.png").exists(), timeout=240,
                 what="the run drawing its first figure")
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.communicate()
    s = _summary(run)
    assert (run / "traces.h5").is_file() and s["status"] == "ok"
    assert s["plot_error"] == NOT_DRAWN and "no_figures" in _codes(s)  # what a kill leaves
    dead, live = run / f".figures.partial-{_dead_pid()}", run / f".figures.partial-{os.getpid()}"
    for d in (dead, live):  # what mmctl's figure helper left when it was killed
        d.mkdir()
        (d / "fig1.png").write_bytes(b"\x89PNG half")

    res = runner.invoke(app, ["plot", str(run)])
    assert res.exit_code == 0, res.output
    assert FIGS <= {p.name for p in run.iterdir()}
    assert not dead.exists() and live.is_dir()  # a live process's folder is its own
    assert f"removed {dead}" in res.stderr and "plot_error cleared" in res.stderr
    s = _summary(run)
    assert "plot_error" not in s and "no_figures" not in _codes(s)
    assert _codes(s) == [c for c in _codes(s) if c != "no_figures"]

    res = runner.invoke(app, ["run", str(PAPER_CONFIG), "--set", "simulation.duration=60",
                              "--out", str(run), "--overwrite", "--no-plots"])
    assert res.exit_code == 0, res.output  # was: "not an mmctl run directory"
    assert not live.exists() and _summary(run)["status"] == "ok"


def test_overwrite_recognises_a_run_with_a_stale_figure_folder_and_nothing_else(tmp_path):
    run = tmp_path / "r"
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    assert runner.invoke(app, ["run", str(cfg), "--out", str(run), "--no-plots"]).exit_code == 0
    (run / f".figures.partial-{_dead_pid()}").mkdir()
    (run / "notes.txt").write_text("the user's")  # not mmctl's: still refused
    res = runner.invoke(app, ["run", str(cfg), "--out", str(run), "--overwrite", "--no-plots"])
    assert res.exit_code == 2 and "not an mmctl run directory" in res.stderr
    (run / "notes.txt").unlink()
    (tmp_path / "elsewhere").mkdir()
    link = run / ".figures.partial-1"  # a symbolic link is not a figure folder
    link.symlink_to(tmp_path / "elsewhere")
    res = runner.invoke(app, ["run", str(cfg), "--out", str(run), "--overwrite", "--no-plots"])
    assert res.exit_code == 2 and "not an mmctl run directory" in res.stderr
    link.unlink()
    res = runner.invoke(app, ["run", str(cfg), "--out", str(run), "--overwrite", "--no-plots"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "elsewhere").is_dir()


def _killed_while_drawing(run_dir: Path, keep: set[str]) -> None:
    """Leave a complete run as a SIGKILL during its figures leaves it: summary.json written with
    plot_error (before the figures), only the figures ``keep`` (one half written)."""
    for p in run_dir.glob("fig*.png"):
        if p.name not in keep:
            p.unlink()
    for name in list(keep)[:1]:
        (run_dir / name).write_bytes(b"\x89PNG half")
    s = _summary(run_dir)
    s["plot_error"] = NOT_DRAWN
    s["warnings"].append({"code": "no_figures", "message": NOT_DRAWN})
    (run_dir / "summary.json").write_text(json.dumps(s))


def test_resume_completes_the_figures_of_complete_runs(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    args = ["sweep", str(cfg), "-p", "mpc.Np=2,3", "--out", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    dirs = [out / r["dir"] for r in summary_rows(out)]
    _killed_while_drawing(dirs[0], {"fig1.png", "fig2.png"})  # 2 of 4, one half written
    (dirs[1] / "fig4.png").unlink()  # a figure deleted later: the run drew figures, one is missing
    traces = {d: (d / "traces.h5").stat().st_mtime_ns for d in dirs}

    res = runner.invoke(app, [*args, "--resume", "--no-plots"])
    assert res.exit_code == 0 and "figures completed" not in res.stdout  # --no-plots: none
    assert "plot_error" in _summary(dirs[0])

    res = runner.invoke(app, [*args, "--resume"])
    assert res.exit_code == 0, res.output
    assert "0 run now, 2 already done; figures completed for 2" in res.stdout, res.stdout
    for d in dirs:
        assert FIGS <= {p.name for p in d.iterdir()}, d
        assert (d / "fig1.png").stat().st_size > 1000  # the half-written one was redrawn
        s = _summary(d)
        assert "plot_error" not in s and "no_figures" not in _codes(s), d
        assert (d / "traces.h5").stat().st_mtime_ns == traces[d]  # kept, not rerun
    rows = summary_rows(out)
    assert all(r["status"] == "ok" and "no_figures" not in r["warnings"] for r in rows)

    res = runner.invoke(app, [*args, "--resume"])
    assert res.exit_code == 0 and "figures completed" not in res.stdout  # nothing left to do


def test_resume_draws_no_figures_for_runs_made_without_them(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    args = ["sweep", str(cfg), "-p", "mpc.Np=2,3", "--out", str(out)]
    assert runner.invoke(app, [*args, "--no-plots"]).exit_code == 0
    res = runner.invoke(app, [*args, "--resume"])
    assert res.exit_code == 0 and "figures completed" not in res.stdout
    assert not list(out.glob("*/fig*.png"))
