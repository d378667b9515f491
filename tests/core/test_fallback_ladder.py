"""The fallback ladder of a sample: a solver failure is retried, then the plan shifted, then the
input held; a retry that solved is `retried` (in the trace and the tables); infeasible hard
constraints are handled."""

from __future__ import annotations

import copy
import csv

import numpy as np
import pytest
from conftest import TINY, short_paper, simulate, simulate_summary, warning_codes, write
from typer.testing import CliRunner

from mmctl.build import build
from mmctl.cli import app
from mmctl.config import validate
from mmctl.core.controller import STATUSES
from mmctl.study.table import SAMPLE_STATUSES
from mmctl.trace import read_trace


def statuses(rec):
    return [(s.status, s.rung) for _, _, s in rec.samples]


runner = CliRunner()


def retry_config(kind):
    d = copy.deepcopy(TINY)
    d["controller"] = {"kind": kind}
    d["x0"] = [0.9, -0.3, 0.2]
    d["mpc"].update(qp_max_iter=1, u_bounds={"lower": -1.1, "upper": 1.1})  # binding U0
    d["simulation"]["regulation"] = {"fraction": 1.0}
    return d


def test_solver_failure_forced_by_a_setting_is_retried(paper_raw):
    d = short_paper(paper_raw, 60.0, 0.01, qp_max_iter=1)
    _, rec, res = simulate(d)
    st = statuses(rec)
    # samples whose unconstrained minimiser is feasible call no solver (qp_status
    # "unconstrained"); every sample that calls it fails at 1 iteration and is retried
    solver = [s.qp_status != "unconstrained" for _, _, s in rec.samples]
    assert solver[0]  # x0 violates two boxes: the QP is needed
    # a retry that solved is `retried`, not `fallback`
    assert all(s == (("retried", "retry") if used else ("solved", ""))
               for s, used in zip(st, solver, strict=True))
    assert res.status_counts["retried"] == sum(solver) and res.status_counts["fallback"] == 0
    # the retried solves are real solves: same moves as an unconstrained-iteration run
    _, rec_ok, _ = simulate(short_paper(paper_raw, 60.0, 0.01))
    for (_, _, a), (_, _, b) in zip(rec.samples, rec_ok.samples, strict=True):
        assert np.allclose(a.u0, b.u0, atol=1e-5)


def test_ladder_without_retry_shifts_then_holds(paper_raw):
    d = short_paper(paper_raw, 150.0, 0.05, qp_max_iter=1, qp_retry=False)
    _, rec, res = simulate(d)
    st = statuses(rec)
    # no plan at the first sample: hold (zero input clipped into U0) -> failed
    assert st[0] == ("failed", "hold")
    assert all(s == ("failed", "hold") for s in st)
    assert res.status_counts["failed"] == len(st)
    for _, _, s in rec.samples:
        assert np.all(s.u0 == 0.0) and np.isnan(s.slack)


def test_shifted_plan_rung_after_a_good_solve(paper_raw):
    """A plan from a solve is shifted for at most Np failed samples, then the input is held."""
    exp = build(validate(short_paper(paper_raw, 15.0, 0.05)))
    ctrl = exp.controller()
    x = exp.config.x0
    good = ctrl.step(x)
    assert good.rung == ""
    ctrl.qp_settings.max_iter = 1
    object.__setattr__(ctrl.design.settings, "qp_retry", False)  # frozen dataclass
    m, Np = 2, exp.mpc.Np
    rungs = []
    for k in range(Np + 2):
        s = ctrl.step(x)
        rungs.append((s.status, s.rung))
        if k < Np:
            expected = np.clip(good.U[(k + 1) * m : (k + 2) * m] if k + 1 < Np else good.U[-m:],
                               exp.mpc.u0_lower, exp.mpc.u0_upper)
            assert np.allclose(s.u0, expected)
    assert rungs[:Np] == [("fallback", "shifted_plan")] * Np
    assert rungs[Np:] == [("failed", "hold")] * 2


def test_infeasible_hard_constraints_are_handled(paper_raw):
    """Hard state constraints: x0 violates models 3 and 4, the QP is infeasible at t = 0."""
    d = short_paper(paper_raw, 60.0, 0.01, soft_constraints=False)
    _, rec, res = simulate(d)
    first = rec.samples[0][2]
    assert first.qp_status == "primal_infeasible"
    assert (first.status, first.rung) == ("failed", "hold")
    assert res.status == "complete"
    assert all(s.status in ("solved", "retried", "fallback", "failed") for _, _, s in rec.samples)


@pytest.mark.parametrize("kind", ["ism_minmax", "ism_minmax_exact", "minmax", "multistage"])
def test_a_solved_retry_is_retried_not_fallback(kind):
    _exp, rec, _res, s = simulate_summary(retry_config(kind))
    steps = [st for _, _, st in rec.samples]
    assert any(st.rung == "retry" for st in steps)
    for st in steps:  # a retry that solved is `retried`, whatever the kind
        assert (st.status == "retried") == (st.rung == "retry"), (st.status, st.rung)
    assert s["status_counts"]["retried"] >= 1 and s["status_counts"]["fallback"] == 0
    assert s["status"] == "ok" and "samples_retried" in warning_codes(s)
    assert s["retried_samples"] == s["status_counts"]["retried"]


def test_retried_in_the_trace_and_the_tables(tmp_path):

    out = tmp_path / "sw"
    res = runner.invoke(app, ["sweep", str(write(tmp_path, retry_config("minmax"))), "-o",
                              str(out), "-p", "mpc.qp_max_iter=1,200", "--no-plots"])
    assert res.exit_code == 0, res.output
    with (out / "summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert int(rows[0]["retried"]) >= 1 and rows[1]["retried"] == "0"
    assert rows[0]["why"] == "" and "samples_retried" in rows[0]["warnings"]
    tr = read_trace(out / rows[0]["dir"] / "traces.h5")
    status, rung = tr.mpc["status"], tr.mpc["rung"]
    assert np.array_equal(status == "retried", rung == "retry") and (status == "retried").any()


def test_every_sample_status_is_listed():
    assert SAMPLE_STATUSES == STATUSES
    from mmctl.trace import MPC_SIGNALS

    assert all(k in MPC_SIGNALS["status"][2] for k in STATUSES)
