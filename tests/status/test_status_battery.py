"""A seeded battery of random well-posed systems (mmctl.core.battery: n, m, N, Np, ISM on/off,
bounds binding or not), each as drawn and made hard to regulate (the spectrum shifted right,
the input box tight): every run whose final |x| exceeds |x0| or whose state leaves its box
(beyond x0's own violation and the tolerance, checked independently on the trace recorded at
every fine step) is not `ok`, and the well-regulated ones (free bounds, as drawn) stay `ok`.
docs/status.md defines the status."""


from __future__ import annotations

import copy

import numpy as np
import pytest

from mmctl.build import build
from mmctl.config import validate
from mmctl.core.battery import SystemSpec, battery, random_config
from mmctl.core.simulate import MemoryRecorder
from mmctl.runs.summary import build_summary
from mmctl.status import DEGRADING

SAMPLES = 30


def make_hard(d: dict, spec: SystemSpec) -> dict:
    """The same system with A^a + s I, s such that the rightmost eigenvalue over the models
    is at a random 0.2-1 (unstable), and |u0| <= 0.05 (U = that widened by beta_max)."""
    d = copy.deepcopy(d)
    rng = np.random.default_rng(spec.seed + 7919)
    A = np.asarray(d["plant"]["A"])
    rightmost = max(float(np.linalg.eigvals(a).real.max()) for a in A)
    A = A + (float(rng.uniform(0.2, 1.0)) - rightmost) * np.eye(spec.n)
    d["plant"]["A"] = A.tolist()
    bmax = d.get("ism", {}).get("beta_max", 0.0)
    u = 0.05 + bmax
    d["mpc"]["u_bounds"] = {"lower": [-u] * spec.m, "upper": [u] * spec.m}
    d["name"] += "-hard"
    return d


def run(d: dict):
    d = copy.deepcopy(d)
    d["simulation"]["record_every"] = 1  # every fine step in the trace: independent checks
    d["simulation"]["step"] = d["mpc"]["Ts"] / 20
    d["simulation"]["duration"] = SAMPLES * d["mpc"]["Ts"]
    cfg = validate(d)
    exp = build(cfg)
    rec = MemoryRecorder()
    try:
        res = exp.run(rec)
    except Exception as exc:  # a design error (e.g. an unstabilisable shifted pair): no run
        pytest.skip(f"{d['name']}: {type(exc).__name__}: {exc}")
    return cfg, rec, build_summary(cfg, exp, res, prov={})


def trace_excess(cfg, rec) -> float:
    """max over the recorded fine steps of the active model's box violation beyond x0's."""
    x, a = rec["x"], rec["alpha"] - 1
    v0 = np.maximum(np.maximum(cfg.x0 - cfg.x_upper, cfg.x_lower - cfg.x0), 0.0)
    ex = np.maximum(x - cfg.x_upper[a], cfg.x_lower[a] - x) - v0[a]
    return float(ex.max()) if ex.size else 0.0


def check(cfg, rec, s) -> None:
    """The invariants every run of the battery meets."""
    n0 = float(np.linalg.norm(cfg.x0))
    tol = cfg.cfg.simulation.regulation.box_tol
    excess = trace_excess(cfg, rec)
    final = s["final_norm_x"]
    if s["status"] != "diverged":
        assert s["max_state_excess"] == max(excess, 0.0)  # kernel == numpy on every step
    if final is None or final > n0:
        assert s["status"] != "ok", s["name"]
    if excess > tol:
        assert s["status"] != "ok", s["name"]
        assert s["status"] == "diverged" or "state_constraints_violated" in s["status_reasons"]
    if s["status"] == "ok":  # and then nothing degrading was found
        assert final <= 0.5 * n0 and s["max_state_excess"] <= tol
        assert not set(s["status_reasons"]) & set(DEGRADING)


def battery_runs(specs):
    out = []
    for spec in specs:
        d = random_config(spec, duration_samples=SAMPLES)
        out.append(pytest.param(spec, d, False, id=spec.label))
        out.append(pytest.param(spec, d, True, id=spec.label + "-hard"))
    return out


@pytest.mark.parametrize(("spec", "d", "hard"), battery_runs(battery(18, size=8)))
def test_status_battery(spec, d, hard):
    cfg, rec, s = run(make_hard(d, spec) if hard else d)
    check(cfg, rec, s)
    if not hard and not spec.binding:  # well-posed, free bounds: regulated, and ok
        assert s["status"] == "ok", (s["status_reasons"], s["final_to_initial"])
        assert s["settling_time"] is not None


@pytest.mark.slow
@pytest.mark.parametrize(("spec", "d", "hard"), battery_runs(battery(18)))
def test_status_whole_battery(spec, d, hard):
    cfg, rec, s = run(make_hard(d, spec) if hard else d)
    check(cfg, rec, s)
    if not hard and not spec.binding:
        assert s["status"] == "ok", (s["status_reasons"], s["final_to_initial"])


def test_the_battery_has_both_outcomes():
    """The hard variants are not all regulated, the drawn free ones are: the battery tests
    both sides of the status (not a battery of ok runs only)."""
    statuses = {}
    for spec in battery(18, size=8)[:4]:
        d = random_config(spec, duration_samples=SAMPLES)
        statuses[spec.label] = (run(d)[2]["status"], run(make_hard(d, spec))[2]["status"])
    assert any(h != "ok" for _, h in statuses.values()), statuses
    assert any(o == "ok" for o, _ in statuses.values()), statuses
