"""--seeds on a sweep without a random element warns (and which seeded sweeps do)."""

from __future__ import annotations

import copy

import pytest
from conftest import TINY, write
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.config import validate

runner = CliRunner()


def test_seeds_without_a_random_element_warns(tmp_path):
    """The K runs would be identical: a warning line (the sweep still runs: ensembles of a
    deterministic config are allowed, e.g. to time the runs)."""
    d = copy.deepcopy(TINY)
    d["simulation"]["duration"] = 0.4
    res = runner.invoke(app, ["sweep", str(write(tmp_path, d)), "-o", str(tmp_path / "s"),
                              "--seeds", "2", "--no-plots"])
    assert res.exit_code in (0, 1), res.output  # (0.4 s: not regulated yet, not ok)
    warn = [ln for ln in res.output.splitlines() if ln.startswith("mmctl: warning: --seeds")]
    assert len(warn) == 1 and "identical" in warn[0] and "2 runs" in warn[0]
    res = runner.invoke(app, ["sweep", str(write(tmp_path, d)), "-o", str(tmp_path / "t"),
                              "-p", "mpc.Np=3,4", "--no-plots"])
    assert "warning: --seeds" not in res.output  # no --seeds: no warning


@pytest.mark.parametrize(("noise", "grid", "warns"), [
    (False, {}, True),
    (True, {}, False),  # the base has noise
    (False, {"disturbance.noise.std": [0.01]}, False),  # a swept key inside a random element
    (False, {"plant.mismatch.relative": [0.01]}, False),
    (False, {"disturbance": [{}]}, False),  # a section above one
    (False, {"mpc.Np": [3, 4]}, True),
])
def test_which_seeded_sweeps_warn(capsys, noise, grid, warns):
    from mmctl.cli import _warn_without_random_element

    d = copy.deepcopy(TINY)
    d["seed"] = 0
    if noise:
        d["disturbance"]["noise"] = {"kind": "white", "std": 0.01, "clip_to_delta": True}
    _warn_without_random_element(validate(d), grid, None, 4)
    err = capsys.readouterr().err
    assert ("the 4 runs of each grid point are identical" in err) == warns, err
