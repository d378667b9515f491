"""Proposition 2 with the tight bound max ||B+ A^a||: no false warning for a structured system,
the tight and the paper bound, and one decision read by info and validate for the ISM offset."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import linear_raw, random_multimodel, write
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import validate
from mmctl.diagnostics import diagnose

runner = CliRunner()


def _ism_raw(A, B, gain, offset=0.1, delta=0.1, beta_max=2.0):
    d = linear_raw(np.asarray(A), np.asarray(B))
    d["ism"] = {"enabled": True, "gain": gain, "offset": offset, "beta_max": beta_max}
    d["disturbance"] = {"expr": ["0.05*sin(3*t)"], "gamma": 0.0, "delta": delta}
    d["mpc"]["x_bounds"] = {"lower": -3, "upper": 3}
    return d


def test_structured_system_with_bplus_a_zero_has_no_proposition2_warning(tmp_path):
    # B'A^a = 0 (A maps into the complement of range B): B+ A^a x = 0, s' = u1 + phi
    A = [[[-1.0, 2.0], [0.0, 0.0]], [[-2.0, 1.0], [0.0, 0.0]]]
    B = [[0.0], [1.0]]
    d = _ism_raw(A, B, gain=0.01)  # offset = delta: equality at x = 0
    dg = diagnose(validate(d))
    assert dg.max_BplusA_norm == 0.0 and dg.prop2_gain == 0.0
    assert dg.prop2_gain_paper > 2 > dg.gain  # the paper's bound would have warned
    assert not {"ism-gain", "ism-offset"} & {f.code for f in dg.findings}, dg.findings
    res = runner.invoke(app, ["info", str(write(tmp_path, d))])
    assert "holds for every x except x = 0, where it holds with equality" in res.output
    assert "only for 0 <" not in res.output
    # and the run keeps the sliding mode: max |s| within 2 beta_max tau (no loss)
    import mmctl

    out = mmctl.simulate(validate(d))
    assert out.summary["max_abs_s"] <= 2 * 2.0 * 0.01


def test_tight_and_paper_bounds_differ_and_the_tight_one_decides():
    A = [[[-1.0, 0.0], [0.0, -5.0]]]
    B = [[1.0], [0.0]]  # ||B+ A|| = 1, ||B+|| ||A|| = 5
    d = _ism_raw(A, B, gain=2.0, offset=0.2)
    dg = diagnose(validate(d))
    assert dg.prop2_gain == pytest.approx(1.0) and dg.prop2_gain_paper == pytest.approx(5.0)
    assert "ism-gain" not in {f.code for f in dg.findings}
    d["ism"]["gain"] = 0.5
    dg = diagnose(validate(d))
    [f] = [f for f in dg.findings if f.code == "ism-gain"]
    assert "max||B+ A^a|| + gamma = 1 " in f.message and "= 5)" in f.message
    # gamma adds to both
    d["disturbance"]["gamma"] = 0.25
    dg = diagnose(validate(d))
    assert dg.prop2_gain == pytest.approx(1.25) and dg.prop2_gain_paper == pytest.approx(5.25)


def test_tight_bound_on_random_systems_is_below_the_paper_bound():
    rng = np.random.default_rng(4)
    for _ in range(5):
        A, B = random_multimodel(rng, 4, 2, 3)
        dg = diagnose(validate(linear_raw(A, B)))
        Bp = np.linalg.pinv(B)
        assert dg.max_BplusA_norm == pytest.approx(max(np.linalg.norm(Bp @ a, 2) for a in A))
        assert dg.prop2_gain <= dg.prop2_gain_paper * (1 + 1e-12)


@pytest.mark.parametrize("offset", [0.11, 0.12, 0.12000001, 0.13])
def test_info_at_zero_and_validate_ism_offset_read_one_decision(tmp_path, offset):
    A, B = random_multimodel(np.random.default_rng(7), 3, 1, 2)
    d = _ism_raw(A, B, gain=50.0, offset=offset, delta=0.12, beta_max=200.0)
    p = write(tmp_path, d)
    info = runner.invoke(app, ["info", str(p)]).output
    val = runner.invoke(app, ["validate", str(p)]).output
    no = "at x = 0: NO" in info
    assert no == ("[ism-offset]" in val) == (offset < 0.12), (info, val)
    assert ("at x = 0: yes, with equality" in info) == (offset == 0.12)
