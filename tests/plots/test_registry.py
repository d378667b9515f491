"""The figure registry (mmctl.plots.FIGURES): `run` and `mmctl plot` draw every registered figure
that applies to the trace, `plot --fig` offers them, `run --overwrite` accepts their files; a
figure added to the registry is all of that without another change. Importing mmctl.plots
loads no matplotlib, drawing uses neither pyplot nor the mathtext parser."""


from __future__ import annotations

import json
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np
import pytest
from conftest import PAPER_CONFIG, ROOT, short_config
from matplotlib.figure import Figure
from typer.testing import CliRunner

from mmctl import plots
from mmctl.cli import app
from mmctl.plots import FIGURES, FigureSpec, figure_name
from mmctl.trace import read_trace

runner = CliRunner()


NL_CONFIG = ROOT / "configs" / "four_tank_nonlinear.yaml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A run of the linear paper plant and one of the nonlinear plant, figures drawn by `run`."""
    out = {}
    for name, source in (("linear", PAPER_CONFIG), ("nonlinear", NL_CONFIG)):
        cfg = short_config(tmp_path_factory, source, name, 30.0)
        d = cfg.parent / "run"
        res = runner.invoke(app, ["run", str(cfg), "--out", str(d)])
        assert res.exit_code == 0, res.output
        out[name] = d
    return out


def _figure_files(d) -> set[str]:
    return {p.name for p in d.iterdir() if p.suffix == ".png"}


def _fig6(trace) -> Figure:
    """A figure only a test registers: the state's norm."""
    fig = Figure(figsize=(4, 3))
    ax = fig.subplots()
    ax.plot(trace["t"], np.linalg.norm(trace["x"], axis=1), lw=1.0)
    return fig


PROBE = """
import json, sys
import mmctl.plots, mmctl.runs.directory
light = not any(m == "matplotlib" or m.startswith("matplotlib.") for m in sys.modules)
from mmctl.trace import read_trace
written = mmctl.plots.save_figures(read_trace(sys.argv[1], lazy=True), sys.argv[2])
from matplotlib.mathtext import MathTextParser
print(json.dumps({"light": light, "written": len(written),
                  "pyplot": "matplotlib.pyplot" in sys.modules,
                  "mathtext_parser": MathTextParser._parser is not None}))
"""


@pytest.mark.parametrize("plant", ["linear", "nonlinear"])
def test_run_and_plot_draw_every_registered_figure_that_applies(runs, plant, tmp_path):
    d = runs[plant]
    trace = read_trace(d / "traces.h5", lazy=True)
    expected = {f"{name}.png" for name, spec in FIGURES.items() if spec.applies(trace)}
    assert expected >= {"fig1.png", "fig2.png", "fig3.png", "fig4.png"}
    assert ("fig5.png" in expected) == (plant == "nonlinear")  # fig5 needs the levels and flows
    assert _figure_files(d) == expected
    res = runner.invoke(app, ["plot", str(d), "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert _figure_files(tmp_path) == expected
    for name in expected:  # the same drawing in both ways
        assert (tmp_path / name).read_bytes() == (d / name).read_bytes(), name


def test_plot_fig_draws_the_chosen_figures_and_refuses_one_that_does_not_apply(runs, tmp_path):
    res = runner.invoke(app, ["plot", str(runs["nonlinear"]), "--fig", "5,2", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert _figure_files(tmp_path) == {"fig2.png", "fig5.png"}
    res = runner.invoke(app, ["plot", str(runs["linear"]), "--fig", "5", "--out", str(tmp_path / "l")])
    assert res.exit_code == 2
    assert "--fig" in res.output and "figures 1-4" in res.output and "nonlinear plant" in res.output
    assert "Traceback" not in res.output


def test_save_figures_takes_numbers_as_before(runs, tmp_path):
    written = plots.save_figures(read_trace(runs["linear"] / "traces.h5", lazy=True), tmp_path,
                                 [4, 2, 5], formats=("png", "svg"))
    assert [p.name for p in written] == ["fig4.png", "fig4.svg", "fig2.png", "fig2.svg"]
    assert figure_name(3) == figure_name("3") == figure_name("fig3") == "fig3"
    with pytest.raises(KeyError):
        figure_name("fig99")


def test_a_figure_added_to_the_registry_is_drawn_and_accepted_by_overwrite(tmp_path_factory,
                                                                         monkeypatch):
    cfg = short_config(tmp_path_factory, PAPER_CONFIG, "added", 30.0)
    out = cfg.parent / "run"
    monkeypatch.setitem(FIGURES, "fig6", FigureSpec("fig6", _fig6, "Fig. 6, the state's norm"))
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out)])
    assert res.exit_code == 0, res.output
    img = mpimg.imread(out / "fig6.png")
    assert img.shape[:2] == (3 * plots.DPI, 4 * plots.DPI) and img[..., :3].std() > 0.01
    # the folder holds fig6.png: still a run directory, so --overwrite replaces it
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--overwrite", "--set", "mpc.Np=3"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"
    assert (out / "fig6.png").is_file()
    res = runner.invoke(app, ["plot", str(out), "--fig", "6", "--format", "pdf"])
    assert res.exit_code == 0, res.output
    assert (out / "fig6.pdf").read_bytes().startswith(b"%PDF")
    # a figure of signals this trace does not record is neither drawn nor offered for it
    monkeypatch.setitem(FIGURES, "fig7", FigureSpec("fig7", _fig6, "Fig. 7, test", ("zz",), "no plant"))
    assert "fig7.png" not in {p.name for p in plots.save_figures(read_trace(out / "traces.h5"), out)}
    res = runner.invoke(app, ["plot", str(out), "--fig", "7"])
    assert res.exit_code == 2 and "--fig" in res.output and "no plant" in res.output


def test_plots_import_no_matplotlib_and_draw_without_pyplot_or_mathtext(runs, tmp_path):
    res = subprocess.run([sys.executable, "-c", PROBE, str(runs["nonlinear"] / "traces.h5"),
                          str(tmp_path)], capture_output=True, text=True, timeout=300, check=True)
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report == {"light": True, "written": len(FIGURES), "pyplot": False,
                      "mathtext_parser": False}
