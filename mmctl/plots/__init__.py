"""Figures from traces and sweeps: matplotlib Figures, nothing written unless saved.

* :mod:`~mmctl.plots.paper`: Fig. 1-4 in the style of the paper, Fig. 5 for the nonlinear
  plant (``fig1(trace)`` ... ``fig5(trace)``);
* :mod:`~mmctl.plots.registry`: :data:`FIGURES`, the figures of a run (name -> spec), and
  :func:`save_figures`, which saves them as a run does;
* :mod:`~mmctl.plots.overlays`: several runs overlaid (``plot --compare``, ``mmctl compare``);
* :mod:`~mmctl.plots.metrics`: a sweep's metric against a swept key;
* :mod:`~mmctl.plots.ensemble`: the bands of an ensemble;
* :mod:`~mmctl.plots.envelope` and :mod:`~mmctl.plots._common`: what they share (bounded-memory
  series, Figures without pyplot, Unicode labels, saving).

No backend is chosen (a notebook keeps its own) and neither pyplot nor mathtext is used
outside IPython; matplotlib itself is imported on the first figure."""

from mmctl.plots._common import COLUMNS, DPI, RAW_ROWS, WIDTH, save, sub
from mmctl.plots.ensemble import ensemble_plot
from mmctl.plots.envelope import Envelope
from mmctl.plots.metrics import STATUS_MARKERS, metric_plot
from mmctl.plots.overlays import compare_plot, overlay_plot, robust_linthresh
from mmctl.plots.paper import fig1, fig2, fig3, fig4, fig5
from mmctl.plots.registry import (
    FIGURES,
    FORMATS,
    FigureSpec,
    figure_choices,
    figure_files,
    figure_list,
    figure_name,
    save_figures,
)

__all__ = ["COLUMNS", "DPI", "FIGURES", "FORMATS", "RAW_ROWS", "STATUS_MARKERS", "WIDTH", "Envelope",
           "FigureSpec", "compare_plot", "ensemble_plot", "fig1", "fig2", "fig3", "fig4", "fig5",
           "figure_choices", "figure_files", "figure_list", "figure_name", "metric_plot",
           "overlay_plot", "robust_linthresh", "save", "save_figures", "sub"]
