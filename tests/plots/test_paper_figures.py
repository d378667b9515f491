"""The paper's figures and the overlays hide no data: Fig. 1's zoom, Fig. 2's axis labels, a
symlog axis when one run diverges, the total input labelled u0 + u1."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TINY

import mmctl


@pytest.fixture(scope="module")
def paper_trace():
    """45 s of the paper run (the disturbance of the config, the paper's sliding variable),
    in memory."""
    from conftest import PAPER_CONFIG, short_paper

    from mmctl.config import read_yaml

    return mmctl.simulate(short_paper(read_yaml(PAPER_CONFIG))).trace


def _drawn(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    return fig.canvas.get_renderer()


def _diverging_pair():
    import copy

    bad = copy.deepcopy(TINY)
    bad["plant"]["A"] = [[[5.0, 0.5, 0.0], [0.0, -2.0, 0.3], [0.1, 0.0, -1.5]]] * 2
    bad["mpc"]["u_bounds"] = {"lower": -0.01, "upper": 0.01}
    bad["mpc"]["x_bounds"] = {"lower": -100, "upper": 100}
    bad["ism"]["enabled"] = False
    return mmctl.simulate(TINY).trace, mmctl.simulate(bad).trace


def test_fig1_zoom_hides_no_data(paper_trace):
    from mmctl.plots import fig1

    fig = fig1(paper_trace)
    _drawn(fig)
    phi, zoom = fig.axes[-2], fig.axes[-1]
    assert phi.get_ylabel() == zoom.get_ylabel() == "φₘ"
    assert zoom.get_xlim()[1] <= 2.5 and phi.get_xlim()[1] >= 40  # the zoom: the first 2 s
    # the zoom's axes (title included) lie below the phi panel's tick labels and x label
    top = zoom.get_tightbbox().y1
    assert top < phi.get_tightbbox().y0 - 1, (top, phi.get_tightbbox())
    for ax in fig.axes[:-1]:
        assert not ax.child_axes  # no inset over any panel
    assert all(ax.get_tightbbox().y0 >= 0 for ax in fig.axes)


def test_fig2_axis_labels_are_not_clipped(paper_trace):
    from mmctl.plots import fig2

    fig = fig2(paper_trace)
    renderer = _drawn(fig)
    ax = fig.axes[-1]
    assert float(np.abs(paper_trace["s"]).max()) < 1e-2  # small s: what clipped its label
    assert ax.yaxis.label.get_window_extent(renderer).x0 >= 0
    for a in fig.axes:
        assert a.get_tightbbox(renderer).x0 >= 0, a.get_ylabel()
    # the offset (1e-4) carries the scale: short tick labels
    assert max(len(t.get_text()) for t in ax.get_yticklabels()) <= 5


def test_overlays_use_symlog_when_one_run_diverges():
    from mmctl.plots import compare_plot, overlay_plot, robust_linthresh

    good, bad = _diverging_pair()
    assert float(np.abs(bad["x"][:, 0]).max()) > 1000 * float(np.abs(good["x"][:, 0]).max())
    fig = overlay_plot([good, bad], ["tiny", "unstable"], "x")
    assert fig.axes[0].get_yscale() == "symlog"
    lin = fig.axes[0].yaxis.get_transform().linthresh
    assert lin == pytest.approx(float(np.abs(good["x"][:, 0]).max()))  # the bounded run: linear
    assert compare_plot([good, bad], ["tiny", "unstable"]).axes[0].get_yscale() == "symlog"
    # bounded runs only: linear, as before
    assert overlay_plot([good, good], ["a", "b"], "x").axes[0].get_yscale() == "linear"
    assert robust_linthresh([1.0, 2.0, 50.0]) is None
    assert robust_linthresh([1.0, 2.0, 1e4, 2e4]) == 2.0
    assert robust_linthresh([float("nan"), 0.0, 3.0]) is None


def test_total_input_is_labelled_u0_plus_u1():
    from mmctl.plots import overlay_plot

    good, _ = _diverging_pair()
    fig = overlay_plot([good], ["tiny"], "u")
    assert fig.axes[0].get_ylabel() == "u₀,₁ + u₁,₁"
    assert "u = u₀ + u₁" in fig.axes[0].get_title()
