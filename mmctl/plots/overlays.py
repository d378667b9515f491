"""Several runs overlaid: one signal per figure (``mmctl compare``'s compare_<signal>.png) or
the states and inputs together (``mmctl plot --compare``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from mmctl.plots._common import log_y, sub, subplots, symlog_label, y_scale

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from mmctl.trace import Trace


_SIGNAL_LABELS = {
    "x": ("x", "", "state x (deviation)"),
    "u0": ("u", "0,", "MPC input u₀"),
    "u": ("u", "", "total input u = u₀ + u₁ (MPC plus ISM term; recorded steps)"),
    "s": ("s", "", "sliding variable s"),
    "h": ("h", "", "levels h [m]"),
    "q": ("q", "", "pump flows q"),
}


def _overlay_axes(axes: Sequence[Axes], traces: list[Trace], labels: list[str], key: str) -> None:
    """Draw signal ``key`` of every trace, one component per axis."""
    sym, prefix, _ = _SIGNAL_LABELS[key]
    peaks: list[list[float]] = [[] for _ in axes]
    for tr, label in zip(traces, labels, strict=True):
        if key not in tr.data:
            continue
        y = tr[key]
        for i in range(min(len(axes), y.shape[1])):
            if key == "u0":
                axes[i].step(tr["t"], y[:, i], where="post", lw=1.1, label=label)
            else:
                axes[i].plot(tr["t"], y[:, i], lw=0.6 if key in ("u", "s") else 1.1, label=label)
            finite = np.abs(y[:, i][np.isfinite(y[:, i])])
            peaks[i].append(float(finite.max()) if finite.size else float("nan"))
    for i, ax in enumerate(axes):
        # component i of the total input u = u0 + u1 (u1: the ISM term, not a component)
        ax.set_ylabel(sub("u", f"0,{i + 1}") + " + " + sub("u", f"1,{i + 1}") if key == "u"
                      else sub(sym, f"{prefix}{i + 1}"))
        _robust_y(ax, peaks[i])


def robust_linthresh(peaks: list[float], ratio: float = 100.0) -> float | None:
    """The linear range of a symlog axis for runs whose peaks |y| are ``peaks``, or None when
    a linear axis shows them all: the peaks sorted, the largest gap between two consecutive
    ones above ``ratio`` (a diverging run beside bounded ones) gives the peak below it.

    Parameters
    ----------
    peaks : list of float
        The largest |y| of each run (NaN, zero and negative values are left out).
    ratio : float
        The gap between two consecutive sorted peaks that calls for a symlog axis.

    Returns
    -------
    float or None
        The symlog axis's linear range, or None for a linear axis.
    """
    p = np.sort([v for v in peaks if np.isfinite(v) and v > 0])
    if len(p) < 2:
        return None
    gaps = p[1:] / p[:-1]
    k = int(np.argmax(gaps))
    return float(p[k]) if gaps[k] > ratio else None


def _robust_y(ax: Axes, peaks: list[float]) -> None:
    """A symlog y axis, linear within the bounded runs' range, when one run's peak is more
    than 100 times the others' (:func:`robust_linthresh`): a diverging run would otherwise
    flatten the rest to a line at 0."""
    lin = robust_linthresh(peaks)
    if lin is None:
        return
    y_scale(ax, "symlog", symlog_label, linthresh=lin, linscale=1.0)
    ax.text(0.995, 0.03, f"symlog: linear within ±{lin:.3g}", transform=ax.transAxes,
            ha="right", va="bottom", fontsize="x-small", color="0.35",
            bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 1.0})


def _legend_columns(labels: list[str]) -> int:
    """Up to three columns for short labels, one for long ones (they would overflow)."""
    return min(len(labels), 3) if max(map(len, labels)) <= 20 else 1


def overlay_plot(traces: list[Trace], labels: list[str], key: str) -> Figure:
    """One signal of several runs overlaid: x, u0, u, s, h, q (a panel per component) or J.

    Parameters
    ----------
    traces : list of Trace
        The runs' traces.
    labels : list of str
        A legend label per trace.
    key : str
        ``x``, ``u0``, ``u``, ``s``, ``h``, ``q`` (a trace without it is left out) or ``J``.
        A component's axis is symlog when one run's peak dwarfs the others'
        (:func:`robust_linthresh`).

    Returns
    -------
    matplotlib.figure.Figure
        The figure (nothing saved).
    """
    if key == "J":
        fig, ax = subplots(figsize=(8, 3.6))
        positive = True
        for tr, label in zip(traces, labels, strict=True):
            J = tr.mpc["J"]
            positive &= bool(np.all(J > 0))
            ax.step(tr.mpc["t"], J, where="post", lw=1.1, label=label)
        if positive:
            log_y(ax)
        ax.set_ylabel("J")
        ax.set_xlabel("t [s]")
        ax.set_title("cost J(t_k) of the applied plan")
        ax.legend(fontsize="small", ncol=_legend_columns(labels))
        fig.tight_layout()
        return fig
    k = max(tr[key].shape[1] for tr in traces if key in tr.data)
    fig, axes = subplots(k, 1, figsize=(8, 1.5 * k + 1.0), sharex=True, squeeze=False)
    axes = axes[:, 0]
    _overlay_axes(axes, traces, labels, key)
    if key == "h":
        for tr in traces[:1]:
            ref = tr.plant_attrs.get("h_ref")
            if ref is not None:
                for i, ax in enumerate(axes):
                    ax.axhline(float(np.asarray(ref)[i]), color="0.5", ls=":", lw=0.9)
    axes[0].legend(fontsize="small", ncol=_legend_columns(labels))
    axes[0].set_title(_SIGNAL_LABELS[key][2])
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def compare_plot(traces: list[Trace], labels: list[str]) -> Figure:
    """Overlay the states and inputs u0 of several runs (``mmctl plot --compare``).

    Parameters
    ----------
    traces : list of Trace
        The runs' traces (the first gives the dimensions).
    labels : list of str
        A legend label per trace.

    Returns
    -------
    matplotlib.figure.Figure
        The figure: a panel per state, then a panel per input (nothing saved).
    """
    n = traces[0]["x"].shape[1]
    m = traces[0]["u0"].shape[1]
    fig, axes = subplots(n + m, 1, figsize=(8, 1.5 * (n + m) + 0.8), sharex=True)
    _overlay_axes(axes[:n], traces, labels, "x")
    _overlay_axes(axes[n:], traces, labels, "u0")
    axes[0].legend(fontsize="small", ncol=min(len(labels), 4))
    axes[0].set_title("comparison of runs")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig

