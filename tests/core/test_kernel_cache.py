"""The compiled fine-step kernel is cached on disk (numba's cache) and recompiled when a callee
changes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import ROOT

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

    (tmp_path / "probe_plant.py").write_text(PROBE_PLANT)
    cache = tmp_path / "cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "MMCTL_JIT": "1"}
    tests = str(ROOT / "tests")  # for conftest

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
