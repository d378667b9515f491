"""Issue 20, items 1 and 18: a closed output pipe or a full stderr stops only the printing (the
sweep and the comparison finish, summary.csv equals the disk, the exit code is the work's), and a
SIGTERM in the first seconds of ``run`` or in a sweep's build phase ends it with exit code 143
and a line saying what was interrupted and what was kept."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import PAPER_CONFIG, summary_rows, wait_for

PY = [sys.executable, "-m", "mmctl"]
SHORT = ["--set", "simulation.duration=60"]  # the paper's plant, a run of about 0.3 s


def _disk_status(run_dir: Path) -> str:
    """A run's status as its folder says it (what summary.csv must say)."""
    if not (run_dir / "summary.json").is_file():
        return "not run"
    s = json.loads((run_dir / "summary.json").read_text())
    if s["status"] in ("ok", "degraded"):
        return s["status"] if (run_dir / "traces.h5").is_file() else "not run"
    if s["status"] == "diverged":
        return "diverged"
    return "not run" if s["status"] == "interrupted" else "failed"


def _assert_csv_is_the_disk(out: Path) -> list[dict]:
    rows = summary_rows(out)
    for r in rows:
        assert r["status"].split(" at ")[0].split(":")[0] == _disk_status(out / r["dir"]), r
    return rows


def _first_line_then_close(cmd: list[str], **kw) -> tuple[str, int]:
    """``cmd 2>&1 | head -1``: read one line of the merged output, close the pipe, wait."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)
    first = proc.stdout.readline().decode()
    proc.stdout.close()
    return first, proc.wait(timeout=240)


def test_sweep_goes_on_when_its_output_pipe_closes(tmp_path):
    out = tmp_path / "bp"
    first, code = _first_line_then_close([*PY, "sweep", str(PAPER_CONFIG), *SHORT, "-p",
                                          "mpc.Np=2,3,4", "--no-plots", "--out", str(out)])
    assert first.startswith("[1/3]"), first
    rows = _assert_csv_is_the_disk(out)
    assert [r["status"] for r in rows] == ["ok"] * 3  # every run ran, and the table says so
    assert code == 0


def test_compare_goes_on_when_its_output_pipe_closes_and_its_exit_code_is_the_work(tmp_path):
    out = tmp_path / "c"
    first, code = _first_line_then_close([*PY, "compare", str(PAPER_CONFIG), *SHORT,
                                          "--controllers", "ism_minmax,minmax,nominal", "--out",
                                          str(out)])
    assert first.startswith("[1/3]"), first
    rows = _assert_csv_is_the_disk(out)
    assert all(r["status"] != "not run" for r in rows)
    table = summary_rows(out, "compare.csv")
    assert [r["controller"] for r in table] == ["ism_minmax", "minmax", "nominal"]
    assert (out / "compare.md").is_file() and (out / "compare_x.png").is_file()
    assert code == (0 if all(r["status"] == "ok" for r in table) else 1)


def test_sweep_with_stderr_on_dev_full_runs_everything(tmp_path):
    out = tmp_path / "full"
    with open("/dev/full", "w") as full:
        res = subprocess.run([*PY, "sweep", str(PAPER_CONFIG), *SHORT, "-p", "mpc.Np=2,3",
                              "--no-plots", "--out", str(out)], stdout=subprocess.PIPE,
                             stderr=full, text=True, timeout=240, check=False)
    assert res.returncode == 0, res.stdout
    assert "sweep written to" in res.stdout and "2 ok, 0 not ok" in res.stdout
    assert [r["status"] for r in _assert_csv_is_the_disk(out)] == ["ok", "ok"]


def test_run_with_both_streams_closed_keeps_its_exit_code(tmp_path):
    """A diverged run exits 1 even when nobody reads its output (it was 0: the closed pipe's)."""
    from conftest import TINY

    cfg = tmp_path / "div.yaml"  # NaN from the first step (tests/test_status.py)
    cfg.write_text(yaml.safe_dump({**TINY, "disturbance": {**TINY["disturbance"], "expr": [
        "log(t - 1)"]}, "ism": {**TINY["ism"], "enabled": False},
        "simulation": {**TINY["simulation"], "duration": 1.0}}))
    r, w = os.pipe()
    os.close(r)  # a reader that went away before the first line
    try:
        proc = subprocess.run([*PY, "run", str(cfg), "--no-plots", "--out", str(tmp_path / "r")],
                              stdout=w, stderr=w, timeout=120, check=False)
    finally:
        os.close(w)
    status = json.loads((tmp_path / "r" / "summary.json").read_text())["status"]
    assert status != "ok"
    assert proc.returncode == {"ok": 0, "degraded": 4, "diverged": 1}[status]


class _Pipe(io.StringIO):
    """A stream whose reader goes away after ``n`` writes."""

    def __init__(self, n: int, err: OSError) -> None:
        super().__init__()
        self.n, self.err = n, err

    def write(self, s: str) -> int:
        if self.n <= 0:
            raise self.err
        self.n -= 1
        return super().write(s)

    def fileno(self) -> int:
        raise io.UnsupportedOperation("no descriptor")


@pytest.mark.parametrize("err", [BrokenPipeError(32, "Broken pipe"), OSError(28, "No space left")])
def test_guarded_stream_drops_what_follows_a_failed_write(err):
    from mmctl.cli._common import GuardedStream

    inner = _Pipe(1, err)
    g = GuardedStream(inner)
    assert g.write("one\n") == 4 and g.lost is None
    assert g.write("two\n") == 4 and g.lost  # dropped, not raised
    g.write("three\n")
    g.flush()
    assert inner.getvalue() == "one\n"
    with pytest.raises(TypeError):
        g.write(b"bytes")  # a text stream (click tells text from binary streams this way)


# ------------------------------------------------------------------ item 18: an early SIGTERM
def _catches_sigterm(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = int(next(line for line in status.splitlines() if line.startswith("SigCgt:")).split()[1], 16)
    return bool(mask & (1 << (signal.SIGTERM - 1)))


def _loaded(pid: int, lib: str) -> bool:
    try:
        return lib in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def test_sigterm_while_run_starts_says_so(tmp_path):
    """SIGTERM once the process catches it but before the numerics are loaded (the first
    second or two of ``run``: imports, the configuration): exit 143 and a line, nothing written."""
    out = tmp_path / "r"
    proc = subprocess.Popen([*PY, "run", str(PAPER_CONFIG), *SHORT, "--no-plots", "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: proc.poll() is not None or
                 (_catches_sigterm(proc.pid) and not _loaded(proc.pid, "scipy")), timeout=60,
                 what="mmctl run catching SIGTERM before it loads scipy")
        assert not _loaded(proc.pid, "scipy"), "SIGTERM is caught only once the run is set up"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1].startswith("mmctl: stopped by SIGTERM while starting"), err
    assert "nothing was written" in err and "Traceback" not in err
    assert not out.exists()


def test_sigterm_while_a_sweep_is_built_says_so(tmp_path):
    out = tmp_path / "s"
    proc = subprocess.Popen([*PY, "sweep", str(PAPER_CONFIG), *SHORT, "-p",
                             "simulation.duration=linspace(10,60,3000)", "--no-plots", "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the command reads its YAML (libyaml is loaded: typer and the CLI's imports do not
        # load it), then checks the base and builds every run's config
        wait_for(lambda: proc.poll() is not None or (_loaded(proc.pid, "yaml/_yaml") and
                                                       _catches_sigterm(proc.pid)),
                 timeout=60, what="the sweep reading its configuration and catching SIGTERM")
        assert proc.poll() is None and not out.exists(), "the sweep was past its build phase"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("mmctl: stopped by SIGTERM while the sweep was built"), err
    assert "nothing was written" in line and not out.exists()
