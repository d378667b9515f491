"""controller.kind: the paper's controller and its baselines share the pipeline and trace."""


from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import linear_raw, random_multimodel, short_paper

from mmctl.build import build
from mmctl.config import CONTROLLER_KINDS, validate
from mmctl.core.simulate import MemoryRecorder


def run(raw, kind, nominal=1):
    d = copy.deepcopy(raw)
    d["controller"] = {"kind": kind, "nominal_model": nominal}
    exp = build(validate(d))
    rec = MemoryRecorder()
    res = exp.run(rec)
    return exp, rec, res


@pytest.fixture(scope="module")
def linear_raw_cfg():
    A, B = random_multimodel(np.random.default_rng(11), 4, 2, 3)
    d = linear_raw(A, B)
    d["disturbance"] = {"expr": ["0.1*sin(3*t)", "0.05"]}
    d["switching"] = {"times": [0, 1.0], "models": [1, 3]}
    d["mpc"]["x_bounds"] = {"lower": -2, "upper": 2}
    d["mpc"]["u_bounds"] = {"lower": -6, "upper": 6}
    return d


def _exact_and_paper(n, m, N, seed, **kw):
    from conftest import mpc_settings as settings

    from mmctl.core.controller import MinMaxMPC, design
    from mmctl.core.exact import ExactMinMaxMPC
    from mmctl.core.models import MultiModel

    rng = np.random.default_rng(seed)
    A, B = random_multimodel(rng, n, m, N)
    st = settings(n, m, N, **kw)
    d = design(MultiModel(A, B), st)
    return ExactMinMaxMPC(d), MinMaxMPC(d), rng


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_every_kind_runs_on_the_paper_example(paper_raw, kind):
    _, rec, res = run(short_paper(paper_raw, 90.0, 0.01), kind, nominal=3)
    assert res.status == "complete" and res.status_counts["failed"] == 0
    u1 = rec["u1"]
    if kind.startswith("ism_"):
        assert np.abs(u1).max() > 0
    else:
        assert np.all(u1 == 0)
    for _, _, s in rec.samples:
        assert s.mu.shape == (4,) and abs(s.mu.sum() - 1) < 1e-12 and s.mu.min() >= 0
        if kind.endswith("nominal"):
            assert s.mu[2] == 1.0 and np.isnan(s.J_models[[0, 1, 3]]).all()


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_every_kind_runs_on_a_random_linear_multimodel(linear_raw_cfg, kind):
    _, rec, res = run(linear_raw_cfg, kind, nominal=2)
    assert res.status == "complete" and len(rec.samples) == 4


def test_full_and_reduced_paper_controllers_give_the_same_first_move(paper_raw):
    d = short_paper(paper_raw, 15.0, 0.01)
    _, rec_r, _ = run(d, "ism_minmax")
    _, rec_f, _ = run(d, "ism_minmax_full")
    assert np.allclose(rec_r.samples[0][2].u0, rec_f.samples[0][2].u0, atol=1e-7)


def test_baselines_without_ism_predict_with_the_plant_dynamics(paper_raw):
    exp = build(validate({**copy.deepcopy(paper_raw), "controller": {"kind": "minmax"}}))
    d = exp.controller().design
    assert d.settings.dynamics == "plant" and d.ext.formulation == "full"
    assert np.array_equal(d.Abar, exp.model.A)
    assert not exp.ism.enabled
    exp = build(validate(copy.deepcopy(paper_raw)))
    d = exp.controller().design
    assert d.settings.dynamics == "sliding" and d.ext.formulation == "reduced"
    assert not np.allclose(d.Abar, exp.model.A)


def test_nominal_model_out_of_range_is_a_config_error(paper_raw):
    from mmctl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"controller\.nominal_model"):
        validate({**copy.deepcopy(paper_raw), "controller": {"kind": "nominal", "nominal_model": 5}})


@pytest.mark.parametrize("seed", range(5))
def test_exact_minmax_equals_the_paper_method_without_active_constraints(seed):
    exact, paper, rng = _exact_and_paper(4, 2, 3, seed)
    x = rng.standard_normal(4)
    se, sp_ = exact.step(x), paper.step(x)
    assert se.status == sp_.status == "solved"
    # the min-max value, both ways (the paper's U agrees with an independent epigraph solution
    # to ~1e-9, tests/core/test_minmax.py)
    v_star = sp_.J_models.max()
    excess = se.J_models.max() - v_star
    assert -1e-9 * v_star <= excess <= 1e-8 * v_star
    # strong convexity of sum mu° J_a: max_a J_a(U) - V* >= lambda_min(H(mu°))/2 |U - U*|^2,
    # so the interior point's move is as close to U* as its cost excess allows
    lam = np.linalg.eigvalsh(np.tensordot(sp_.mu, paper.H, axes=1)).min()
    bound = np.sqrt(2 * max(excess, 0.0) / lam) + 1e-9
    assert np.linalg.norm(se.U - sp_.U) <= bound
    assert np.linalg.norm(se.u0 - sp_.u0) <= 1e-4
    assert se.mu.min() >= 0 and se.mu.sum() == pytest.approx(1.0)
    top = se.J_models.max()
    assert np.all(se.J_models[se.mu > 1e-6] >= top * (1 - 1e-5))  # weight on maximal models


@pytest.mark.parametrize("seed", range(5))
def test_exact_minmax_is_never_worse_in_the_worst_case_with_constraints(seed):
    """Over the same feasible set, the exact min-max plan has a worst-case cost no higher than
    the paper's two-stage plan (mu° from the unconstrained problem, then the QP)."""
    n, m, N = 4, 2, 3
    kw = dict(x_lower=np.full((N, n), -0.45), x_upper=np.full((N, n), 0.45),
              u0_lower=np.full(m, -0.8), u0_upper=np.full(m, 0.8))
    exact, paper, rng = _exact_and_paper(n, m, N, seed, **kw)
    x = 0.5 * np.sign(rng.standard_normal(n)) * 0.8
    se, sp_ = exact.step(x), paper.step(x)
    if se.status != "solved" or sp_.status != "solved":
        pytest.skip("an active soft constraint: the worst-case costs are not comparable")
    assert se.J_models.max() <= sp_.J_models.max() * (1 + 1e-6) + 1e-12


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_the_registry_entry_decides_the_ism_and_the_formulation(linear_raw_cfg, kind):
    """What a kind's registry line says is what build makes: the ISM on exactly for the kinds
    that use it (U0 shrunk by beta_max (11), sliding dynamics), the full formulation without
    ISM or where the kind forces it, and the options it declares read."""
    from mmctl.core.controllers import CONTROLLERS

    entry = CONTROLLERS[kind]
    d = copy.deepcopy(linear_raw_cfg)
    d["ism"] = {"gain": 3.0, "offset": 0.3, "beta_max": 1.0}
    d["controller"] = {"kind": kind, "nominal_model": 2, "scenario_cost": "mean"}
    d["mpc"]["formulation"] = "reduced"
    cfg = validate(d)
    exp = build(cfg)
    assert exp.ism.enabled is entry.uses_ism
    assert exp.mpc.dynamics == ("sliding" if entry.uses_ism else "plant")
    shrink = 1.0 if entry.uses_ism else 0.0
    assert np.allclose(cfg.u0_upper, 6 - shrink) and np.allclose(cfg.u0_lower, -6 + shrink)
    want = "full" if not entry.uses_ism else (entry.formulation or "reduced")
    assert exp.mpc.formulation == want
    ctrl = exp.controller()
    first = ctrl.step(np.asarray(d["x0"], dtype=float))
    assert np.all(first.u0 >= cfg.u0_lower - 1e-9) and np.all(first.u0 <= cfg.u0_upper + 1e-9)
    if "nominal_model" in entry.options:  # one model of the N: the second, as asked
        assert ctrl.models == [1]


def test_the_schema_takes_exactly_the_registry_kinds(linear_raw_cfg):
    from mmctl.core.controllers import CONTROLLERS
    from mmctl.errors import ConfigError

    assert tuple(CONTROLLERS) == CONTROLLER_KINDS
    d = copy.deepcopy(linear_raw_cfg)
    d["controller"] = {"kind": "ism_minmax_typo"}
    with pytest.raises(ConfigError) as exc:
        validate(d)
    assert exc.value.key == "controller.kind"
    assert all(k in str(exc.value) for k in CONTROLLERS)
