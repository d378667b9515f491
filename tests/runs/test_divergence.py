"""Divergence stops the run and keeps the trace."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import TINY
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.trace import read_trace

runner = CliRunner()


@pytest.mark.parametrize(("expr", "bound"), [("log(t - 1)", 1e6), ("exp(t)", 1e3)])
def test_divergence_stops_the_run_and_keeps_the_trace(tmp_path, expr, bound):
    d = json.loads(json.dumps(TINY))
    d["disturbance"] = {"expr": [expr]}
    d["ism"]["enabled"] = False
    d["simulation"].update(duration=30.0, divergence_bound=bound)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    out = tmp_path / "run"
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert "diverged" in res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged"
    tr = read_trace(out / "traces.h5")
    assert tr.attrs["status"] == "diverged" and tr.attrs["complete"] is True
    x = tr["x"]
    assert np.all(np.isfinite(x)) and np.abs(x).max() <= bound
    assert tr["t"][-1] < summary["diverged_at"] <= 30.0
    if expr.startswith("log"):
        assert summary["diverged_at"] <= 0.02  # NaN from the first steps on
    assert (out / "fig1.png").is_file()
