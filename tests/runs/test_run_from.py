"""Issue 20, item 17: ``run --from RUN`` checks RUN/config.yaml against the config its trace
recorded: an edited config.yaml is refused naming the key; the recorded run re-runs."""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import pytest
import yaml
from conftest import TINY
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


def one_line(output: str) -> str:
    lines = output.strip().splitlines()
    assert len(lines) == 1, output
    return lines[0]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("from")
    cfg = base / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(copy.deepcopy(TINY)))
    out = base / "r0"
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture
def run_dir(recorded, tmp_path) -> Path:
    d = tmp_path / "r0"
    shutil.copytree(recorded, d)
    return d


def _edit(run_dir: Path, key: str, value) -> None:
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    section, name = key.split(".")
    cfg[section][name] = value
    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg))


@pytest.mark.parametrize(("key", "value"), [("mpc.Np", 4), ("simulation.duration", 1.0),
                                            ("ism.gain", 9.0)])
def test_an_edited_config_yaml_is_refused_naming_the_key(run_dir, tmp_path, key, value):
    _edit(run_dir, key, value)
    res = runner.invoke(app, ["run", "--from", str(run_dir), "--out", str(tmp_path / "again"),
                              "--no-plots"])
    assert res.exit_code == 2, res.output
    line = one_line(res.output)
    assert line.startswith("mmctl: run error: --from: ") and f"({key} differs" in line
    assert "Traceback" not in res.output and not (tmp_path / "again").exists()


def test_the_recorded_config_reruns_also_when_only_its_text_changed(run_dir, tmp_path):
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    (run_dir / "config.yaml").write_text("# reformatted\n" + yaml.safe_dump(cfg, indent=4,
                                                                           sort_keys=False))
    res = runner.invoke(app, ["run", "--from", str(run_dir), "--out", str(tmp_path / "again"),
                              "--no-plots"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "again" / "traces.h5").is_file()


def test_a_run_without_a_trace_says_which_config_it_reruns(run_dir, tmp_path):
    (run_dir / "traces.h5").unlink()
    res = runner.invoke(app, ["run", "--from", str(run_dir), "--out", str(tmp_path / "again"),
                              "--no-plots"])
    assert res.exit_code == 0, res.output
    assert f"holds no trace to check config.yaml against; re-running {run_dir / 'config.yaml'}" \
        in res.output


def test_a_damaged_trace_is_one_trace_error(run_dir, tmp_path):
    (run_dir / "traces.h5").write_bytes(b"not hdf5")
    res = runner.invoke(app, ["run", "--from", str(run_dir), "--out", str(tmp_path / "again"),
                              "--no-plots"])
    assert res.exit_code == 2 and one_line(res.output).startswith("mmctl: trace error: ")
