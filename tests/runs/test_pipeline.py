"""One run, one path: mmctl.simulate, mmctl run and a sweep's worker all go through
runs.pipeline.execute (same status, warnings and metrics for one configuration); RunRecord; the
sliding-loss rule as the message writes it; a run uses one BLAS thread."""

from __future__ import annotations

import copy
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from conftest import TINY
from typer.testing import CliRunner

import mmctl
from mmctl.cli import app
from mmctl.config import validate
from mmctl.core.settings import SLIDING_LOSS_FACTOR, sliding_loss_threshold
from mmctl.core.simulate import MemoryRecorder
from mmctl.runs.metrics import RUN_METRICS
from mmctl.runs.pipeline import design, execute
from mmctl.runs.pipeline import run as write_run
from mmctl.status import RunStatus, assess
from mmctl.study.sweep import run_one

SMALL = {**copy.deepcopy(TINY), "name": "small"}  # the tiny config under its own name


#: what differs between two runs of one configuration: the clock and where it ran
VARYING = {"provenance", "wall_time", "import_time", "design_time", "controller_time",
           "fine_time", "time_per_sample", "time_per_fine_step", "write_time", "jit_time",
           "plot_time"}


def outcome(summary: dict) -> dict:
    """A summary without what varies from run to run."""
    return {k: v for k, v in summary.items() if k not in VARYING}


def small(**over) -> dict:
    raw = copy.deepcopy(SMALL)
    for key, value in over.items():
        section, name = key.split("__")
        raw[section][name] = value
    return raw


def test_run_uses_one_blas_thread(monkeypatch, tmp_path, paper_cfg):
    """mmctl run limits every loaded BLAS/OpenMP pool to one thread (MMCTL_BLAS_THREADS)."""
    from threadpoolctl import threadpool_info

    from mmctl.runs import pipeline

    seen = {}

    def probe(*args, **kw):
        seen["threads"] = [p["num_threads"] for p in threadpool_info()]
        raise RuntimeError("stop here")

    monkeypatch.setattr(pipeline, "_write_run", probe)
    with pytest.raises(RuntimeError, match="stop here"):
        pipeline.run(paper_cfg, out=tmp_path / "r", plots=False)
    assert seen["threads"] and set(seen["threads"]) == {1}


@pytest.mark.parametrize("over", [{}, {"ism__beta_max": 0.01}], ids=["ok", "sliding_lost"])
def test_simulate_and_mmctl_run_record_the_same_run(tmp_path, over):
    raw = small(**over)
    mem = mmctl.simulate(raw)
    cfg_file = tmp_path / "small.yaml"
    cfg_file.write_text(yaml.safe_dump(raw))
    res = CliRunner().invoke(app, ["run", str(cfg_file), "--out", str(tmp_path / "r"),
                                   "--no-plots"])
    assert res.exit_code in (0, 4), res.output
    disk = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert outcome(mem.summary) == outcome(disk)
    assert mem.status == disk["status"] == ("ok" if not over else "degraded")
    assert all(m.name in disk for m in RUN_METRICS)


def test_a_sweep_worker_records_what_run_records(tmp_path):
    over = {"mpc.Np": 4, "ism.gain": 2.5}
    raw = small(mpc__Np=4, ism__gain=2.5)
    direct = write_run(validate(raw), tmp_path / "direct", plots=False).summary
    worker = run_one(copy.deepcopy(SMALL), over, str(tmp_path / "worker"),
                     str(tmp_path / "worker.lock"), False)
    assert outcome(worker) == outcome(direct)
    assert worker["status"] == "ok"


def test_execute_returns_a_record_of_its_summary():
    cfg = validate(small(ism__beta_max=0.01))
    rec = MemoryRecorder()
    ex = execute(cfg, rec, prov={"seed": None})
    record = ex.record
    assert record.status is RunStatus.DEGRADED and record.summary["status"] == "degraded"
    assert record.warnings is record.summary["warnings"]
    assert [w["code"] for w in record.warnings] == ["sliding_mode_lost"]
    assert list(record.metrics) == [m.name for m in RUN_METRICS]
    assert record.metrics["ise"] == record.summary["ise"] > 0
    assert record.summary["provenance"] == {"seed": None}
    assert record.summary["design_time"] == ex.design_time > 0
    assert ex.result.samples == record.summary["samples"] == 10  # 2 s at Ts = 0.2 s


def test_execute_refuses_a_design_of_another_configuration():
    a, b = validate(small()), validate(small(mpc__Np=4))
    with pytest.raises(ValueError, match="another configuration"):
        execute(b, MemoryRecorder(), prov={}, designed=design(a))


def test_a_design_error_leaves_no_run_directory(tmp_path):
    raw = small()
    raw["plant"]["A"] = [[[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]] * 2  # x2 unstable,
    # not actuated: no stabilising design
    with pytest.raises(mmctl.DesignError):
        mmctl.run(raw, tmp_path / "r", plots=False)
    assert not (tmp_path / "r").exists()


def test_the_sliding_loss_message_writes_the_rule_that_computed_the_threshold():
    ism = SimpleNamespace(enabled=True, beta_max=0.5)
    tau = 0.002
    thr = sliding_loss_threshold(ism, tau)
    assert thr == pytest.approx(SLIDING_LOSS_FACTOR * 2 * 0.5 * tau)
    assert sliding_loss_threshold(SimpleNamespace(enabled=False, beta_max=0.5), tau) == math.inf
    r = SimpleNamespace(status="complete", diverged_at=None, samples=4, max_abs_s=2 * thr,
                        max_input_violation=0.0, sliding_lost_at=0.5, status_counts={},
                        max_box_excess=0.0, box_excess_at=None, max_violation=0.0,
                        x_final=np.zeros(1), norm_x0=1.0, a2_margin=-1.0, max_norm_phi=0.0)
    status, warnings = assess(r, sliding_threshold=thr)
    assert status == "degraded"
    (w,) = warnings
    assert f"exceeds {SLIDING_LOSS_FACTOR:g} x 2 beta_max tau = {thr:.3g}" in w["message"]
