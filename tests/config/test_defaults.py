"""Defaults that cannot surprise: no ism: section means no ISM, an enabled ISM needs its three
numbers, and the forms of mpc.Q / mpc.R (a flat list is always the diagonal)."""


from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from conftest import TINY, write
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import validate
from mmctl.errors import ConfigError

runner = CliRunner()


# the double integrator of the issue: with the old defaults U0 = [0, 0] and it never moved
DOUBLE_INTEGRATOR = {
    "name": "double_integrator",
    "plant": {"kind": "linear", "A": [[[0.0, 1.0], [0.0, 0.0]]], "B": [[0.0], [1.0]]},
    "x0": [1.0, 0.0],
    "controller": {"kind": "minmax"},
    "mpc": {"Np": 10, "Ts": 0.2, "Q": 1.0, "R": 0.1, "u_bounds": {"lower": -1, "upper": 1}},
    "simulation": {"duration": 6.0, "step": 0.01, "record_every": 1},
}


def error(data) -> str:
    with pytest.raises(ConfigError) as exc:
        validate(data)
    return str(exc.value)


def tiny(**mpc):
    d = copy.deepcopy(TINY)
    d["mpc"].update(mpc)
    return d


def test_no_ism_section_means_no_ism_and_U0_is_U(tmp_path):
    cfg = validate(copy.deepcopy(DOUBLE_INTEGRATOR))
    assert cfg.cfg.ism.enabled is False
    assert (cfg.cfg.ism.gain, cfg.cfg.ism.offset, cfg.cfg.ism.beta_max) == (0.0, 0.0, 0.0)
    assert np.array_equal(cfg.u0_lower, [-1.0]) and np.array_equal(cfg.u0_upper, [1.0])
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(write(tmp_path, DOUBLE_INTEGRATOR)), "--out", str(out),
                              "--no-plots"])
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["final_norm_x"] < 0.5  # it moved (x0 has norm 1)
    # the resolved config re-runs as it is, still without ISM
    again = runner.invoke(app, ["run", "--from", str(out), "--out", str(tmp_path / "again"),
                                "--no-plots"])
    assert again.exit_code == 0, again.output


@pytest.mark.parametrize("controller", [None, {"kind": "ism_minmax"}, {"kind": "ism_nominal"}])
def test_ism_controller_without_ism_section_is_a_config_error(tmp_path, controller):
    d = copy.deepcopy(DOUBLE_INTEGRATOR)
    del d["controller"]
    if controller:
        d["controller"] = controller
    msg = error(d)
    kind = controller["kind"] if controller else "ism_minmax"
    assert msg.startswith("ism: ") and f"controller.kind {kind}" in msg and "kind: minmax" in msg
    assert ("(the default)" in msg) == (controller is None)
    res = runner.invoke(app, ["run", str(write(tmp_path, d)), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "config error: ism:" in res.output
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("missing", ["gain", "offset", "beta_max"])
def test_enabled_ism_needs_gain_offset_and_beta_max(missing):
    d = copy.deepcopy(TINY)
    del d["ism"][missing]
    assert error(d).startswith(f"ism.{missing}: expected a value")


def test_enabled_ism_refuses_beta_max_zero():
    d = copy.deepcopy(TINY)
    d["ism"]["beta_max"] = 0.0
    assert error(d).startswith("ism.beta_max: expected a positive bound")


def test_disabled_ism_needs_nothing_and_does_not_shrink_U0():
    d = copy.deepcopy(TINY)
    d["ism"] = {"enabled": False}
    cfg = validate(d)
    assert np.array_equal(cfg.u0_lower, [-3.0]) and np.array_equal(cfg.u0_upper, [3.0])
    d["ism"] = {"enabled": True, "gain": 1.0, "offset": 0.1, "beta_max": 0.5}
    cfg = validate(d)
    assert np.array_equal(cfg.u0_lower, [-2.5]) and np.array_equal(cfg.u0_upper, [2.5])


def test_beta_max_that_shrinks_U0_to_a_point_is_refused():
    d = copy.deepcopy(TINY)
    d["ism"]["beta_max"] = 3.0  # U = [-3, 3]: U0 = [0, 0]
    msg = error(d)
    assert msg.startswith("mpc.u_bounds:") and "ism.beta_max" in msg and "mpc.u0_bounds" in msg
    d["mpc"]["u0_bounds"] = {"lower": -1, "upper": 1}  # the way out the message names
    validate(d)


def test_paper_config_is_unaffected(paper_cfg):
    assert paper_cfg.cfg.ism.enabled and paper_cfg.cfg.ism.beta_max == 0.74


def test_flat_list_is_the_diagonal_even_when_n_equals_N():
    d = copy.deepcopy(DOUBLE_INTEGRATOR)  # n = 2
    d["plant"]["A"] = [[[0.0, 1.0], [0.0, 0.0]], [[0.0, 1.0], [-1.0, 0.0]]]  # N = 2
    d["mpc"]["Q"] = [1, 10]
    cfg = validate(d)
    assert np.array_equal(cfg.Q, [np.diag([1.0, 10.0])] * 2)
    d["mpc"]["Q"] = {"per_model": [1, 10]}  # the per-model scalars
    cfg = validate(d)
    assert np.array_equal(cfg.Q, [np.eye(2), 10 * np.eye(2)])


def test_diagonal_of_the_wrong_length_names_both_forms():
    msg = error(tiny(Q=[1, 10]))  # n = 3, N = 2: once read as per-model weights
    assert msg.startswith("mpc.Q: expected a diagonal: a list of 3 numbers")
    assert "{per_model: [W1, ..., WN]} with N = 2" in msg
    assert error(tiny(R=[0.1, 0.2])).startswith("mpc.R: expected a diagonal: a list of 1 numbers")


def test_per_model_forms():
    cfg = validate(tiny(Q={"per_model": [2.0, [1, 2, 3]]}, R=[0.5]))
    assert np.array_equal(cfg.Q[0], 2 * np.eye(3)) and np.array_equal(cfg.Q[1], np.diag([1, 2, 3]))
    assert np.array_equal(cfg.R, [[[0.5]]] * 2)
    mats = [np.eye(3).tolist(), (2 * np.eye(3)).tolist()]
    cfg = validate(tiny(Q=mats))  # a list of N matrices can only be per model
    assert np.array_equal(cfg.Q[1], 2 * np.eye(3))
    cfg = validate(tiny(Q=np.eye(3).tolist()))  # one matrix for every model
    assert np.array_equal(cfg.Q, [np.eye(3)] * 2)


@pytest.mark.parametrize(
    ("Q", "key", "text"),
    [
        ({"per_model": [1]}, "mpc.Q.per_model:", "a list of N = 2 weights"),
        ({"per_model": [1, [1, 2]]}, "mpc.Q.per_model[1]:", "a diagonal: a list of 3 numbers"),
        ({"diag": [1, 2, 3]}, "mpc.Q:", "{per_model: [W1, ..., WN]}"),
        ([1, np.eye(3).tolist()], "mpc.Q:", "a list mixing numbers and lists"),
        ([np.eye(3).tolist()] * 3, "mpc.Q:", "one 3 x 3 matrix per model (N = 2)"),
        ([1, -1, 1], "mpc.Q:", "positive semidefinite"),
    ],
)
def test_bad_weights_name_the_key(tmp_path, Q, key, text):
    msg = error(tiny(Q=Q))
    assert msg.startswith(key) and text in msg, msg
    res = runner.invoke(app, ["validate", str(write(tmp_path, tiny(Q=Q)))])
    assert res.exit_code == 2 and key in res.output


def test_nominal_input_box_keeps_every_applied_input_in_U(rng):
    """(11): for u0 in U0 = U shrunk by beta_max and any ||u1||_inf <= beta_max, u0 + u1 in U;
    and U0 is the largest such box (its corners with u1 at +-beta_max reach U's faces)."""
    from mmctl.core.ism import nominal_input_box

    for _ in range(50):
        m = int(rng.integers(1, 5))
        lo = -rng.uniform(1, 5, m)
        hi = rng.uniform(1, 5, m)
        beta = float(rng.uniform(0, 0.9))
        l0, h0 = nominal_input_box(lo, hi, beta)
        u0 = rng.uniform(l0, h0, (200, m))
        u1 = rng.uniform(-beta, beta, (200, m))
        assert np.all(u0 + u1 >= lo - 1e-12) and np.all(u0 + u1 <= hi + 1e-12)
        np.testing.assert_allclose(l0 - beta, lo, rtol=0, atol=1e-12)
        np.testing.assert_allclose(h0 + beta, hi, rtol=0, atol=1e-12)
