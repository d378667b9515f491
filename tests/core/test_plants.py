"""The kernel's Plant interface: a third plant plugs in without touching the kernel."""


from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from conftest import with_each_kernel

from mmctl.build import build
from mmctl.core.simulate import MemoryRecorder, simulate
from mmctl.errors import DesignError


class EulerData(NamedTuple):
    A: np.ndarray
    B: np.ndarray


def euler_step(p, x, v, d, a, tau, xn, e) -> None:
    """Explicit Euler on x' = A^a x + B v (no unmatched d: it is empty); records x_1^2."""
    for q in range(x.shape[0]):
        d = 0.0
        for k in range(x.shape[0]):
            d += p.A[a, q, k] * x[k]
        for i in range(v.shape[0]):
            d += p.B[q, i] * v[i]
        xn[q] = x[q] + tau * d
    e[0] = x[0] * x[0]


class EulerPlant:
    name = "test_euler"
    extras = (("x1sq", 1),)
    step = staticmethod(euler_step)

    def __init__(self, model):
        self.data = EulerData(model.A, model.B)


def test_a_third_plant(small_linear_cfg, monkeypatch):
    exp = build(small_linear_cfg)

    def run(plant):
        rec = MemoryRecorder()
        res = simulate(exp.model, exp.ism, exp.controller(), small_linear_cfg.x0, exp.schedule,
                       exp.disturbance, exp.sim, rec, small_linear_cfg.x_lower,
                       small_linear_cfg.x_upper, plant=plant)
        return rec, res

    (a, ra), (b, rb) = with_each_kernel(monkeypatch, lambda: run(EulerPlant(exp.model)))
    assert ra.status == rb.status == "complete" and ra.extra["kernel"] != rb.extra["kernel"]
    assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["x1sq"], b["x1sq"])
    assert np.array_equal(a["x1sq"][:, 0], a["x"][:, 0] ** 2)
    lin, _ = run(None)  # the exact ZOH plant: Euler with a small step is close to it
    assert np.abs(lin["x"] - a["x"]).max() < 0.05


def test_a_plant_whose_step_lacks_the_unmatched_argument_is_a_design_error(small_linear_cfg):
    """A step with seven arguments (no d) is refused before anything runs, with the signature
    the kernel calls."""
    exp = build(small_linear_cfg)

    class NoD(EulerPlant):
        name = "test_no_d"
        step = staticmethod(lambda p, x, v, a, tau, xn, e: None)

    with pytest.raises(DesignError, match=r"test_no_d takes 7 arguments; expected 8: "
                                          r"step\(p, x, v, d, a, tau, xn, e\)"):
        simulate(exp.model, exp.ism, exp.controller(), small_linear_cfg.x0, exp.schedule,
                 exp.disturbance, exp.sim, MemoryRecorder(), small_linear_cfg.x_lower,
                 small_linear_cfg.x_upper, plant=NoD(exp.model))
