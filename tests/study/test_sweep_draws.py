"""Issue 20 items 10 and 13: a sweep file's random draws. randint bounds outside a 64-bit
integer are a ConfigError naming the key (exit 2), not a ValueError traceback; draws that
repeat (sampling with replacement) are accepted and deduplicated (each distinct config runs
once, said on stderr and in sweep.yaml ``repeated_draws``), and an identical pair of runs is
blamed on where it came from, never on ``-p`` when -p was not given.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml
from conftest import PAPER_CONFIG, TINY

from mmctl.errors import ConfigError
from mmctl.study.grammar import check_random
from mmctl.study.spec import build_sweep, draw_samples

MMCTL = [sys.executable, "-m", "mmctl"]


def sweep_cli(tmp_path, doc: dict, *extra: str) -> subprocess.CompletedProcess:
    f = tmp_path / "sweep.yaml"
    f.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return subprocess.run([*MMCTL, "sweep", str(PAPER_CONFIG), "--sweep-file", str(f),
                           "--dry-run", *extra], capture_output=True, text=True, timeout=120,
                          check=False)


@pytest.mark.parametrize("bounds", [[1, 99999999999999999999999], [-(2**63) - 1, 5],
                                    [1, 2**63 - 1], [1, 1e30]])
def test_randint_bounds_outside_int64_are_exit_2_naming_the_key(tmp_path, bounds):
    res = sweep_cli(tmp_path, {"random": {"samples": 3, "seed": 1, "params": {
        "simulation.record_every": {"randint": bounds}}}})
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("mmctl: config error: random.params.simulation.record_every.randint:")
    assert "2**63" in line


def test_randint_at_the_int64_edges_draws_inside_the_bounds():
    lo, hi = -(2**63), 2**63 - 2
    r = check_random({"samples": 50, "seed": 3, "params": {"k": {"randint": [lo, hi]}}})
    vals = [d["k"] for d in draw_samples(r)]
    assert all(lo <= v <= hi for v in vals) and len(set(vals)) > 1


def test_uniform_bounds_whose_span_overflows_are_refused():
    with pytest.raises(ConfigError, match=r"random\.params\.k\.uniform"):
        check_random({"samples": 2, "params": {"k": {"uniform": [-1e308, 1e308]}}})


def test_repeated_choice_draws_are_deduplicated_and_said(tmp_path):
    res = sweep_cli(tmp_path, {"random": {"samples": 6, "seed": 1, "params": {
        "mpc.Np": {"choice": [2, 3]}}}})
    assert res.returncode == 0, res.stderr
    runs = [ln for ln in res.stdout.splitlines() if ln.strip()[:1].isdigit() and "  " in ln]
    names = [ln.split()[-1] for ln in runs]
    assert sorted(names) == ["mpc.Np=2", "mpc.Np=3"], res.stdout  # each distinct config once
    assert "-p" not in res.stderr
    assert "4 random draw(s) repeat an earlier draw" in res.stderr


def test_dedup_counts_equal_the_repeats_of_the_draws():
    """Invariant: runs + repeated = grid points x samples, and the runs' configs are distinct."""
    random = check_random({"samples": 40, "seed": 7, "params": {
        "mpc.Np": {"randint": [2, 4]}, "ism.enabled": {"choice": [True, False]}}})
    draws = draw_samples(random)
    distinct = {(d["mpc.Np"], d["ism.enabled"]) for d in draws}
    spec = build_sweep(TINY, {"simulation.record_every": [1, 2]}, random)
    assert len(spec.runs) == 2 * len(distinct)
    assert len(spec.runs) + spec.repeated == 2 * 40
    assert len({r.run_id for r in spec.runs}) == len(spec.runs)
    assert [r.index for r in spec.runs] == list(range(len(spec.runs)))
    assert yaml.safe_load(spec.to_yaml("x"))["repeated_draws"] == spec.repeated


def test_identical_grid_points_blame_where_they_came_from(tmp_path):
    res = sweep_cli(tmp_path, {"grid": {"mpc.Np": [4, 4]}})
    assert res.returncode == 2
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("mmctl: config error: --sweep-file:") and "-p" not in line, line
    res = subprocess.run([*MMCTL, "sweep", str(PAPER_CONFIG), "-p", "mpc.Np=4,4", "--dry-run"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 2 and "mmctl: config error: -p:" in res.stderr, res.stderr
    with pytest.raises(ConfigError, match=r"^params: .*two points of params"):
        build_sweep(TINY, {"mpc.Np": [2, 2]}, None, "params")
