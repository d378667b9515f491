"""Shared fixtures: random multi-models, the paper's four-tank model, small configs."""

from __future__ import annotations

import contextlib
import copy
import csv
import time
from pathlib import Path

import numpy as np
import pytest

from mmctl.config import load, read_yaml, validate
from mmctl.core.battery import random_multimodel

ROOT = Path(__file__).resolve().parents[1]
PAPER_CONFIG = ROOT / "configs" / "four_tank.yaml"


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


@pytest.fixture(scope="session")
def tiny_sweep(tmp_path_factory) -> Path:
    """A finished sweep of TINY over mpc.Np = 4, 5 (no figures), made once per session by the
    real CLI; tests copy it (:func:`sweep_copy`) before planting files in it."""
    import yaml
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
