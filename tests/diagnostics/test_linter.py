"""The design linter: mmctl validate / info refuse what run refuses and warn where the paper's
assumptions fail (mmctl.diagnostics), through the real CLI where exit codes matter; run names
the model and mode of a design error as validate does."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import PAPER_CONFIG, ROOT, linear_raw, random_multimodel, write
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import validate
from mmctl.diagnostics import CODES, diagnose

runner = CliRunner()


def lines(res) -> list[str]:
    return [ln for ln in res.output.splitlines() if ln.strip()]


def warned_keys(res) -> set[str]:
    return {ln.split(": ")[1] for ln in lines(res) if ln.startswith("warning: ")}


def clean_raw(seed: int = 7, n: int = 3, m: int = 1, N: int = 2) -> dict:
    """A random well-posed config on which the linter finds nothing: Proposition 2 met with
    margin, beta_max far above beta(x0), delta above the disturbance, x0 inside every box."""
    A, B = random_multimodel(np.random.default_rng(seed), n, m, N)
    g2 = np.linalg.norm(np.linalg.pinv(B), 2) * max(np.linalg.norm(a, 2) for a in A)
    d = linear_raw(A, B)
    d["disturbance"] = {"expr": ["0.1*sin(3*t)"] * m, "gamma": 0.0, "delta": 0.12}
    d["ism"] = {"enabled": True, "gain": float(1.2 * g2), "offset": 0.2,
                "beta_max": float(10 * (1.2 * g2 + 1))}
    d["mpc"]["x_bounds"] = {"lower": -2, "upper": 2}
    return d


def _unstabilisable(tmp_path):
    """Model 2 has an unstable mode on e2 that B = e1 cannot reach after the projection."""
    A, _ = random_multimodel(np.random.default_rng(11), 3, 1, 2)
    A[1] = np.diag([-1.0, 1.0, -1.0])
    B = np.array([[1.0], [0.0], [0.0]])
    return write(tmp_path, linear_raw(A, B))


def _ill_B(kind: str) -> np.ndarray:
    _, B = random_multimodel(np.random.default_rng(5), 3, 2, 2)
    if kind == "tiny":
        return B * 1e-300
    U, _, Vt = np.linalg.svd(B, full_matrices=False)
    return U @ np.diag([1.0, 1e-9]) @ Vt


def _set(d: dict, key: str, value) -> dict:
    d = copy.deepcopy(d)
    sec, name = key.split(".")
    d[sec][name] = value
    return d


def test_clean_config_has_no_finding(tmp_path):
    d = clean_raw()
    dg = diagnose(validate(d))
    assert dg.findings == [] and dg.design_ok
    assert dg.prop2_at_zero and dg.prop2_at_x0
    res = runner.invoke(app, ["validate", str(write(tmp_path, d)), "--strict"])
    assert res.exit_code == 0, res.output
    assert len(lines(res)) == 1 and "ok" in res.output and "warning" not in res.output


def test_paper_config_validates_with_its_documented_warnings():
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG)])
    assert res.exit_code == 0, res.output
    # docs/paper-notes.md: sup|phi| = 0.2515 > delta = 0.24; the printed U0 plus beta_bar is
    # not inside U; x0 violates the boxes of models 3 and 4. 3.51 < 3.5155 (the paper's bound)
    # but 3.51 > max||B+ A^a|| = 2.7585 (the bound Proposition 2's proof uses): no ism-gain
    assert warned_keys(res) == {"disturbance.delta", "mpc.u0_bounds",
                                "mpc.x_bounds[2]", "mpc.x_bounds[3]"}
    assert "0.2515" in res.output and "[ism-gain]" not in res.output
    assert "error" not in res.output
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG), "--strict"])
    assert res.exit_code == 2


def test_validate_refuses_what_run_refuses_and_names_the_model(tmp_path):
    p = _unstabilisable(tmp_path)
    res = runner.invoke(app, ["run", str(p), "--out", str(tmp_path / "o"), "--no-plots"])
    assert res.exit_code == 2 and "Riccati" in res.output  # what run says
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    errs = [ln for ln in lines(res) if "config error" in ln]
    assert len(errs) == 1 and " plant.A[1]:" in errs[0] and "[care]" in errs[0]
    assert "model 2" in errs[0] and "eigenvalue(s) 1 of Abar^2" in errs[0]
    assert "not reachable from B" in errs[0]
    assert "ok" not in res.output
    res = runner.invoke(app, ["info", str(p)])
    assert res.exit_code == 2 and "design: FAILS" in res.output and " plant.A[1]:" in res.output


def test_no_ism_design_is_checked_on_the_plant_dynamics(tmp_path):
    # without ISM the design uses A^a itself: an unreachable unstable mode of A^2 is refused
    A, _ = random_multimodel(np.random.default_rng(11), 3, 1, 2)
    A[1] = np.diag([-1.0, 1.0, -1.0])
    d = linear_raw(A, np.array([[1.0], [0.0], [0.0]]), controller={"kind": "minmax"})
    dg = diagnose(validate(d))
    assert [(f.code, f.key) for f in dg.errors] == [("care", "plant.A[1]")]
    assert "no ISM" in dg.errors[0].message
    # the nominal controller designs only its own model: model 1 is fine
    d["controller"] = {"kind": "nominal", "nominal_model": 1}
    assert diagnose(validate(d)).errors == []


def test_dare_failure_is_named(monkeypatch):
    import mmctl.core.controller as ctl
    from mmctl.errors import DesignError

    def broken(*_a, **_k):
        raise DesignError("no stabilising solution of the discrete Riccati equation (test)")

    monkeypatch.setattr(ctl, "dare", broken)
    d = clean_raw()
    d["mpc"]["terminal"] = "dare"
    dg = diagnose(validate(d))
    assert not dg.design_ok
    assert [(f.code, f.key) for f in dg.errors] == [("dare", "plant.A[0]"), ("dare", "plant.A[1]")]


@pytest.mark.parametrize(("kind", "code"), [("tiny", "b-scale"), ("cond", "b-condition")])
def test_ill_conditioned_B_is_a_clean_error_everywhere(tmp_path, kind, code):
    A, _ = random_multimodel(np.random.default_rng(5), 3, 2, 2)
    p = write(tmp_path, linear_raw(A, _ill_B(kind)))
    for cmd in ("validate", "info", "run"):
        args = [cmd, str(p)] + (["--out", str(tmp_path / "o"), "--no-plots"] if cmd == "run" else [])
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (cmd, res.output)
        assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
        assert len(lines(res)) == 1 and "Traceback" not in res.output, res.output
        assert " plant.B:" in res.output and f"[{code}]" in res.output
    assert not (tmp_path / "o" / "traces.h5").exists()


def test_moderately_conditioned_B_is_accepted(tmp_path):
    d = clean_raw(m=2)
    B = np.array(d["plant"]["B"])
    U, _, Vt = np.linalg.svd(B, full_matrices=False)
    d["plant"]["B"] = (U @ np.diag([1.0, 1e-3]) @ Vt).tolist()
    res = runner.invoke(app, ["validate", str(write(tmp_path, d))])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize(
    ("key", "value", "code", "key_named"),
    [
        ("ism.gain", 0.01, "ism-gain", "ism.gain"),
        ("ism.offset", 0.05, "ism-offset", "ism.offset"),
        ("ism.beta_max", 0.09, "ism-beta-max-phi", "ism.beta_max"),
    ],
)
def test_proposition2_warnings(tmp_path, key, value, code, key_named):
    d = _set(clean_raw(), key, value)
    dg = diagnose(validate(d))
    assert code in {f.code for f in dg.warnings}
    assert not (dg.prop2_at_zero and dg.prop2_at_x0)
    res = runner.invoke(app, ["validate", str(write(tmp_path, d))])
    assert res.exit_code == 0, res.output
    hit = [ln for ln in lines(res) if ln.startswith(f"warning: {key_named}: ") and f"[{code}]" in ln]
    assert len(hit) == 1, res.output
    assert runner.invoke(app, ["validate", str(write(tmp_path, d)), "--strict"]).exit_code == 2


def test_beta_max_below_beta_x0(tmp_path):
    d = clean_raw()
    dg0 = diagnose(validate(d))
    d["ism"]["beta_max"] = 0.5 * dg0.beta_x0  # above sup|phi| and delta, below beta(x0)
    dg = diagnose(validate(d))
    [f] = [f for f in dg.warnings if f.code == "ism-beta-max-x0"]
    assert f.key == "ism.beta_max" and "cap bites at x0" in f.message
    # it states the radius where Proposition 2 holds: |x| < (beta_max - delta) / g2, x0 outside
    r = (d["ism"]["beta_max"] - 0.12) / dg.prop2_gain
    assert dg.prop2_region == pytest.approx((0.0, r))
    assert f"|x| < {r:.4g}" in f.message and "x0 is OUTSIDE" in f.message
    assert {f.code for f in dg.warnings} == {"ism-beta-max-x0"}


def test_delta_below_sampled_disturbance():
    d = clean_raw()
    d["disturbance"]["delta"] = 0.05
    d["ism"]["offset"] = 0.06
    dg = diagnose(validate(d))
    assert {f.code for f in dg.warnings} == {"disturbance-delta"}
    assert dg.warnings[0].key == "disturbance.delta" and "0.1" in dg.warnings[0].message


def test_ism_warnings_only_when_the_ism_is_in_use():
    d = _set(clean_raw(), "ism.gain", 0.01)
    d["ism"]["beta_max"] = 0.05
    d["ism"]["enabled"] = False
    assert not {f.code for f in diagnose(validate(d)).warnings} & {"ism-gain", "ism-beta-max-phi"}
    d["ism"]["enabled"] = True
    d["controller"] = {"kind": "minmax"}
    assert not {f.code for f in diagnose(validate(d)).warnings} & {"ism-gain", "ism-beta-max-phi"}


def test_info_verdict_accounts_for_offset_and_beta_max(tmp_path, paper_raw):
    # gain above Proposition 2 but beta_max below sup|phi| = 0.2515: the old verdict said
    # "meets it (strictly)"; the sliding mode cannot be enforced
    d = copy.deepcopy(paper_raw)
    d["ism"].update(gain=4.0, beta_max=0.2)
    d["mpc"].pop("u0_bounds")
    d["mpc"]["u_bounds"] = {"lower": [-1.04, -1.28], "upper": [1.64, 1.31]}
    res = runner.invoke(app, ["info", str(write(tmp_path, d))])
    assert res.exit_code == 0, res.output
    assert "holds for no x" in res.output and "at x0: NO" in res.output
    assert "at x = 0: NO" in res.output
    assert "warning: ism.beta_max:" in res.output and "[ism-beta-max-phi]" in res.output
    d["ism"].update(gain=4.0, offset=0.3, beta_max=0.74, enabled=True)
    d["disturbance"]["delta"] = 0.26
    res = runner.invoke(app, ["info", str(write(tmp_path, d))])
    # the cap: only for |x| < (0.74 - 0.26) / g2, g2 = max||B+ A^a||; x0 inside
    cfg = validate(d)
    g2 = max(np.linalg.norm(np.linalg.pinv(cfg.B) @ a, 2) for a in cfg.A)
    assert f"only for |x| < {(0.74 - 0.26) / g2:.4g}" in res.output, res.output
    assert "at x = 0: yes; at x0: yes" in res.output


def test_degenerate_u0(tmp_path):
    d = clean_raw()
    d["mpc"]["u0_bounds"] = {"lower": [0.3], "upper": [0.3]}
    dg = diagnose(validate(d))
    [f] = [f for f in dg.warnings if f.code == "u0-degenerate"]
    assert f.key == "mpc.u0_bounds"
    # derived from U without ISM: U itself is a point in input 1
    d = clean_raw()
    d["ism"]["enabled"] = False
    d["mpc"]["u_bounds"] = {"lower": [0.0], "upper": [0.0]}
    res = runner.invoke(app, ["validate", str(write(tmp_path, d))])
    assert res.exit_code == 0
    assert any(ln.startswith("warning: mpc.u_bounds: ") and "[u0-degenerate]" in ln
               for ln in lines(res)), res.output


def test_u0_plus_beta_max_outside_u():
    d = clean_raw()
    b = d["ism"]["beta_max"]
    d["mpc"]["u_bounds"] = {"lower": -b - 1, "upper": b + 1}
    d["mpc"]["u0_bounds"] = {"lower": -2, "upper": 0.5}
    dg = diagnose(validate(d))
    assert [(f.code, f.key) for f in dg.warnings] == [("u0-outside-u", "mpc.u0_bounds")]
    assert not dg.u0_plus_beta_inside_u


def test_identical_sliding_dynamics(tmp_path):
    d = clean_raw()
    A = np.array(d["plant"]["A"])
    B = np.array(d["plant"]["B"])
    # model 2 differs from model 1 only in the matched direction: the ISM removes it
    A[1] = A[0] + B @ np.array([[0.7, -0.2, 0.4]])
    d["plant"]["A"] = A.tolist()
    d["ism"]["gain"] *= 3  # ||A^2|| grew: keep Proposition 2 met
    dg = diagnose(validate(d))
    assert [(f.code, f.key) for f in dg.warnings] == [("same-dynamics", "plant.A")]
    assert dg.same_dynamics and "Abar" in dg.warnings[0].message
    # without ISM the prediction models differ: no warning
    d["controller"] = {"kind": "minmax"}
    assert "same-dynamics" not in {f.code for f in diagnose(validate(d)).warnings}


def test_x0_outside_a_box_warns_and_strict_refuses(tmp_path):
    d = clean_raw()
    d["mpc"]["x_bounds"] = [{"lower": -2, "upper": 2}, {"lower": -2, "upper": [2, 0.1, 2]}]
    p = write(tmp_path, d)
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 0, res.output
    [w] = [ln for ln in lines(res) if ln.startswith("warning: ")]
    assert w.startswith("warning: mpc.x_bounds[1]: ") and "model 2" in w and "[2]" in w
    assert "1 warning)" in res.output
    res = runner.invoke(app, ["validate", str(p), "--strict"])
    assert res.exit_code == 2 and "ok" not in res.output


def test_every_code_is_documented():
    findings = (ROOT / "docs" / "findings.md").read_text()
    for code in CODES:
        assert f"`{code}`" in findings, code


def test_run_design_error_names_model_and_mode_as_validate(tmp_path):
    A, _ = random_multimodel(np.random.default_rng(11), 3, 1, 2)
    A[1] = np.diag([-1.0, 1.0, -1.0])
    d = linear_raw(A, np.array([[1.0], [0.0], [0.0]]))
    p = write(tmp_path, d)
    run = runner.invoke(app, ["run", str(p), "--out", str(tmp_path / "o"), "--no-plots"])
    val = runner.invoke(app, ["validate", str(p)])
    assert run.exit_code == 2 and val.exit_code == 2
    detail = "; eigenvalue(s) 1 of Abar^2 = (I - B B+) A^2 not reachable from B"
    [line] = [ln for ln in run.output.splitlines() if ln.strip()]
    assert line.startswith("mmctl: design error: model 2: ") and line.endswith(detail + " [care]")
    assert detail + " [care]" in val.output
    # a nominal controller on model 2 alone: the error still says model 2
    d["controller"] = {"kind": "ism_nominal", "nominal_model": 2}
    p = write(tmp_path, d, "n.yaml")
    run = runner.invoke(app, ["run", str(p), "--out", str(tmp_path / "o2"), "--no-plots"])
    assert run.exit_code == 2 and "model 2: " in run.output and detail in run.output
