"""Issue 20, item 3: the files inside a sweep folder (sweep.yaml, every run's summary.json and
config.yaml, summary.csv, traces.h5) are read only when they are regular files within their
size caps: a FIFO never hangs mmctl, /dev/zero or a 2 GB sparse file never fills the memory;
each is one clear line (exit 2) naming the file, or a damaged run that is rerun. Stale
temporaries of a killed writer (NAME.tmp-PID-HEX) change nothing."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mmctl.cli import app

PY = [sys.executable, "-m", "mmctl"]
TIMEOUT = 120  # s: a hang fails the test instead of hanging it


def bounded(fn, timeout: float = TIMEOUT):
    """``fn()`` in a daemon thread: its result, or a failure when it is not done within
    ``timeout`` s (a read blocked on a FIFO fails the test instead of hanging it)."""
    out: list = []

    def target():
        try:
            out.append((True, fn()))
        except BaseException as exc:  # re-raised in the test
            out.append((False, exc))

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    assert out, f"{fn} still blocked after {timeout} s"
    ok, value = out[0]
    if not ok:
        raise value
    return value


def run_cli(*args) -> subprocess.CompletedProcess:
    """The real CLI in a process (a FIFO that blocked would block the test's own process)."""
    return subprocess.run([*PY, *map(str, args)], capture_output=True, text=True,
                          timeout=TIMEOUT, stdin=subprocess.DEVNULL)


def resume(sweep: Path, tmp_path: Path) -> list[str]:
    return ["sweep", tmp_path / "tiny.yaml", "-p", "mpc.Np=4,5", "--no-plots", "--out", sweep,
            "--resume"]


def one_line(res: subprocess.CompletedProcess, code: int, *words: str) -> str:
    assert res.returncode == code, (res.stdout, res.stderr)
    assert "Traceback" not in res.stderr and "MemoryError" not in res.stderr, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def runs(sweep: Path) -> list[Path]:
    return sorted(p for p in sweep.iterdir() if (p / "traces.h5").is_file())


def replace_with(path: Path, kind: str) -> None:
    path.unlink(missing_ok=True)
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "zero":
        path.symlink_to("/dev/zero")
    else:  # a sparse file of 2 GB: no disk used, too large to read
        with open(path, "wb") as fh:
            fh.truncate(2 * 10**9)


# ----------------------------------------------------------------- sweep.yaml
@pytest.mark.parametrize("kind", ["fifo", "zero", "sparse"])
def test_a_sweep_yaml_that_is_no_small_regular_file_is_one_line(sweep_copy, tmp_path, kind):
    replace_with(sweep_copy / "sweep.yaml", kind)
    one_line(run_cli(*resume(sweep_copy, tmp_path)), 2, "run error", "sweep.yaml",
             "not a readable sweep file")


# ----------------------------------------------------------------- a run's summary.json
@pytest.mark.parametrize("kind", ["fifo", "zero", "sparse"])
def test_a_run_summary_that_is_no_small_regular_file_is_a_damaged_run(sweep_copy, tmp_path,
                                                                       kind):
    """--resume does not hang on it nor read it whole: the run is damaged, rerun, and the
    note says why."""
    run = runs(sweep_copy)[0]
    replace_with(run / "summary.json", kind)
    res = run_cli(*resume(sweep_copy, tmp_path))
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and "MemoryError" not in res.stderr
    note = [ln for ln in res.stderr.splitlines() if "was damaged" in ln]
    what = {"fifo": "a FIFO", "zero": "a device", "sparse": "2,000,000,000 bytes"}[kind]
    assert len(note) == 1 and "mpc.Np=4" in note[0] and f"summary.json is {what}" in note[0], \
        res.stderr
    assert "1 run now, 1 already done" in res.stdout
    assert (run / "summary.json").is_file() and not (run / "summary.json").is_symlink()


def test_a_run_whose_config_is_a_fifo_is_rerun_not_waited_for(sweep_copy, tmp_path):
    run = runs(sweep_copy)[0]
    replace_with(run / "config.yaml", "fifo")
    res = run_cli(*resume(sweep_copy, tmp_path))
    assert res.returncode == 0, res.stderr
    assert any("was damaged" in ln and "config.yaml" in ln for ln in res.stderr.splitlines()), \
        res.stderr


def test_summarize_of_runs_is_bounded_by_the_summary_cap(sweep_copy):
    """run_is_complete and the sweep reader see a FIFO summary.json as no summary."""
    from mmctl.runs.directory import MAX_SUMMARY_BYTES, read_summary, run_is_complete

    run = runs(sweep_copy)[0]
    assert run_is_complete(run)
    replace_with(run / "summary.json", "fifo")
    assert not bounded(lambda: run_is_complete(run))
    assert bounded(lambda: read_summary(run)) == (None, "summary.json is a FIFO")
    (run / "summary.json").unlink()
    (run / "summary.json").write_text("[" * 100_000)  # deeper than the JSON parser goes
    assert read_summary(run) == (None, "summary.json does not parse")
    (run / "summary.json").write_text('{"status": "ok"}' + " " * MAX_SUMMARY_BYTES)
    assert read_summary(run)[1].startswith("summary.json is ")


# ----------------------------------------------------------------- summary.csv
@pytest.mark.parametrize("kind", ["fifo", "zero", "sparse"])
def test_summarize_refuses_a_summary_csv_that_is_no_small_regular_file(sweep_copy, kind):
    replace_with(sweep_copy / "summary.csv", kind)
    for args in (["summarize", sweep_copy], ["summarize", sweep_copy, "--stats"],
                 ["plot", sweep_copy, "--ensemble"]):
        one_line(run_cli(*args), 2, "config error", "summary.csv", "expected a regular "
                 "summary.csv of at most")


def test_the_api_reads_tables_within_the_cap(sweep_copy):
    pytest.importorskip("pandas")
    from mmctl.api import _csv
    from mmctl.errors import ConfigError

    assert list(_csv(sweep_copy / "summary.csv")["mpc.Np"]) == [4, 5]
    replace_with(sweep_copy / "summary.csv", "fifo")
    with pytest.raises(ConfigError, match=r"summary\.csv"):
        bounded(lambda: _csv(sweep_copy / "summary.csv"))


# ----------------------------------------------------------------- traces.h5
def test_a_trace_that_is_a_fifo_is_skipped_by_the_ensemble(sweep_copy):
    run = runs(sweep_copy)[0]
    replace_with(run / "traces.h5", "fifo")
    res = run_cli("plot", sweep_copy, "--ensemble")
    assert res.returncode == 0, res.stderr
    assert "a FIFO" in res.stderr and "not drawn" in res.stderr, res.stderr


# ----------------------------------------------------------------- stale temporaries
def test_stale_temporaries_do_not_break_resume_summarize_or_overwrite(sweep_copy, tmp_path):
    """What a writer killed mid-write leaves (NAME.tmp-PID-HEX) beside summary.csv, sweep.yaml,
    a summary.json or a figure: resume keeps the runs, summarize reads the table, a run folder
    is still a run (--overwrite replaces it)."""
    run = runs(sweep_copy)[0]
    for p in (sweep_copy / "summary.csv.tmp-999999-deadbeef",
              sweep_copy / "sweep.yaml.tmp-999999-deadbeef",
              run / "summary.json.tmp-999999-deadbeef", run / "fig1.png.tmp-999999-deadbeef"):
        p.write_text("half a file")
    r = CliRunner().invoke(app, [str(a) for a in resume(sweep_copy, tmp_path)])
    assert r.exit_code == 0 and "2 already done" in r.output, r.output
    r = CliRunner().invoke(app, ["summarize", str(sweep_copy)])
    assert r.exit_code == 0, r.output
    from mmctl.runs.directory import _is_run_dir

    assert _is_run_dir(run)
    r = CliRunner().invoke(app, ["run", str(tmp_path / "tiny.yaml"), "--out", str(run),
                                 "--overwrite", "--no-plots"])
    assert r.exit_code == 0, r.output
