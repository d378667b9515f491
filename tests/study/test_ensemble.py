"""Ensembles: --seeds crossed with the grid, the statistics of
summarize --stats against numpy on summary.csv, the ensemble figure and its bands against a
direct computation, the block-bounded trace reader. Real processes, real HDF5.

Until seeds change a run (the seeded noise of another branch), runs that differ only in their
seed are identical: nothing here relies on them differing; -p grids (x0, the ISM) give the
variety where a statistic needs it.
"""


from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import BROKEN_A, MMCTL, TINY, summary_rows
from typer.testing import CliRunner

import mmctl
from mmctl.cli import app
from mmctl.errors import ConfigError
from mmctl.status import STATUS_CLASSES
from mmctl.status import classify as status_class
from mmctl.study.ensemble import read_ensemble, resample
from mmctl.study.grammar import MAX_RUNS, parse_seeds, read_sweep_file
from mmctl.study.stats import ensemble_stats
from mmctl.study.table import TIMING, load_rows

runner = CliRunner()


X0 = ["[0.5, -0.3, 0.2]", "[0.2, 0.4, -0.1]"]


@pytest.fixture(scope="module")
def ens(tmp_path_factory) -> Path:
    """x0 (2 values) x ISM on/off x --seeds 3: 12 runs of the tiny config, 2 workers."""
    d = tmp_path_factory.mktemp("ens")
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = d / "sweep"
    res = subprocess.run([*MMCTL, "sweep", str(cfg), "-p", f"x0={','.join(X0)}", "-p",
                          "ism.enabled=true,false", "--seeds", "3", "--out", str(out), "--no-plots",
                          "--workers", "2"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    return out


BAD_SEEDS = ["0", "-1", "5:5", "7:3", "a", "1:2:3", "1.5", "", " ", "0x10", ":4", "4:",
             str(MAX_RUNS + 1), f"0:{MAX_RUNS + 1}", f"{2**64 - 1}:{2**64 + 1}", "9" * 30,
             "١٢"]  # Arabic-Indic digits: not ASCII


@pytest.fixture
def tiny_cfg(tmp_path) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump(TINY))
    return p


def _numbers(rs: list[dict], metric: str) -> np.ndarray:
    return np.array([float(r[metric]) for r in rs if r[metric] != ""])


def _check_against_numpy(summary: list[dict], stats: list[dict], by: list[str]) -> None:
    """Every stats.csv row against numpy on the summary.csv rows of its group."""
    assert stats
    for s in stats:
        group = [r for r in summary if all(r[k] == s[k] for k in by)]
        assert int(s["runs"]) == len(group)
        for c in STATUS_CLASSES:
            frac = sum(status_class(r["status"]) == c for r in group) / len(group)
            assert float(s[f"frac_{c}"]) == pytest.approx(frac, abs=1e-15)
        done = [r for r in group if r["status"] in ("ok", "degraded") or r["status"].startswith("diverged")]
        v = _numbers(done, s["metric"])
        assert int(s["count"]) == len(v)
        if not len(v):
            assert s["mean"] == s["min"] == s["q50"] == ""
            continue
        q = np.quantile(v, [0.05, 0.5, 0.95])
        expect = {"mean": v.mean(), "min": v.min(), "max": v.max(), "q05": q[0], "q50": q[1], "q95": q[2]}
        for k, e in expect.items():
            assert float(s[k]) == pytest.approx(e, rel=1e-12, abs=1e-300), (s["metric"], k)
        if len(v) > 1:
            assert float(s["std"]) == pytest.approx(np.std(v, ddof=1), rel=1e-9, abs=1e-300)
        else:
            assert s["std"] == ""


def _write_trace(path: Path, t: np.ndarray, x: np.ndarray, u0: np.ndarray, s: np.ndarray) -> None:
    path.parent.mkdir(parents=True)
    with h5py.File(path, "w") as f:
        for k, v in (("t", t), ("x", x), ("u0", u0), ("s", s)):
            f.create_dataset(k, data=v, chunks=True, maxshape=(None, *v.shape[1:]))
        f.attrs["u0_lower"] = [-1.0, -2.0]
        f.attrs["u0_upper"] = [1.0, 2.0]


def _direct(t, x, u0, s, grid):
    """The resampling of one run by its definition, one grid time at a time."""
    G = len(grid)
    nx, uu, ss = np.full(G, np.nan), np.full((G, u0.shape[1]), np.nan), np.full(G, np.nan)
    amax = np.abs(s).max(axis=1)
    for g, tg in enumerate(grid):
        if not t[0] <= tg <= t[-1]:
            continue
        i = np.nonzero(t <= tg)[0][-1]
        nx[g] = np.linalg.norm(x[i])
        uu[g] = u0[i]
        inside = (t <= tg) & (t > grid[g - 1]) if g else t <= tg
        ss[g] = amax[inside].max() if inside.any() else amax[i]
    return nx, uu, ss


def test_seeds_cross_the_grid(ens):
    rs = summary_rows(ens)
    assert len(rs) == 12 and all(r["status"] == "ok" for r in rs)
    assert list(rs[0])[3:6] == ["x0", "ism.enabled", "seed"]  # seed: the last swept key
    got = [(r["x0"], r["ism.enabled"], r["seed"]) for r in rs]
    assert got == [(x, e, str(s)) for x, e, s in itertools.product(X0, ["true", "false"], range(3))]
    for r in rs:
        assert r["name"].endswith(f",seed={r['seed']}") and f"seed={r['seed']}" in r["dir"]
        cfg = yaml.safe_load((ens / r["dir"] / "config.yaml").read_text())
        assert cfg["seed"] == int(r["seed"])
        summary = json.loads((ens / r["dir"] / "summary.json").read_text())
        assert summary["provenance"]["seed"] == int(r["seed"])
    assert len({r["run_id"] for r in rs}) == 12  # the seed is part of each run's identity
    # the provenance, computed once by the sweep, is this checkout's in every run
    from mmctl.runs.provenance import static_provenance

    provs = [json.loads((ens / r["dir"] / "summary.json").read_text())["provenance"] for r in rs]
    assert all({k: v for k, v in p.items() if k != "seed"} == static_provenance() for p in provs)
    meta = yaml.safe_load((ens / "sweep.yaml").read_text())
    assert meta["keys"] == ["x0", "ism.enabled", "seed"] and meta["grid"]["seed"] == [0, 1, 2]


@pytest.mark.parametrize(("value", "seeds"), [
    ("3", [0, 1, 2]), (3, [0, 1, 2]), ("10:13", [10, 11, 12]), (" 2 : 4 ", [2, 3]),
    (range(7, 9), [7, 8]), (f"{2**64 - 2}:{2**64}", [2**64 - 2, 2**64 - 1]),
    (str(MAX_RUNS), list(range(MAX_RUNS))),
])
def test_seeds_forms(value, seeds):
    assert parse_seeds(value) == seeds


def test_sweep_file_seeds_same_forms(tmp_path):
    # a YAML 1.1 loader reads 10:12 as the base-60 integer 622: a sweep file keeps it a range
    f = tmp_path / "sw.yaml"
    f.write_text("grid:\n  mpc.Np: [2, 3]\nseeds: 10:12\n")
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    res = runner.invoke(app, ["sweep", str(cfg), "--sweep-file", str(f), "-p", "ism.enabled=true,false",
                              "--dry-run"])
    assert res.exit_code == 0, res.output
    names = [ln.split()[2] for ln in res.output.strip().splitlines()[:-1]]
    assert names == [f"mpc.Np={n},ism.enabled={e},seed={s}"
                     for n, e, s in itertools.product([2, 3], ["true", "false"], [10, 11])]
    assert read_sweep_file({"seeds": 2}) == ({"seed": [0, 1]}, None)
    assert read_sweep_file({"seeds": "3:5", "grid": {"a": [1]}}) == ({"a": [1], "seed": [3, 4]}, None)


@pytest.mark.parametrize("value", BAD_SEEDS)
def test_bad_seeds_exit_2_naming_the_option(tiny_cfg, value):
    res = runner.invoke(app, ["sweep", str(tiny_cfg), "--seeds", value, "--dry-run"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "--seeds" in lines[0] and "expected" in lines[0], res.output
    assert "Traceback" not in res.output


@pytest.mark.parametrize(("args", "doc", "named"), [
    (["-p", "seed=1,2", "--seeds", "3"], None, "--seeds"),  # the seed swept twice
    (["--seeds", "3"], "seeds: 2\n", "--seeds"),  # seeds on the command line and in the file
    ([], "grid:\n  seed: [1, 2]\nseeds: 3\n", "seeds"),
    ([], "seeds: 0\n", "seeds"),
    ([], "seeds: 1.5\n", "seeds"),
    ([], "seeds: [1, 2]\n", "seeds"),
    ([], "seeds: 3:1\n", "seeds"),
    (["-p", "mpc.Np=range(1,101)", "--seeds", "1001"], None, "at most 100000 runs"),
])
def test_seed_conflicts_and_sweep_file_errors(tiny_cfg, tmp_path, args, doc, named):
    extra = []
    if doc is not None:
        (tmp_path / "sw.yaml").write_text(doc)
        extra = ["--sweep-file", str(tmp_path / "sw.yaml")]
    res = runner.invoke(app, ["sweep", str(tiny_cfg), *args, *extra, "--dry-run"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], res.output


def test_api_sweep_takes_seeds(tmp_path):
    table = mmctl.sweep(TINY, {"ism.enabled": [True, False]}, tmp_path / "s", seeds="4:6")
    assert list(table["seed"]) == [4, 5, 4, 5] and list(table["ism.enabled"]) == [True] * 2 + [False] * 2
    with pytest.raises(ConfigError, match="seeds"):
        mmctl.sweep(TINY, None, tmp_path / "t", seeds=0)


def test_pool_workers_start_preloaded_and_compute_the_provenance_once(tmp_path, tiny_cfg):
    """A git that logs its calls: a sweep of 6 runs on 2 workers asks git once for the commit
    (the sweep process, before forking its workers), not once per run (2 calls each) or per
    worker; and preload leaves the kernel compiled and the stack imported (a fresh process)."""
    log = tmp_path / "git.log"
    real = subprocess.run(["which", "git"], capture_output=True, text=True, check=True).stdout.strip()
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "git").write_text(f"#!/bin/sh\necho \"$@\" >> {log}\nexec {real} \"$@\"\n")
    (bindir / "git").chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}"}
    out = tmp_path / "s"
    res = subprocess.run([*MMCTL, "sweep", str(tiny_cfg), "--seeds", "6", "--out", str(out), "--no-plots",
                          "--workers", "2"], capture_output=True, text=True, check=False, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    calls = log.read_text().splitlines()
    assert [c.split()[2] for c in calls] == ["rev-parse", "status"], calls  # git -C ROOT ...
    commits = {json.loads((out / r["dir"] / "summary.json").read_text())["provenance"]["git_commit"]
               for r in summary_rows(out)}
    assert len(commits) == 1 and None not in commits
    probe = ("import sys, yaml; from mmctl.study.sweep import preload; from mmctl.core import kernel; "
             f"preload(yaml.safe_load(open({str(tiny_cfg)!r}))); "
             "print(sorted(k for k, d in kernel._COMPILED.items() if d.signatures), "
             "all(m in sys.modules for m in ('h5py', 'piqp', 'scipy')), 'matplotlib' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert res.stdout.split() == ["['linear']", "True", "False"]  # no figures: no matplotlib


def test_dask_ensemble_equals_the_local_one(ens, tmp_path):
    """The same ensemble on a real Dask LocalCluster: the same runs and metrics, and each
    Dask worker records this checkout's provenance (computed once per worker)."""
    pytest.importorskip("dask.distributed")
    from mmctl.runs.provenance import static_provenance

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "dask"
    res = subprocess.run([*MMCTL, "sweep", str(cfg), "-p", f"x0={','.join(X0)}", "-p",
                          "ism.enabled=true,false", "--seeds", "3", "--out", str(out), "--no-plots",
                          "--workers", "2", "--executor", "dask"], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 0, res.stdout + res.stderr

    def strip(rs: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in rs]

    assert strip(summary_rows(out)) == strip(summary_rows(ens))
    for r in summary_rows(out):
        prov = json.loads((out / r["dir"] / "summary.json").read_text())["provenance"]
        assert {k: v for k, v in prov.items() if k != "seed"} == static_provenance()
        assert prov["seed"] == int(r["seed"])


def test_stats_equal_numpy_on_summary_csv(ens):
    res = subprocess.run([*MMCTL, "summarize", str(ens), "--stats", "--by", "ism.enabled"],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert str(ens / "stats.csv") in res.stdout and "## ism.enabled=true" in res.stdout
    summary, stats = summary_rows(ens), summary_rows(ens, "stats.csv")
    assert {s["group"] for s in stats} == {"ism.enabled=true", "ism.enabled=false"}
    ise = [float(s["std"]) for s in stats if s["metric"] == "ise"]
    assert all(v > 0 for v in ise)  # two x0 in each group: a spread to check
    _check_against_numpy(summary, stats, ["ism.enabled"])
    md = (ens / "stats.md").read_text()
    assert "ddof = 1" in md and "| ise | 6 |" in md
    # the default groups: every swept key but the seed (3 runs each)
    res = subprocess.run([*MMCTL, "summarize", str(ens), "--stats"], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    stats = summary_rows(ens, "stats.csv")
    assert len({s["group"] for s in stats}) == 4 and {s["runs"] for s in stats} == {"3"}
    _check_against_numpy(summary, stats, ["x0", "ism.enabled"])


def test_stats_of_a_sweep_with_failed_and_diverged_runs(tmp_path, tiny_cfg):
    f = tmp_path / "sw.yaml"
    f.write_text(yaml.safe_dump({"grid": {"plant.A": [TINY["plant"]["A"], BROKEN_A],
                                          "simulation.divergence_bound": [1000.0, 0.4]},
                                 "seeds": 2}, sort_keys=False))
    out = tmp_path / "s"
    res = subprocess.run([*MMCTL, "sweep", str(tiny_cfg), "--sweep-file", str(f), "-p",
                          "x0=[0.5, -0.3, 0.2],[0.1, 0.1, 0.1]", "--out", str(out), "--no-plots",
                          "--workers", "2"], capture_output=True, text=True, check=False)
    assert res.returncode == 1, res.stdout + res.stderr
    summary = summary_rows(out)
    classes = sorted(status_class(r["status"]) for r in summary)
    assert classes.count("failed") == 8 and classes.count("ok") >= 4 and "diverged" in classes
    table = mmctl.stats(out, by=["simulation.divergence_bound"])
    assert sorted(set(table["group"])) == ["simulation.divergence_bound=0.4",
                                           "simulation.divergence_bound=1000.0"]
    stats = summary_rows(out, "stats.csv")
    _check_against_numpy(summary, stats, ["simulation.divergence_bound"])
    one = next(s for s in stats if s["metric"] == "ise" and s["group"].endswith("=0.4"))
    assert float(one["frac_failed"]) == 0.5 and float(one["frac_diverged"]) > 0
    # every run in one group (by nothing)
    all_rows = mmctl.stats(out, by=[], write=False)
    ise = all_rows[all_rows["metric"] == "ise"].iloc[0]
    assert ise["group"] == "all runs" and ise["runs"] == 16 and ise["frac_failed"] == 0.5


def test_stats_statuses_count_every_run():
    base = {"run_id": "", "name": "", "dir": "", "k": "a", "seed": "0"}
    rs = [{**base, "status": "ok", "ise": "1.0", "x": ""},
          {**base, "status": "degraded", "ise": "3.0", "x": "2"},
          {**base, "status": "diverged at t = 4.5", "ise": "8.0", "x": ""},
          {**base, "status": "failed: DesignError: no", "ise": "", "x": ""},
          {**base, "status": "invalid config: mpc.Np: ...", "ise": "", "x": ""},
          {**base, "status": "not run", "ise": "", "x": ""},
          {**base, "k": "b", "status": "ok", "ise": "nan", "x": "5"}]
    out = ensemble_stats(rs)
    a = {s["metric"]: s for s in out if s["group"] == "k=a"}
    assert a["ise"]["runs"] == 6 and a["ise"]["count"] == 3
    fractions = [a["ise"][f"frac_{c}"] for c in STATUS_CLASSES]
    assert fractions == pytest.approx([1 / 6, 1 / 6, 1 / 6, 2 / 6, 1 / 6])
    assert a["ise"]["mean"] == 4.0 and a["ise"]["q50"] == 3.0
    assert a["ise"]["std"] == pytest.approx(np.std([1, 3, 8], ddof=1))
    assert a["x"]["count"] == 1 and a["x"]["mean"] == 2.0 and np.isnan(a["x"]["std"])
    b = {s["metric"]: s for s in out if s["group"] == "k=b"}
    assert b["ise"]["count"] == 0 and np.isnan(b["ise"]["mean"])  # a non-finite cell is left out
    with pytest.raises(ConfigError, match="--by"):
        ensemble_stats(rs, by="nope")


@pytest.mark.parametrize(("args", "named"), [
    (["summarize", "{d}", "--stats", "--by", "mpc.Np"], "--by"),
    (["summarize", "{d}", "--by", "seed"], "--by"),
    (["summarize", "{d}", "--stats", "--sort", "ise"], "--stats"),
    (["summarize", "{tmp}", "--stats"], "SWEEP_DIR"),
    (["plot", "{d}", "--ensemble", "--by", "nope"], "--by"),
    (["plot", "{d}", "--ensemble", "--x", "seed"], "--ensemble"),
    (["plot", "{d}", "--by", "seed"], "--by"),
    (["plot", "{tmp}", "--ensemble"], "SWEEP_DIR"),
])
def test_stats_and_ensemble_errors_exit_2(ens, tmp_path, args, named):
    args = [a.format(d=ens, tmp=tmp_path) for a in args]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], res.output


def test_ensemble_figure_from_real_traces(ens, tmp_path):
    from PIL import Image

    res = subprocess.run([*MMCTL, "plot", str(ens), "--ensemble", "--by", "ism.enabled"],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    png = ens / "ensemble.png"
    assert res.stdout.strip() == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(png) as im:
        im.verify()
    with Image.open(png) as im:
        w, h = im.size
    assert w == 1040 and 700 <= h <= 2000  # 8 in at 130 dpi; 4 panels (||x||, u0, |s|)
    res = subprocess.run([*MMCTL, "plot", str(ens), "--ensemble", "--out", str(tmp_path / "f"),
                          "--format", "png,svg"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (tmp_path / "f" / "ensemble.png").stat().st_size > 10_000
    assert (tmp_path / "f" / "ensemble.svg").read_text().lstrip().startswith("<?xml")
    ens_data = mmctl.ensemble_bands(ens)
    assert [g.label for g in ens_data.groups] == [f"x0={x},ism.enabled={e}" for x in X0
                                                  for e in ("true", "false")]
    assert all(g.runs == 3 for g in ens_data.groups) and len(ens_data.t) == 1500


def test_band_computation_against_numpy(tmp_path):
    """Synthetic traces of other strides and durations: the resampled runs and the bands
    equal a direct computation (grid time by grid time, quantiles by numpy)."""
    rng = np.random.default_rng(3)
    runs = []
    summary = []
    specs = [(0.01, 6.0), (0.03, 6.0), (0.2, 4.0), (0.007, 5.5), (0.05, 6.0), (0.5, 6.0)]
    for i, (dt, T) in enumerate(specs):
        t = np.linspace(0.0, T, round(T / dt) + 1)  # the stride dt (about), the last time T
        x = rng.normal(size=(len(t), 3)) * np.exp(-t)[:, None]
        u0 = np.repeat(rng.normal(size=(len(t) // 7 + 1, 2)), 7, axis=0)[: len(t)]
        s = rng.normal(scale=1e-3, size=(len(t), 2))
        d = f"{i:04d}-run"
        _write_trace(tmp_path / d / "traces.h5", t, x, u0, s)
        runs.append((t, x, u0, s))
        summary.append({"run_id": str(i), "name": d, "dir": d, "g": "ab"[i % 2], "seed": str(i),
                        "status": "ok", "ise": "1"})
    G = 41
    ens = read_ensemble(tmp_path, summary, points=G, block_rows=13)
    grid = np.linspace(0.0, 6.0, G)
    np.testing.assert_allclose(ens.t, grid, rtol=0, atol=1e-12)
    assert [g.label for g in ens.groups] == ["g=a", "g=b"]
    assert ens.u0_lower.tolist() == [-1.0, -2.0]
    for k, band in enumerate(ens.groups):
        direct = [_direct(*runs[i], grid) for i in range(k, len(runs), 2)]
        for j, name in enumerate(("norm_x", "u0", "s")):
            stack = np.stack([r[j] for r in direct])
            expect = np.full((3, *stack.shape[1:]), np.nan)
            for g in range(G):  # numpy's quantiles over the runs that cover grid time g
                cols = stack[:, g]
                for idx in np.ndindex(cols.shape[1:]):
                    v = cols[(slice(None), *idx)]
                    v = v[np.isfinite(v)]
                    if len(v):
                        expect[(slice(None), g, *idx)] = np.quantile(v, [0.05, 0.5, 0.95])
            np.testing.assert_allclose(getattr(band, name), expect, rtol=1e-12, atol=0, equal_nan=True)
        covered = np.isfinite(np.stack([r[0] for r in direct])).sum(axis=0)
        assert band.covered.tolist() == covered.tolist()
    # the 4-s run (group a) and the 5.5-s run (group b) end before the grid does
    assert ens.groups[0].covered[-1] == ens.groups[1].covered[-1] == 2
    # one run, any block size: the same resampling as the direct computation
    t, x, u0, s = runs[3]
    for rows_ in (1, 2, 13, 10_000):
        blocks = [{"t": t[i:i + rows_], "x": x[i:i + rows_], "u0": u0[i:i + rows_], "s": s[i:i + rows_]}
                  for i in range(0, len(t), rows_)]
        r = resample(blocks, grid)
        for got, want in zip((r.norm_x, r.u0, r.s), _direct(t, x, u0, s, grid), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-12, equal_nan=True)


def test_ensemble_reader_reads_bounded_blocks(ens, monkeypatch):
    """The data path of the ensemble reads every trace in blocks of at most block_rows rows
    (never a whole signal), and its bands do not depend on the block size."""
    ref = mmctl.ensemble_bands(ens, by="ism.enabled", points=300)
    reads: list[int] = []
    original = h5py.Dataset.__getitem__

    def counting(self, key):
        out = original(self, key)
        if self.ndim and isinstance(out, np.ndarray) and out.ndim:
            reads.append(out.shape[0])
        return out

    monkeypatch.setattr(h5py.Dataset, "__getitem__", counting)
    small = read_ensemble(ens, load_rows(ens), by="ism.enabled", points=300, block_rows=16)
    rows_per_trace = 200  # 2 s at 0.01 s, every step recorded
    assert reads and max(reads) <= 16
    assert len(reads) >= 12 * 4 * (rows_per_trace // 16)  # 4 signals of 12 traces, in blocks
    for a, b in zip(ref.groups, small.groups, strict=True):
        for name in ("norm_x", "u0", "s", "covered"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
