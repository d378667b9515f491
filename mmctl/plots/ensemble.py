"""The bands of an ensemble (``mmctl plot SWEEP --ensemble``): per group the median and the
5-95 % band over the runs of ||x||, u0 and max |s_i|."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mmctl.plots._common import WIDTH, colors, layout, log_y, sub, subplots

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from mmctl.study.ensemble import Ensemble


def _same_box(a: tuple, b: tuple) -> bool:
    """Whether two (lower, upper) boxes are the same (None, NaN and values compared as such)."""
    for x, y in zip(a, b, strict=True):
        if (x is None) != (y is None):
            return False
        if x is not None and not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
            return False
    return True


def ensemble_plot(ens: Ensemble) -> Figure:
    """The bands of an ensemble (:func:`mmctl.study.ensemble.read_ensemble`): per group the median
    (line) and the 5-95 % band over the runs (filled) of ||x(t)|| (log scale), of each u0
    component (dashed: each group's own U0, one red line when they are all the same) and
    of max_i |s_i(t)| (log scale), on the common grid.

    Parameters
    ----------
    ens : Ensemble
        The bands (:func:`mmctl.api.ensemble_bands`).

    Returns
    -------
    matplotlib.figure.Figure
        The figure, a legend of the groups above the panels (nothing saved).
    """
    m = ens.m
    panels = m + 2
    fig, axes = subplots(panels, 1, figsize=(WIDTH, 1.6 * panels + 0.9), sharex=True)
    t = ens.t
    palette = colors()
    xu = f" [{ens.state_unit}]" if ens.state_unit and " " not in ens.state_unit else ""
    uu = f" [{ens.input_unit}]" if ens.input_unit and " " not in ens.input_unit else ""
    for k, g in enumerate(ens.groups):
        c = palette[k % len(palette)]
        label = f"{g.label} ({g.runs} run{'s' * (g.runs != 1)})"
        series = [(axes[0], g.norm_x, None), *((axes[1 + j], g.u0[:, :, j], "post") for j in range(m)),
                  (axes[-1], g.s, None)]
        for i, (ax, q, step) in enumerate(series):
            ax.fill_between(t, q[0], q[2], color=c, alpha=0.22, lw=0, step=step)
            ax.plot(t, q[1], color=c, lw=1.3, drawstyle="steps-post" if step else "default",
                    label=label if i == 0 else None)
    for ax, key in ((axes[0], "norm_x"), (axes[-1], "s")):
        # log scale when the positive values span more than two decades (a zero, such as
        # s(0) = 0, is left out of a log axis)
        data = np.concatenate([np.ravel(getattr(g, key)) for g in ens.groups])
        data = data[np.isfinite(data) & (data > 0)]
        if data.size and data.max() > 100 * data.min():
            log_y(ax, nonpositive="mask")
    # each group's own U0 (with the ISM off, U0 is U): one red line when every group has the
    # same box, else a line in each group's colour
    boxes = [(g.u0_lower, g.u0_upper) for g in ens.groups]
    same = all(_same_box(b, boxes[0]) for b in boxes)
    for j in range(m):
        for k, (lower, upper) in enumerate(boxes[:1] if same else boxes):
            for b in (lower, upper):
                if b is not None and j < len(b) and np.isfinite(b[j]):
                    axes[1 + j].axhline(b[j], color="r" if same else palette[k % len(palette)],
                                        ls="--", lw=0.9 if same else 1.1)
        axes[1 + j].set_ylabel(sub("u", f"0,{j + 1}") + uu)
    axes[0].set_ylabel(f"‖x‖{xu}")
    axes[-1].set_ylabel("maxᵢ |sᵢ|")
    axes[-1].set_xlabel("t [s]")
    runs = ens.runs
    for ax in axes:
        ax.grid(alpha=0.25, lw=0.5)
    # the legend above the panels (group labels can be long): its rows widen the top margin
    labels = [f"{g.label} ({g.runs} run{'s' * (g.runs != 1)})" for g in ens.groups]
    longest = max(map(len, labels), default=0)
    ncol = 3 if longest <= 28 else 2 if longest <= 45 else 1
    ncol = max(min(ncol, len(labels)), 1)
    legend_rows = -(-len(labels) // ncol)
    w, h = fig.get_size_inches()
    top = 0.45 + 0.2 * legend_rows
    fig.set_size_inches(w, h + 0.2 * legend_rows)
    layout(fig, top=top)
    h = fig.get_size_inches()[1]
    box = "dashed red: U₀" if same else "dashed: each group's U₀"
    fig.suptitle(f"Ensemble of {runs} run{'s' * (runs != 1)}: median (line) and 5-95 % band over "
                 f"the runs ({box})", y=1 - 0.08 / h, va="top", fontsize="large")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="upper center", ncol=ncol,
               fontsize="small", frameon=False, bbox_to_anchor=(0.5, 1 - 0.36 / h))
    return fig

