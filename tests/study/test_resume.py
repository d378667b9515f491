"""sweep --resume (and compare's): an existing folder needs --resume; every run it would skip is
verified first (seed, damaged runs, corrupt sweep.yaml or summary.csv); a sweep killed
(SIGKILL) or interrupted (SIGINT) completes on resume without rerunning what is done; an
ensemble grows on resume. Real processes and signals; every wait is on a condition."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time

import h5py
import pytest
import yaml
from conftest import (
    MMCTL,
    TINY,
    short_paper,
    slow_sweep,
    summary_rows,
    sweep_cli,
    write,
)
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


@pytest.fixture
def done_sweep(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    cmd = [*MMCTL, "sweep", str(cfg), "-p", "mpc.Np=2,3,4,5,6,7", "--out", str(out), "--no-plots",
           "--workers", "2"]
    subprocess.run(cmd, check=True, capture_output=True)
    return cmd, out, cfg


def test_an_ensemble_grows_on_resume(tiny, tmp_path):
    out = tmp_path / "s"
    sweep_cli(tiny, out, "-p", "mpc.Np=2,3", "--seeds", "2")
    before = {r["run_id"]: r["dir"] for r in summary_rows(out)}
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("*/traces.h5")}
    text = sweep_cli(tiny, out, "-p", "mpc.Np=2,3", "--seeds", "3", "--resume")
    assert "2 run now, 4 already done" in text, text
    after = summary_rows(out)
    assert len(after) == 6 and all(r["status"] == "ok" for r in after)
    assert [r["seed"] for r in after] == ["0", "1", "2"] * 2
    assert {r["run_id"]: r["dir"] for r in after if r["run_id"] in before} == before
    assert len({r["dir"] for r in after}) == 6
    assert stamps == {p: p.stat().st_mtime_ns for p in stamps}  # kept, not rerun
    meta = yaml.safe_load((out / "sweep.yaml").read_text())
    assert meta["grid"]["seed"] == [0, 1, 2] and len(meta["runs"]) == 6
    # a value of a grid key added: grows too; nothing to do the second time
    text = sweep_cli(tiny, out, "-p", "mpc.Np=2,3,4", "--seeds", "3", "--resume")
    assert "3 run now, 6 already done" in text, text
    text = sweep_cli(tiny, out, "-p", "mpc.Np=2,3,4", "--seeds", "3", "--resume")
    assert "0 run now, 9 already done" in text, text
    # a run left out (a seed, a value) or changed (the base) is not a growth
    for args in (["-p", "mpc.Np=2,3,4", "--seeds", "1:3"], ["-p", "mpc.Np=2,3", "--seeds", "3"],
                 ["-p", "mpc.Np=2,3,4", "--seeds", "4", "--set", "mpc.R=0.2"]):
        res = runner.invoke(app, ["sweep", str(tiny), *args, "--out", str(out), "--no-plots",
                                  "--resume"])
        assert res.exit_code == 2 and "definition changed" in res.output, res.output
        assert "not runs of the new definition" in res.output
    assert len(summary_rows(out)) == 9


def test_a_grown_sweep_still_verifies_the_runs_it_keeps(tiny, tmp_path):
    out = tmp_path / "s"
    sweep_cli(tiny, out, "--seeds", "2")
    run0 = out / summary_rows(out)[0]["dir"]
    (run0 / "traces.h5").write_bytes(b"not hdf5")
    text = sweep_cli(tiny, out, "--seeds", "3", "--resume")
    assert "2 run now, 1 already done; 1 damaged, rerun" in text, text
    assert all(r["status"] == "ok" for r in summary_rows(out))


def test_existing_sweep_needs_resume_and_resume_skips_completed(tmp_path, tiny):
    out = tmp_path / "s"
    assert runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,3", "--out", str(out),
                               "--no-plots"]).exit_code == 0
    res = runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,3", "--out", str(out), "--no-plots"])
    assert res.exit_code == 2 and "--resume" in res.output
    stamp = {p: p.stat().st_mtime_ns for p in out.glob("*/traces.h5")}
    res = runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,3", "--out", str(out), "--no-plots",
                              "--resume"])
    assert res.exit_code == 0 and "0 run now, 2 already done" in res.output
    assert stamp == {p: p.stat().st_mtime_ns for p in out.glob("*/traces.h5")}
    res = runner.invoke(app, ["sweep", str(tiny), "-p", "mpc.Np=2,4", "--out", str(out), "--no-plots",
                              "--resume"])
    assert res.exit_code == 2 and "definition changed" in res.output


def test_sigkill_then_resume_completes_without_rerunning(tmp_path):
    from mmctl.runs.directory import run_is_complete

    cmd, out = slow_sweep(tmp_path, "2,3,4,5,6")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:  # wait on the condition: two runs past their commit point
        if sum(run_is_complete(d) for d in out.glob("0*")) >= 2:
            break
        time.sleep(0.05)
    workers = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True,
                             text=True).stdout.split()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    while time.time() < deadline and any(  # the workers die with the sweep (parent-death signal)
            os.path.exists(f"/proc/{w}") and "zombie" not in open(f"/proc/{w}/status").read().lower()
            for w in workers):
        time.sleep(0.05)
    # what is complete is decided exactly as --resume decides it, once nothing writes any more
    completed = {d.name: ((d / "traces.h5").stat().st_ino, (d / "traces.h5").stat().st_mtime_ns)
                 for d in out.glob("0*") if run_is_complete(d)}
    assert 2 <= len(completed) <= 5
    assert not any(r["status"] == "ok" for r in summary_rows(out) if r["dir"] not in completed)
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    rs = summary_rows(out)
    assert len(rs) == 5 and all(r["status"] == "ok" for r in rs)
    for name, stamp in completed.items():
        p = out / name / "traces.h5"
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stamp  # never rerun or rewritten
    assert not list(out.glob("*/*.partial"))
    # and the resumed metrics are those of an uninterrupted run
    ref = tmp_path / "ref"
    subprocess.run([*cmd[:-5], "--out", str(ref), "--no-plots"], check=True, capture_output=True)
    a = {r["run_id"]: r["ise"] for r in rs}
    b = {r["run_id"]: r["ise"] for r in summary_rows(ref)}
    assert a == b


def test_sigint_then_resume_reruns_the_interrupted_runs(tmp_path):
    cmd, out = slow_sweep(tmp_path, "2,3,4,5")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not any(
            json.loads(p.read_text())["status"] == "ok" for p in out.glob("*/summary.json")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C does: the whole process group
    proc.wait(timeout=60)
    statuses = [json.loads(p.read_text())["status"] for p in out.glob("*/summary.json")]
    assert "failed" not in statuses
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert all(r["status"] == "ok" for r in summary_rows(out)) and len(summary_rows(out)) == 4


def test_resume_verifies_every_run_it_would_skip(done_sweep):
    cmd, out, cfg = done_sweep
    before = {r["dir"]: r for r in summary_rows(out)}
    d = sorted(before)
    trace = out / d[0] / "traces.h5"  # truncated
    data = trace.read_bytes()
    trace.write_bytes(data[: len(data) // 2])
    (out / d[1] / "summary.json").write_text('{"status": "ok"}')  # hand-written
    (out / d[2] / "summary.json").write_text("[1, 2]")  # not a mapping
    with h5py.File(out / d[3] / "traces.h5", "a") as f:  # not complete
        f.attrs["complete"] = False
    # a run of another config in the folder (what --overwrite leaves)
    other = out.parent / "other"
    subprocess.run([*MMCTL, "run", str(cfg), "--set", "mpc.Np=9", "--out", str(other), "--no-plots"],
                   check=True, capture_output=True)
    shutil.rmtree(out / d[4])
    shutil.copytree(other, out / d[4])
    intact = out / d[5] / "traces.h5"
    stamp = (intact.stat().st_ino, intact.stat().st_mtime_ns)
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "5 run now, 1 already done; 5 damaged, rerun" in res.stdout
    assert res.stderr.count("was damaged") == 5 and "Traceback" not in res.stderr
    assert (intact.stat().st_ino, intact.stat().st_mtime_ns) == stamp
    after = {r["dir"]: r for r in summary_rows(out)}
    assert {k: v["ise"] for k, v in after.items()} == {k: v["ise"] for k, v in before.items()}
    for name in d:
        cfg_np = yaml.safe_load((out / name / "config.yaml").read_text())["mpc"]["Np"]
        assert str(cfg_np) == after[name]["mpc.Np"]
    # a config.yaml that no longer matches its trace
    p = out / d[5] / "config.yaml"
    p.write_text(p.read_text().replace("duration: 2.0", "duration: 3.0"))
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "1 damaged, rerun" in res.stdout, res.stdout + res.stderr


@pytest.mark.parametrize("content", [b"- 1\n", b"\xff\xfe not utf-8", b"a: [", b"fingerprint: 3\n"])
def test_corrupt_sweep_yaml_on_resume_is_one_line(done_sweep, content):
    cmd, out, _ = done_sweep
    (out / "sweep.yaml").write_bytes(content)
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "sweep.yaml" in res.stderr


@pytest.mark.parametrize("content", [b"run_id,name,status\nabc,x\n", b"run_id,name,status\n\xff,x,ok\n",
                                     b"", b"- 1\n"])
def test_corrupt_summary_csv(done_sweep, content):
    cmd, out, _ = done_sweep
    (out / "summary.csv").write_bytes(content)
    res = subprocess.run([*MMCTL, "summarize", str(out)], capture_output=True, text=True, check=False)
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "summary.csv" in res.stderr
    # --resume rebuilds it from the run folders
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "0 run now, 6 already done" in res.stdout, res.stdout + res.stderr
    assert len(summary_rows(out)) == 6 and all(r["status"] == "ok" for r in summary_rows(out))


def test_resume_verifies_the_seed(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "s"
    cmd = [*MMCTL, "sweep", str(cfg), "--seeds", "5:7", "--out", str(out), "--no-plots"]
    subprocess.run(cmd, check=True, capture_output=True)
    assert [r["seed"] for r in summary_rows(out)] == ["5", "6"]
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "0 run now, 2 already done" in res.stdout, res.stdout + res.stderr
    # run 0 carries another seed, consistently in config.yaml and in its trace: only the
    # verification of the sweep's override values can tell
    run0 = out / summary_rows(out)[0]["dir"]
    text = (run0 / "config.yaml").read_text().replace("seed: 5", "seed: 9")
    (run0 / "config.yaml").write_text(text)
    with h5py.File(run0 / "traces.h5", "a") as f:
        f.attrs["config"] = text
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 run now, 1 already done; 1 damaged, rerun" in res.stdout
    assert "seed = 9, the sweep 5" in res.stderr
    assert yaml.safe_load((run0 / "config.yaml").read_text())["seed"] == 5
    # seed 5 left out: not a growth (5:8, one more seed, is: test_an_ensemble_grows_on_resume)
    res = subprocess.run([*cmd[:5], "--seeds", "6:8", *cmd[7:], "--resume"], capture_output=True,
                         text=True, check=False)
    assert res.returncode == 2 and "definition changed" in res.stderr


def test_compare_refuses_an_existing_folder_without_resume(paper_raw, tmp_path):
    cfg = write(tmp_path, short_paper(paper_raw, duration=15.0))
    out = tmp_path / "cmp"
    args = ["compare", str(cfg), "-c", "ism_minmax", "-o", str(out)]
    assert CliRunner().invoke(app, args).exit_code == 0
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 2 and "--resume" in again.output
    resumed = CliRunner().invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
