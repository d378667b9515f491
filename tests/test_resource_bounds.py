"""Resource bounds (issue 20, item 11): a seeds ensemble validated once per grid point, a
summarize that streams its table, a design-size budget checked before anything is built
(run, validate, mmctl.simulate), a trace that must fit in memory for mmctl.simulate, and a
cap on --workers. No wall time is asserted: the scaling is tested by counts and budgets
(docs/performance.md has the measurements)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import read_yaml, set_path, validate
from mmctl.study import spec as spec_mod
from mmctl.study.grammar import add_seeds, format_value, parse_seeds

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
UNCERTAIN = ROOT / "configs" / "four_tank_uncertain.yaml"


def _count_validations(monkeypatch) -> list[int]:
    calls = [0]
    real = spec_mod.validate

    def counting(raw):
        calls[0] += 1
        return real(raw)

    monkeypatch.setattr(spec_mod, "validate", counting)
    return calls


# ------------------------------------------------------------------------- 11 (a) seeds
def test_a_seeds_ensemble_is_validated_once_per_grid_point(monkeypatch):
    base = read_yaml(UNCERTAIN)
    calls = _count_validations(monkeypatch)
    spec = spec_mod.build_sweep(base, add_seeds({"mpc.Np": [4, 6]}, parse_seeds("500")), None)
    assert len(spec.runs) == 1000
    assert calls[0] == 2  # one per value of mpc.Np, not one per run


def test_a_seeds_ensemble_ids_and_errors_equal_those_of_full_validation():
    """Every run's id is the hash of its own validated config (the ids of sweeps written
    before stay valid for --resume), on a config with all three random elements; a grid
    point that does not validate gives every one of its seeds its error."""
    base = read_yaml(UNCERTAIN)
    grid = add_seeds({"mpc.Np": [4, 0]}, parse_seeds("7:12"))
    spec = spec_mod.build_sweep(base, grid, {"samples": 2, "seed": 3,
                                             "params": {"ism.gain": {"uniform": [3.6, 5.0]}}})
    assert len(spec.runs) == 20
    for r in spec.runs:
        raw = copy.deepcopy(base)
        for k, v in r.overrides.items():
            set_path(raw, k, v)
        if r.overrides["mpc.Np"] == 0:
            assert r.error and "mpc.Np" in r.error
            assert r.run_id == spec_mod.config_hash(raw)
        else:
            assert r.error is None
            assert r.run_id == spec_mod.config_hash(validate(raw).raw)
    assert len({r.run_id for r in spec.runs}) == 20


def test_a_seeds_that_are_not_plain_seeds_are_validated_each():
    base = read_yaml(UNCERTAIN)
    spec = spec_mod.build_sweep(base, {"seed": [1, -1, True, "x", 2**64]}, None)
    assert [r.error is None for r in spec.runs] == [True, False, False, False, False]
    assert all("seed" in r.error for r in spec.runs[1:])


def test_a_format_value_of_an_int_is_what_yaml_writes():
    for v in (0, 7, -3, 2**64 - 1, 10**30):
        assert format_value(v) == str(v)
    assert format_value(True) == "true" and format_value(1.0) == "1.0"


def test_a_dry_run_of_many_seeds_validates_once(monkeypatch):
    calls = _count_validations(monkeypatch)
    res = runner.invoke(app, ["sweep", str(UNCERTAIN), "--seeds", "2000", "--dry-run"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[-1].startswith("2000 runs, fingerprint") and len(lines) == 2001
    assert calls[0] == 1
    assert json.dumps(lines[1].split()[2]) == '"seed=1"'
