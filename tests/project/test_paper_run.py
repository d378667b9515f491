"""The paper example end to end through the real CLI (the acceptance run of the README)."""


from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import PAPER_CONFIG
from typer.testing import CliRunner

from mmctl.cli import app
from mmctl.trace import read_trace


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "run"
    res = CliRunner().invoke(app, ["run", str(PAPER_CONFIG), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def test_paper_run_regulates_and_respects_boxes(paper_run, paper_cfg):
    s = json.loads((paper_run / "summary.json").read_text())
    assert s["status"] == "ok"
    # the issue asks for < 1e-4; the run reaches about 1e-6 (the last digits move with the
    # chattering), so a margin of ten keeps the check meaningful
    assert s["final_norm_x"] < 1e-5
    assert s["status_counts"]["failed"] == 0
    assert s["status_counts"]["softened"] >= 1  # x0 violates models 3 and 4: reported
    tr = read_trace(paper_run / "traces.h5")
    assert tr.attrs["complete"] is True
    u0, mu = tr.mpc["u0"], tr.mpc["mu"]
    assert np.all(u0 >= paper_cfg.u0_lower - 1e-9) and np.all(u0 <= paper_cfg.u0_upper + 1e-9)
    assert np.all(mu >= 0) and np.allclose(mu.sum(axis=1), 1.0, atol=1e-12)
    assert set(np.unique(tr["alpha"])) == {1, 2, 3, 4}
    # s stays of order beta_bar * tau for the whole run
    assert s["max_abs_s"] <= 2 * paper_cfg.cfg.ism.beta_max * paper_cfg.cfg.simulation.step
    # the realised state satisfies the box of the active model after the initial transient
    assert s["max_state_violation"] == 0.0
    # softened samples are exactly the ones with a positive slack
    status = tr.mpc["status"]
    assert np.all((tr.mpc["slack"] > paper_cfg.cfg.mpc.slack_tol) == (status == "softened"))


def test_paper_figures_are_real_images(paper_run):
    import matplotlib.image as mpimg

    for k in range(1, 5):
        img = mpimg.imread(paper_run / f"fig{k}.png")
        assert img.shape[0] > 300 and img.shape[1] > 600
        assert img[..., :3].std() > 0.05  # not blank


def test_console_entry_points():
    res = subprocess.run([sys.executable, "-m", "mmctl", "--version"], capture_output=True,
                         text=True, check=False)
    assert res.returncode == 0 and res.stdout.startswith("mmctl ")
    res = subprocess.run([sys.executable, "-m", "mmctl", "validate", "/nonexistent.yaml"],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 2 and "Traceback" not in res.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [["mpc.cost_discretization=paper"], ["mpc.formulation=full"], ["mpc.terminal=dare"],
     ["--no-u0-bounds"]],
    ids=["paper-cost", "full", "dare", "u0-by-(11)"],
)
def test_paper_variants_regulate(tmp_path, paper_raw, overrides):
    """The literal variants of the paper's choices also regulate the four-tank example."""
    import yaml

    d = dict(paper_raw)
    sets = []
    if overrides == ["--no-u0-bounds"]:
        d = yaml.safe_load(yaml.safe_dump(paper_raw))
        del d["mpc"]["u0_bounds"]
    else:
        sets = [a for o in overrides for a in ("--set", o)]
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--no-plots", *sets])
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["final_norm_x"] < 1e-4 and s["status_counts"]["failed"] == 0
