"""Issue 20, item 2: no write of mmctl follows a symbolic link planted in its output folders
(stats.csv/.md, summary.csv, sweep.yaml, figures, ensemble.png, the trace, worker logs, lock
files), and ``plot --ensemble`` never follows summary.csv's ``dir`` out of the sweep folder."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mmctl.cli import app

PRECIOUS = "precious\n"


def victim(tmp_path: Path) -> Path:
    v = tmp_path / "victim"
    v.write_text(PRECIOUS)
    return v


def invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def one_error_line(res, code: int, *words: str) -> str:
    """The command exited ``code`` with one error line (no traceback) naming ``words``."""
    assert res.exit_code == code, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    lines = [ln for ln in res.output.splitlines() if ln.startswith("mmctl:")]
    assert lines and "Traceback" not in res.output, res.output
    for w in words:
        assert w in lines[-1], lines[-1]
    return lines[-1]


def first_run(sweep: Path) -> Path:
    return next(p for p in sorted(sweep.iterdir()) if (p / "traces.h5").is_file())


def rewrite_dirs(sweep: Path, dirs: list[str]) -> None:
    """summary.csv with its ``dir`` cells replaced by ``dirs`` (row by row)."""
    with open(sweep / "summary.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    for r, d in zip(rows, dirs, strict=True):
        r["dir"] = d
    with open(sweep / "summary.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


# ----------------------------------------------------------------- summarize --stats
def test_links_at_the_old_temporary_names_of_stats_are_not_followed(sweep_copy, tmp_path):
    v = victim(tmp_path)
    for name in ("stats.csv.tmp", "stats.md.tmp"):
        (sweep_copy / name).symlink_to(v)
    res = invoke("summarize", sweep_copy, "--stats")
    assert res.exit_code == 0, res.output
    assert v.read_text() == PRECIOUS
    assert (sweep_copy / "stats.csv").is_file() and not (sweep_copy / "stats.csv").is_symlink()


@pytest.mark.parametrize("name", ["stats.csv", "stats.md"])
def test_a_link_at_a_stats_file_is_refused_with_one_line(sweep_copy, tmp_path, name):
    v = victim(tmp_path)
    (sweep_copy / name).symlink_to(v)
    one_error_line(invoke("summarize", sweep_copy, "--stats"), 2, name, "symbolic link")
    assert v.read_text() == PRECIOUS and (sweep_copy / name).is_symlink()


# ----------------------------------------------------------------- sweep --resume
def test_links_at_the_old_temporaries_of_a_sweep_are_not_followed(sweep_copy, tmp_path):
    v = victim(tmp_path)
    for name in ("summary.csv.tmp", "sweep.yaml.tmp"):
        (sweep_copy / name).symlink_to(v)
    res = invoke("sweep", tmp_path / "tiny.yaml", "-p", "mpc.Np=4,5", "--no-plots", "--out",
                 sweep_copy, "--resume")
    assert res.exit_code in (0, 1), res.output
    assert "2 already done" in res.output
    assert v.read_text() == PRECIOUS


@pytest.mark.parametrize("name", ["summary.csv", "sweep.yaml"])
def test_a_link_at_a_sweep_file_stops_the_resume_before_any_run(sweep_copy, tmp_path, name):
    """The link is refused with one line (exit 2); the victim keeps its content."""
    v = tmp_path / "victim"
    shutil.copy(sweep_copy / name, v)  # a readable sweep.yaml: the write is what is refused
    before = v.read_bytes()
    (sweep_copy / name).unlink()
    (sweep_copy / name).symlink_to(v)
    shutil.rmtree(first_run(sweep_copy))  # a run to do: nothing may run
    res = invoke("sweep", tmp_path / "tiny.yaml", "-p", "mpc.Np=4,5", "--no-plots", "--out",
                 sweep_copy, "--resume")
    one_error_line(res, 2, name, "symbolic link")
    assert v.read_bytes() == before
    assert len([p for p in sweep_copy.iterdir() if (p / "traces.h5").exists()]) == 1


def test_a_dangling_link_at_the_sweep_lock_creates_nothing(sweep_copy, tmp_path):
    lock = sweep_copy / ".locks" / "sweep.lock"
    lock.unlink()
    target = tmp_path / "created-through-the-link"
    lock.symlink_to(target)
    res = invoke("sweep", tmp_path / "tiny.yaml", "-p", "mpc.Np=4,5", "--no-plots", "--out",
                 sweep_copy, "--resume")
    one_error_line(res, 2, "sweep.lock", "symbolic link")
    assert not target.exists()


def test_a_worker_log_never_follows_a_planted_link(tmp_path):
    """A worker's stderr log (DIR/.logs/worker-PID.log, a guessable name) is opened with
    O_NOFOLLOW: a link planted there is not written through (the worker logs to nowhere)."""
    v = victim(tmp_path)
    logs = tmp_path / ".logs"
    logs.mkdir()
    code = ("import os, sys\nfrom pathlib import Path\n"
            "from mmctl.study.executors import _redirect_stderr\n"
            f"Path({str(logs)!r}, f'worker-{{os.getpid()}}.log').symlink_to({str(v)!r})\n"
            f"_redirect_stderr({str(logs)!r})\n"
            "print('written through the link', file=sys.stderr, flush=True)\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    assert v.read_text() == PRECIOUS


# ----------------------------------------------------------------- figures
def test_a_link_at_a_run_figure_is_refused(sweep_copy, tmp_path):
    run = first_run(sweep_copy)
    v = victim(tmp_path)
    (run / "fig1.png").symlink_to(v)
    one_error_line(invoke("plot", run, "--fig", "1"), 2, "fig1.png", "symbolic link")
    assert v.read_text() == PRECIOUS
    assert not [p for p in run.iterdir() if ".tmp-" in p.name]


def test_a_figure_is_saved_whole_as_png(sweep_copy):
    run = first_run(sweep_copy)
    res = invoke("plot", run, "--fig", "1")
    assert res.exit_code == 0, res.output
    assert (run / "fig1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in run.iterdir() if p.suffix == ".png") == ["fig1.png"]


def test_a_link_at_ensemble_png_is_refused(sweep_copy, tmp_path):
    v = victim(tmp_path)
    (sweep_copy / "ensemble.png").symlink_to(v)
    one_error_line(invoke("plot", sweep_copy, "--ensemble"), 2, "ensemble.png", "symbolic link")
    assert v.read_text() == PRECIOUS


@pytest.mark.parametrize("hostile", ["absolute", "dotdot", "link"])
def test_the_ensemble_never_follows_dir_out_of_the_sweep_folder(sweep_copy, tmp_path, hostile):
    """A ``dir`` cell that is absolute, has ``..`` or resolves outside the sweep folder (a
    planted link) is not read: that run is skipped with a note naming it."""
    from mmctl.api import ensemble_bands

    runs = sorted(p.name for p in sweep_copy.iterdir() if (p / "traces.h5").is_file())
    outside = Path(shutil.copytree(sweep_copy / runs[0], tmp_path / "outside"))
    if hostile == "absolute":
        bad = str(outside)
    elif hostile == "dotdot":
        bad = "../outside"
    else:
        (sweep_copy / "planted").symlink_to(outside)
        bad = "planted"
    rewrite_dirs(sweep_copy, [bad, runs[1]])
    res = invoke("plot", sweep_copy, "--ensemble")
    assert res.exit_code == 0, res.output
    notes = [ln for ln in res.output.splitlines() if "not drawn" in ln]
    assert len(notes) == 1 and bad in notes[0] and "sweep folder" in notes[0], res.output
    ens = ensemble_bands(sweep_copy)
    assert ens.runs == 1 and len(ens.skipped) == 1
    rewrite_dirs(sweep_copy, [bad, bad])
    one_error_line(invoke("plot", sweep_copy, "--ensemble"), 2, "no run")


# ----------------------------------------------------------------- the trace
def _writer(path: Path):
    from mmctl.trace import TraceWriter

    return TraceWriter(path, n=2, m=1, N=1, Np=2, config_yaml="name: t\n")


def test_a_link_at_the_partial_trace_is_not_written_through(tmp_path):
    from mmctl.errors import StorageError

    v = victim(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "traces.h5.partial").symlink_to(v)
    with pytest.raises(StorageError, match=r"traces\.h5\.partial"):
        _writer(run / "traces.h5")
    assert v.read_text() == PRECIOUS


def test_a_dangling_link_at_the_partial_trace_creates_nothing(tmp_path):
    from mmctl.errors import StorageError

    run = tmp_path / "run"
    run.mkdir()
    target = tmp_path / "created-through-the-link"
    (run / "traces.h5.partial").symlink_to(target)
    with pytest.raises(StorageError):
        _writer(run / "traces.h5")
    assert not target.exists()


def test_a_link_at_the_final_trace_is_replaced_not_followed(tmp_path):
    v = victim(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "traces.h5").symlink_to(v)
    w = _writer(run / "traces.h5")
    w.close(complete=True)
    assert v.read_text() == PRECIOUS
    assert (run / "traces.h5").is_file() and not (run / "traces.h5").is_symlink()
    assert os.listdir(run) == ["traces.h5"]


def test_a_link_at_the_locks_folder_is_refused(sweep_copy, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.rmtree(sweep_copy / ".locks")
    (sweep_copy / ".locks").symlink_to(elsewhere)
    res = invoke("sweep", tmp_path / "tiny.yaml", "-p", "mpc.Np=4,5", "--no-plots", "--out",
                 sweep_copy, "--resume")
    one_error_line(res, 2, ".locks", "symbolic link")
    assert not list(elsewhere.iterdir())
