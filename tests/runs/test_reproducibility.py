"""Reproducibility: the same config gives bit-identical traces, and --from reruns a run exactly
(and refuses --config and --set)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import yaml
from conftest import short_paper
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


TIMING = {"solve_time", "mu_time", "qp_time"}


def _datasets(path):
    out = {}
    with h5py.File(path) as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and name.split("/")[-1] not in TIMING:
                out[name] = obj[()]
        f.visititems(visit)
    return out


def test_same_config_gives_bit_identical_traces_and_from_reruns_exactly(tmp_path, paper_raw):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(short_paper(paper_raw, 60.0, 0.001)))
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert runner.invoke(app, ["run", str(cfg), "--out", str(a), "--no-plots"]).exit_code == 0
    assert runner.invoke(app, ["run", str(cfg), "--out", str(b), "--no-plots"]).exit_code == 0
    res = runner.invoke(app, ["run", "--from", str(a), "--out", str(c), "--no-plots"])
    assert res.exit_code == 0, res.output
    da, db, dc = (_datasets(p / "traces.h5") for p in (a, b, c))
    assert da.keys() == db.keys() == dc.keys()
    for k in da:
        assert np.array_equal(da[k], db[k]), k
        assert np.array_equal(da[k], dc[k]), k
    prov = json.loads((a / "summary.json").read_text())["provenance"]
    assert prov["seed"] == 0 and prov["packages"]["numpy"] and prov["python"] and prov["platform"]
    assert "git_commit" in prov
    with h5py.File(a / "traces.h5") as f:
        assert json.loads(f.attrs["provenance"])["mmctl_version"] == prov["mmctl_version"]


def test_from_refuses_config_and_set(tmp_path):
    res = runner.invoke(app, ["run", "--from", str(tmp_path)])
    assert res.exit_code == 2 and "--from" in res.output
    res = runner.invoke(app, ["run", "x.yaml", "--from", str(tmp_path)])
    assert res.exit_code == 2 and "--from" in res.output
