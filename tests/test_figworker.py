"""The figure helper of ``mmctl run`` (mmctl.figworker): the same figures as ``mmctl plot``,
a fallback when it dies, and no helper outliving a killed run. Real processes and signals;
every wait is on a condition."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import PAPER_CONFIG, wait_for

from mmctl import figworker
from mmctl.rundir import run_is_complete

pytestmark = pytest.mark.skipif(not figworker.available(), reason="figure helpers need Linux fork")

SHORT = ["--set", "simulation.duration=60"]



def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie left to an init that does not reap counts as gone)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            state = next(ln for ln in fh if ln.startswith("State:"))
    except (FileNotFoundError, StopIteration, ProcessLookupError):
        return False
    return "Z" not in state.split()[1]


def _script(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "run.py"
    p.write_text("import os, sys, time\nfrom pathlib import Path\n" + body +
                 "\nsys.argv = ['mmctl', *sys.argv[1:]]\nfrom mmctl.cli import main\nmain()\n")
    return p


def _blocked_drawers_script(tmp_path: Path, pids: Path) -> Path:
    """A run whose two drawers each write their pid into ``pids`` and then never finish."""
    pids.mkdir()
    return _script(tmp_path, f"""
import mmctl.figworker as fw  # (not mmctl.plots: numpy's threads would prevent the fork)
def draw(*a, **k):  # runs in the drawers: announce, then never finish
    Path({str(pids)!r}, str(os.getpid())).write_text("")
    while True:
        time.sleep(0.01)
fw._draw = draw
""")


def test_the_helpers_draw_the_same_figures_as_mmctl_plot(tmp_path):
    out, redrawn = tmp_path / "r", tmp_path / "p"
    res = subprocess.run([sys.executable, "-m", "mmctl", "run", str(PAPER_CONFIG), *SHORT,
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["plot_helper"] is True and "plot_error" not in s
    assert not [p for p in out.iterdir() if p.name.startswith(figworker.PARTIAL_PREFIX)]
    res = subprocess.run([sys.executable, "-m", "mmctl", "plot", str(out), "--out", str(redrawn)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    for k in (1, 2, 3, 4):
        assert (out / f"fig{k}.png").read_bytes() == (redrawn / f"fig{k}.png").read_bytes(), k
    assert not (out / "fig5.png").exists()  # the linear plant has no fig5


def test_a_dead_helper_leaves_the_figures_to_the_run(tmp_path):
    out = tmp_path / "r"
    script = _script(tmp_path, """
import signal
import mmctl.figworker as fw
fw.prestart()
pid = fw._PRESTARTED.pid
os.kill(pid, signal.SIGKILL)
os.waitpid(pid, 0)
""")
    res = subprocess.run([sys.executable, str(script), "run", str(PAPER_CONFIG), *SHORT,
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["plot_helper"] is False and "plot_error" not in s
    assert all((out / f"fig{k}.png").stat().st_size > 10_000 for k in (1, 2, 3, 4))


def test_no_helper_outlives_a_killed_run(tmp_path):
    """SIGKILL of the run while both drawers draw: they die with it (parent-death signal)."""
    out, pids = tmp_path / "r", tmp_path / "pids"
    script = _blocked_drawers_script(tmp_path, pids)
    proc = subprocess.Popen([sys.executable, str(script), "run", str(PAPER_CONFIG), *SHORT,
                             "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: len(list(pids.iterdir())) == 2, what="both drawers to start")
        drawers = [int(p.name) for p in pids.iterdir()]
        assert all(_alive(p) for p in drawers)
        proc.kill()
        proc.wait(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
    wait_for(lambda: not any(_alive(p) for p in drawers), timeout=60, what="the drawers to die")
    s = json.loads((out / "summary.json").read_text())
    assert run_is_complete(out) and s["plot_error"].startswith("figures not drawn")


def test_sigterm_while_the_helpers_draw_stops_them(tmp_path):
    out, pids = tmp_path / "r", tmp_path / "pids"
    script = _blocked_drawers_script(tmp_path, pids)
    proc = subprocess.Popen([sys.executable, str(script), "run", str(PAPER_CONFIG), *SHORT,
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        wait_for(lambda: len(list(pids.iterdir())) == 2, what="both drawers to start")
        drawers = [int(p.name) for p in pids.iterdir()]
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
    assert proc.returncode == 143, err
    assert "the run is complete" in err and "Traceback" not in err
    wait_for(lambda: not any(_alive(p) for p in drawers), timeout=60, what="the drawers to die")
    s = json.loads((out / "summary.json").read_text())
    assert s["plot_error"] == "interrupted by SIGTERM while drawing the figures"
    assert not [p for p in out.iterdir() if p.name.startswith(figworker.PARTIAL_PREFIX)]


def test_prestart_forks_only_a_single_threaded_process():
    import threading

    ev = threading.Event()
    t = threading.Thread(target=ev.wait)
    t.start()
    try:
        figworker.prestart()
        assert figworker.take() is None
    finally:
        ev.set()
        t.join()
