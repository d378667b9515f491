"""The run directory: names cannot escape the runs folder; the commit point is the rename of the
trace."""

from __future__ import annotations

import json

import yaml
from conftest import TINY
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.runs.directory import run_is_complete

runner = CliRunner()


def test_run_names_cannot_escape_the_runs_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    d = json.loads(json.dumps(TINY))
    d["name"] = "../../../etc/evil"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    res = runner.invoke(app, ["run", str(cfg), "--no-plots"])
    assert res.exit_code == 0, res.output
    made = [p for p in (tmp_path / "runs").iterdir()]
    assert len(made) == 1 and made[0].parent == tmp_path / "runs"
    assert ".." not in made[0].name and "/" not in made[0].name


def test_the_commit_point_is_the_rename_of_the_trace(tmp_path, small_paper):
    out = tmp_path / "r"
    assert runner.invoke(app, ["run", str(small_paper), "--out", str(out), "--no-plots"]).exit_code == 0
    assert run_is_complete(out)
    (out / "traces.h5").rename(out / "traces.h5.partial")  # killed just before the rename
    assert not run_is_complete(out)
    (out / "traces.h5.partial").rename(out / "traces.h5")
    (out / "summary.json").write_text("[1, 2]")
    assert not run_is_complete(out)
