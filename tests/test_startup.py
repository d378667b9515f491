"""Start-up stays light: --help imports no scipy, matplotlib, h5py or JIT; validate designs the
controller as run does (the design linter: scipy and piqp) but imports no matplotlib, h5py or
JIT; a later run loads the compiled kernel from numba's cache."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import PAPER_CONFIG

HEAVY = ("scipy", "matplotlib", "h5py", "numba", "llvmlite", "piqp", "dask")
PROBE = """
import json, sys
from mmctl.cli import app
try:
    app(sys.argv[1:])
except SystemExit as e:
    code = e.code
heavy = sorted({m.split('.')[0] for m in sys.modules} & set(json.loads(sys.stdin.read())))
print(json.dumps({"code": code, "heavy": heavy}))
"""


DESIGN = ("scipy", "piqp")  # validate's design check: the same design code path as run


@pytest.mark.parametrize("args", [["--help"], ["validate", str(PAPER_CONFIG)], ["run", "--help"],
                                  ["sweep", "--help"]])
def test_light_commands_import_no_heavy_module(args):
    res = subprocess.run([sys.executable, "-c", PROBE, *args], input=json.dumps(HEAVY),
                         capture_output=True, text=True, check=True)
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["code"] in (0, None)
    allowed = DESIGN if args[0] == "validate" else ()
    assert set(report["heavy"]) <= set(allowed), report["heavy"]


CACHE_PROBE = """
import json, sys
sys.path[:0] = sys.argv[1:3]
import numpy as np
from conftest import linear_raw
from mmctl.core.battery import random_multimodel
from mmctl.config import validate
from mmctl.core.kernel import get_kernel
from mmctl.core.simulate import MemoryRecorder, simulate
from mmctl.build import build
from probe_plant import EulerPlant

A, B = random_multimodel(np.random.default_rng(0), 3, 1, 2)
cfg = validate(linear_raw(A, B))
exp = build(cfg)
plant = EulerPlant(exp.model)
res = simulate(exp.model, exp.ism, exp.controller(), cfg.x0, exp.schedule, exp.disturbance,
               exp.sim, MemoryRecorder(), cfg.x_lower, cfg.x_upper, plant=plant)
kernel, how = get_kernel(plant)
print(json.dumps({"status": res.status, "how": how, "hits": len(kernel.stats.cache_hits),
                  "misses": len(kernel.stats.cache_misses)}))
"""

PROBE_PLANT = '''
from typing import NamedTuple

import numpy as np


class EulerData(NamedTuple):
    A: np.ndarray
    B: np.ndarray


def euler_step(p, x, v, d, a, tau, xn, e) -> None:
    for q in range(x.shape[0]):
        r = 0.0
        for k in range(x.shape[0]):
            r += p.A[a, q, k] * x[k]
        for i in range(v.shape[0]):
            r += p.B[q, i] * v[i]
        xn[q] = x[q] + tau * r


class EulerPlant:
    name = "probe_euler"
    extras = ()
    step = staticmethod(euler_step)

    def __init__(self, model):
        self.data = EulerData(model.A, model.B)
'''


@pytest.mark.slow
def test_the_compiled_kernel_is_cached_and_recompiled_when_a_callee_changes(tmp_path):
    """A second process loads the kernel from numba's cache (NUMBA_CACHE_DIR) instead of
    compiling it; after the plant's step module (a callee of the kernel, whose source numba
    does not check itself) changes, the next process compiles it again, under a new name."""
    import os
    from pathlib import Path

    (tmp_path / "probe_plant.py").write_text(PROBE_PLANT)
    cache = tmp_path / "cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "MMCTL_JIT": "1"}
    tests = str(Path(__file__).parent)

    def run() -> dict:
        res = subprocess.run([sys.executable, "-c", CACHE_PROBE, tests, str(tmp_path)], env=env,
                             capture_output=True, text=True, check=True)
        return json.loads(res.stdout.strip().splitlines()[-1])

    def entries() -> set[str]:
        return {p.name for p in cache.rglob("kernel.fine_steps_probe_euler_*.nbi")}

    first = run()
    assert first["status"] == "complete" and first["how"] == "numba"
    assert (first["hits"], first["misses"]) == (0, 1)
    assert len(entries()) == 1
    second = run()
    assert (second["hits"], second["misses"]) == (1, 0)  # loaded, not compiled
    (tmp_path / "probe_plant.py").write_text(PROBE_PLANT.replace("r = 0.0", "r = 0.0 + 0.0"))
    third = run()
    assert (third["hits"], third["misses"]) == (0, 1)
    assert len(entries()) == 2  # a new entry beside the stale one
