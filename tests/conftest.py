"""Shared fixtures and helpers of the whole suite (test modules never import each other): random
multi-models, the paper's four-tank model, small configs, writing configs, the real CLI, a real
tmpfs, waiting on conditions."""

from __future__ import annotations

import contextlib
import copy
import csv
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from mmctl.config import load, read_yaml, validate
from mmctl.core.battery import random_multimodel

ROOT = Path(__file__).resolve().parents[1]
PAPER_CONFIG = ROOT / "configs" / "four_tank.yaml"
NL_CONFIG = ROOT / "configs" / "four_tank_nonlinear.yaml"
DATA = ROOT / "tests" / "data"
# the real CLI in a subprocess
MMCTL = [sys.executable, "-m", "mmctl"]


# A small 3-state, 2-model linear config that runs in a fraction of a second: the base of
# the sweep, ensemble and status tests.
TINY = {
    "name": "tiny",
    "plant": {"kind": "linear",
              "A": [[[-1.0, 0.5, 0.0], [0.0, -2.0, 0.3], [0.1, 0.0, -1.5]],
                    [[-1.2, 0.4, 0.0], [0.0, -1.5, 0.2], [0.0, 0.1, -1.0]]],
              "B": [[1.0], [0.0], [0.5]]},
    "x0": [0.5, -0.3, 0.2],
    "disturbance": {"expr": ["0.2*sin(5*t)"], "delta": 0.2},
    "switching": {"times": [0, 1.0], "models": [1, 2]},
    "ism": {"gain": 3.0, "offset": 0.3, "beta_max": 1.0},
    "mpc": {"Np": 5, "Ts": 0.2, "Q": 1.0, "R": 0.1, "x_bounds": {"lower": -1, "upper": 1},
            "u_bounds": {"lower": -3, "upper": 3}},
    "simulation": {"duration": 2.0, "step": 0.01, "record_every": 1},
}

BROKEN_A = [[[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]] * 2  # x2 unstable, not actuated
# TINY, but a run long enough (20 s at 1 ms) to be interrupted while it runs
SLOW = {**TINY, "simulation": {"duration": 20.0, "step": 0.001, "record_every": 50}}


def summary_rows(folder: Path, name: str = "summary.csv") -> list[dict]:
    """The rows of a sweep folder's table (summary.csv, compare.csv, stats.csv) as mappings."""
    with open(folder / name, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20220505)


@pytest.fixture(scope="session")
def paper_raw() -> dict:
    return read_yaml(PAPER_CONFIG)


@pytest.fixture(scope="session")
def paper_cfg():
    return load(PAPER_CONFIG)


def short_paper(raw: dict, duration: float = 45.0, step: float = 0.001, **mpc) -> dict:
    d = copy.deepcopy(raw)
    d["simulation"]["duration"] = duration
    d["simulation"]["step"] = step
    d["simulation"]["record_every"] = 10
    d["mpc"].update(mpc)
    return d


def linear_raw(A: np.ndarray, B: np.ndarray, **over) -> dict:
    """A small linear-plant config (mapping) for tests."""
    n, _m = B.shape
    d = {
        "name": "random_linear",
        "plant": {"kind": "linear", "A": A.tolist(), "B": B.tolist()},
        "x0": [0.5] * n,
        "ism": {"enabled": True, "gain": 5.0, "offset": 0.3, "beta_max": 2.0},
        "mpc": {"Np": 5, "Ts": 0.5, "Q": 1.0, "R": 0.1},
        "simulation": {"duration": 2.0, "step": 0.01, "record_every": 1},
    }
    for k, v in over.items():
        d[k] = v
    return d


@pytest.fixture
def small_linear_cfg(rng):
    A, B = random_multimodel(rng, 3, 1, 2)
    return validate(linear_raw(A, B))


def with_each_kernel(monkeypatch, run):
    """``run()`` once with the interpreted fine-step kernel and once with the compiled one
    (skips without numba); returns the two results."""
    import mmctl.core.simulate as sim
    from mmctl.core import kernel

    if kernel.get_kernel(kernel_probe())[1] != "numba":
        pytest.skip("numba not available")
    out = []
    for jit in (False, True):
        monkeypatch.setattr(sim, "get_kernel", lambda plant, jit=jit: kernel.get_kernel(plant, jit))
        out.append(run())
    return out


def kernel_probe():
    """A small plant, only to ask get_kernel whether numba is available."""
    from mmctl.core.models import MultiModel
    from mmctl.core.plants import LinearPlant

    return LinearPlant(MultiModel(-np.eye(1)[None], np.eye(1)), 0.1)


@contextlib.contextmanager
def mounted_tmpfs(where: Path, size: str):
    """A real tmpfs of ``size`` (e.g. "2m") mounted at ``where`` (CI runs as root); the test
    is skipped with the reason where mounting is refused; unmounted on exit."""
    import subprocess

    where.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                         capture_output=True, text=True, check=False)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip() or res.returncode}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def wait_for(cond, timeout: float = 120.0, what: str = "a condition"):
    """Poll ``cond`` until it returns something true (returned) or ``timeout`` s pass (an
    AssertionError naming ``what``): tests wait on conditions, never on fixed sleeps."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def simulate(raw: dict):
    """The closed loop of a raw config in memory: (experiment, MemoryRecorder, result)."""
    from mmctl.build import build
    from mmctl.core.simulate import MemoryRecorder

    exp = build(validate(raw))
    rec = MemoryRecorder()
    return exp, rec, exp.run(rec)


def write(folder: Path, data, name: str = "c.yaml") -> Path:
    """``data`` (a mapping, dumped as YAML, or text) written to ``folder/name`` (made if missing)."""
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data), encoding="utf-8")
    return p


def warning_codes(summary: dict) -> list[str]:
    """The codes of the warnings of a summary.json mapping."""
    return [w["code"] for w in summary["warnings"]]


def one_line(text: str) -> str:
    """The one line of an error output (warnings aside), never a traceback."""
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("warning:")]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


@pytest.fixture
def tiny(tmp_path) -> Path:
    """TINY written as a config file."""
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump(TINY))
    return p


@pytest.fixture
def small_paper(tmp_path, paper_raw) -> Path:
    """The paper's config shortened to 45 s at 5 ms, as a config file."""
    p = tmp_path / "small.yaml"
    p.write_text(yaml.safe_dump(short_paper(paper_raw, 45.0, 0.005)))
    return p


@pytest.fixture
def tmpfs(tmp_path):
    """A real 2 MB tmpfs (skipped with the reason where mounting is refused)."""
    with mounted_tmpfs(tmp_path / "tmpfs", "2m") as d:
        yield d


def slow_sweep(tmp_path: Path, np_values: str, duration: float = 20.0) -> tuple[list[str], Path]:
    """The command line of a 2-worker sweep over mpc.Np of a slow config, and its folder."""
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump({**SLOW, "simulation": {**SLOW["simulation"], "duration": duration}}))
    out = tmp_path / "s"
    return [*MMCTL, "sweep", str(cfg), "-p", f"mpc.Np={np_values}", "--out", str(out), "--no-plots",
            "--workers", "2"], out


def simulate_summary(raw: dict):
    """``simulate(raw)`` and the run's summary.json mapping: (experiment, recorder, result, summary)."""
    from mmctl.runs.summary import build_summary

    exp, rec, res = simulate(raw)
    return exp, rec, res, build_summary(exp.config, exp, res, prov={})


def mpc_settings(n: int, m: int, N: int, **kw):
    """MPCSettings of an unconstrained problem of the given sizes (``kw`` overrides)."""
    from mmctl.core.settings import MPCSettings

    base = dict(
        Np=6, Ts=0.4, Q=np.stack([np.eye(n)] * N), R=np.stack([0.1 * np.eye(m)] * N),
        x_lower=np.full((N, n), -np.inf), x_upper=np.full((N, n), np.inf),
        u0_lower=np.full(m, -np.inf), u0_upper=np.full(m, np.inf),
    )
    base.update(kw)
    return MPCSettings(**base)


def sweep_cli(cfg: Path, out: Path, *args: str) -> str:
    """``mmctl sweep cfg ARGS --out out --no-plots`` through the real CLI (CliRunner); exit 0 or 1
    asserted; its output."""
    from typer.testing import CliRunner

    from mmctl.cli import app

    res = CliRunner().invoke(app, ["sweep", str(cfg), *args, "--out", str(out), "--no-plots"])
    assert res.exit_code in (0, 1), res.output
    return res.output


def short_config(tmp_path_factory, source: Path, name: str, duration: float) -> Path:
    """The config file ``source`` shortened to ``duration`` s (a sample recorded every 100 fine
    steps), written into a fresh folder ``name``."""
    from mmctl.config import to_yaml

    raw = short_paper(read_yaml(source), duration=duration)
    raw["simulation"]["record_every"] = 100
    p = tmp_path_factory.mktemp(name) / f"{name}.yaml"
    p.write_text(to_yaml(raw))
    return p


@pytest.fixture(scope="session")
def long_trace(tmp_path_factory) -> Path:
    """The traces.h5 of a 60 s paper run recorded at every fine step (60,000 rows)."""
    from mmctl.runs.pipeline import run

    d = tmp_path_factory.mktemp("bounded")
    cfg = load(PAPER_CONFIG, ["simulation.duration=60", "simulation.record_every=1"])
    run(cfg, d / "r", plots=False)
    return d / "r" / "traces.h5"


@pytest.fixture(scope="session")
def tiny_sweep(tmp_path_factory) -> Path:
    """A finished sweep of TINY over mpc.Np = 4, 5 (no figures), made once per session by the
    real CLI; tests copy it (:func:`sweep_copy`) before planting files in it."""
    from typer.testing import CliRunner

    from mmctl.cli import app

    where = tmp_path_factory.mktemp("tiny_sweep")
    cfg = where / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = where / "S"
    res = CliRunner().invoke(app, ["sweep", str(cfg), "-p", "mpc.Np=4,5", "--no-plots",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture
def sweep_copy(tiny_sweep, tmp_path) -> Path:
    """A private copy of :func:`tiny_sweep` (``tmp_path/S``); its base config is
    ``tmp_path/tiny.yaml``."""
    import shutil

    shutil.copy(tiny_sweep.parent / "tiny.yaml", tmp_path / "tiny.yaml")
    return Path(shutil.copytree(tiny_sweep, tmp_path / "S", symlinks=True))
