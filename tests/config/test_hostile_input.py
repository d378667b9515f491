"""Hostile input is a config error of one line: integers beyond Python's limits, seeds numpy
refuses, a huge Ts, the YAML merge key, special or huge files refused before they are read."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
import yaml
from conftest import MMCTL, PAPER_CONFIG, one_line
from typer.testing import CliRunner

from mmctl.cli import app

runner = CliRunner()


BIG = "1" * 5000  # beyond Python's 4300-digit int-string limit


def test_huge_Ts_is_a_config_error_naming_mpc_Ts():
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG), "--set", "mpc.Ts=1e300"])
    assert res.exit_code == 2
    assert "mmctl: config error: mpc.Ts:" in res.output and "internal error" not in res.output


def test_the_yaml_merge_key_is_refused_by_name(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(PAPER_CONFIG.read_text() + "\nextra: &a {x: 1}\nmore:\n  <<: *a\n")
    res = runner.invoke(app, ["validate", str(p)])
    assert res.exit_code == 2 and "merge key <<" in one_line(res.output)


@pytest.mark.parametrize("where", ["set", "file", "p", "range", "sweep_file", "index"])
def test_integers_beyond_the_int_limit_are_config_errors(tmp_path, where):
    cfg = str(PAPER_CONFIG)
    if where == "set":
        args = ["validate", cfg, "--set", f"seed={BIG}"]
    elif where == "file":
        p = tmp_path / "c.yaml"
        raw = yaml.safe_load(PAPER_CONFIG.read_text())
        raw.pop("seed", None)
        p.write_text(yaml.safe_dump(raw) + f"seed: {BIG}\n")
        args = ["validate", str(p)]
    elif where == "p":
        args = ["sweep", cfg, "-p", f"seed=1,{BIG}", "--dry-run"]
    elif where == "range":
        args = ["sweep", cfg, "-p", f"seed=range({BIG})", "--dry-run"]
    elif where == "sweep_file":
        p = tmp_path / "s.yaml"
        p.write_text(f"grid:\n  seed: [1, {BIG}]\n")
        args = ["sweep", cfg, "--sweep-file", str(p), "--dry-run"]
    else:
        args = ["validate", cfg, "--set", f"mpc.x_bounds.{BIG}.upper=1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert one_line(res.output).startswith("mmctl: config error:")


@pytest.mark.parametrize("seed", ["18446744073709551616", "-9223372036854775809", "-1"])
def test_seeds_numpy_refuses_are_found_by_validate(seed):
    res = runner.invoke(app, ["validate", str(PAPER_CONFIG), "--set", f"seed={seed}"])
    assert res.exit_code == 2
    assert "mmctl: config error: seed:" in res.output


def test_the_largest_seed_runs(tmp_path, small_paper):
    res = runner.invoke(app, ["run", str(small_paper), "--out", str(tmp_path / "r"), "--no-plots",
                              "--set", f"seed={2**64 - 1}"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("kind", ["dev_zero", "fifo", "directory", "too_large"])
@pytest.mark.parametrize("command", ["validate", "sweep_file"])
def test_special_or_huge_files_are_refused_before_reading(tmp_path, kind, command):
    if kind == "dev_zero":
        p = Path("/dev/zero")
    elif kind == "fifo":
        p = tmp_path / "fifo"
        os.mkfifo(p)
    elif kind == "directory":
        p = tmp_path
    else:
        p = tmp_path / "big.yaml"
        with p.open("wb") as fh:
            fh.truncate(10 * 1024 * 1024 + 1)
    args = (["validate", str(p)] if command == "validate" else
            ["sweep", str(PAPER_CONFIG), "--sweep-file", str(p), "--dry-run"])
    # a subprocess with a timeout: a FIFO that were opened would hang forever
    res = subprocess.run([*MMCTL, *args], capture_output=True, text=True, check=False, timeout=60)
    assert res.returncode == 2, res.stderr
    line = one_line(res.stderr)
    assert line.startswith("mmctl: config error:") and "regular YAML file of at most 10 MB" in line
