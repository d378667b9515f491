"""run --overwrite: a run never overwrites without it; it swaps only at the commit (the previous
run kept when the new one fails, before or after its design), replaces only a run directory
(not a symlink, not a folder with foreign figure files), honours another run's lock, and
removes the staging folders a killed overwrite left."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import yaml
from conftest import (
    MMCTL,
    PAPER_CONFIG,
    TINY,
    one_line,
    short_config,
    short_paper,
    write,
)
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import to_yaml
from mmctl.runs.directory import run_is_complete

runner = CliRunner()


SHORT = ["--set", "simulation.duration=60"]


def test_overwrite_replaces_only_a_run_directory(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "run"
    assert runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots"]).exit_code == 0
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots", "--overwrite",
                              "--set", "mpc.Np=3"])
    assert res.exit_code == 0, res.output
    assert yaml.safe_load((out / "config.yaml").read_text())["mpc"]["Np"] == 3
    precious = tmp_path / "home"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    res = runner.invoke(app, ["run", str(cfg), "--out", str(precious), "--overwrite"])
    assert res.exit_code == 2 and "not an mmctl run directory" in res.output
    assert (precious / "thesis.tex").read_text() == "years of work"


def test_overwrite_refuses_a_run_another_process_is_writing(paper_raw, tmp_path):
    """Every run holds an flock on its directory while it writes; --overwrite honours it."""

    cfg = tmp_path / "c.yaml"
    cfg.write_text(to_yaml(short_paper(paper_raw, duration=15.0)))
    out = tmp_path / "run"
    assert CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots"]).exit_code == 0
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDONLY); "
        "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(30)"), str(out)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        res = CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots",
                                       "--overwrite"])
        assert res.exit_code == 2, res.output
        assert "being written by another mmctl process" in res.output
        assert (out / "traces.h5").is_file()  # untouched
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.1)
    res = CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots", "--overwrite"])
    assert res.exit_code == 0, res.output


def test_overwrite_refuses_a_folder_with_a_figure_file_that_is_not_registered(tmp_path_factory):
    cfg = short_config(tmp_path_factory, PAPER_CONFIG, "foreign", 30.0)
    out = cfg.parent / "run"
    assert runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots"]).exit_code == 0
    (out / "fig6.png").write_bytes(b"not ours")
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--overwrite", "--no-plots"])
    assert res.exit_code == 2 and "not an mmctl run directory" in res.output, res.output
    assert (out / "fig6.png").read_bytes() == b"not ours"


def test_overwrite_keeps_the_previous_run_when_the_new_one_fails_after_its_design(tmpfs):
    good = tmpfs / "good"
    res = subprocess.run([*MMCTL, "run", str(PAPER_CONFIG), *SHORT, "--no-plots", "--out",
                          str(good)], capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 0, res.stderr
    before = {p.name: p.read_bytes() for p in good.iterdir()}
    # the new run is designed, then the disk fills while its trace is written
    res = subprocess.run([*MMCTL, "run", str(PAPER_CONFIG), *SHORT, "--set",
                          "simulation.record_every=1", "--out", str(good), "--overwrite",
                          "--force"],
                         capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 3, res.stderr
    assert "the previous run in" in one_line(res.stderr)
    assert {p.name: p.read_bytes() for p in good.iterdir()} == before
    assert sorted(p.name for p in tmpfs.iterdir()) == ["good"]  # no staging folder left
    assert run_is_complete(good)
    # the reproduction of the issue: a seed numpy refuses is now a config error, nothing lost
    res = subprocess.run([*MMCTL, "run", str(PAPER_CONFIG), *SHORT, "--out", str(good),
                          "--overwrite", "--set", "seed=18446744073709551616"],
                         capture_output=True, text=True, check=False, timeout=300)
    assert res.returncode == 2 and "seed" in one_line(res.stderr)
    assert {p.name: p.read_bytes() for p in good.iterdir()} == before


def test_overwrite_replaces_the_run_once_the_new_one_ended(tmp_path, small_paper):
    out = tmp_path / "r"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    ino = (out / "traces.h5").stat().st_ino
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots",
                              "--overwrite", "--set", "seed=7"])
    assert res.exit_code == 0, res.output
    assert (out / "traces.h5").stat().st_ino != ino and run_is_complete(out)
    assert "seed: 7" in (out / "config.yaml").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r", small_paper.name]


def test_overwrite_removes_the_staging_folders_a_killed_overwrite_left(tmp_path, small_paper):
    """kill -9 during --overwrite leaves .r.mmctl-new-PID beside r; the next --overwrite of r
    removes it, but never the staging folder of a run still writing (it holds its flock)."""
    import fcntl

    out = tmp_path / "r"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    stale = [tmp_path / ".r.mmctl-new-999999", tmp_path / ".r.mmctl-old-999998"]
    for d in stale:
        d.mkdir()
        (d / "traces.h5.partial").write_bytes(b"half a run")
    live = tmp_path / ".r.mmctl-new-999997"
    live.mkdir()
    other = tmp_path / ".rr.mmctl-new-999996"  # another run's name: not touched
    other.mkdir()
    fd = os.open(live, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        res = runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots",
                                  "--overwrite"])
    finally:
        os.close(fd)
    assert res.exit_code == 0, res.output
    assert not any(d.exists() for d in stale)
    assert live.is_dir() and other.is_dir() and run_is_complete(out)


def test_overwrite_of_a_symlink_is_a_clean_refusal(tmp_path, small_paper):
    real = tmp_path / "real"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(real), "--no-plots"]).exit_code == 0
    link = tmp_path / "link"
    link.symlink_to(real)
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(link), "--no-plots",
                              "--overwrite"])
    assert res.exit_code == 2, res.output
    assert "symbolic link" in one_line(res.output) and run_is_complete(real)


def test_run_never_overwrites(tmp_path, small_paper):
    out = tmp_path / "run"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    before = (out / "traces.h5").stat().st_mtime_ns
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"])
    assert res.exit_code == 2
    assert "already exists" in res.output
    assert (out / "traces.h5").stat().st_mtime_ns == before


def test_overwrite_keeps_the_old_run_when_the_new_one_cannot_be_designed(tmp_path, small_paper):
    out = tmp_path / "run"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    before = (out / "traces.h5").read_bytes()
    broken = [[[-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, -1.0]]]
    d = yaml.safe_load(small_paper.read_text())
    d["plant"] = {"kind": "linear", "A": broken * 4, "B": [[1, 0], [0, 0], [0, 0], [0, 1]]}
    p = write(tmp_path, d, "broken.yaml")
    res = runner.invoke(app, ["run", str(p), "--out", str(out), "--no-plots", "--overwrite"])
    assert res.exit_code == 2 and "Riccati" in res.output
    assert (out / "traces.h5").read_bytes() == before
