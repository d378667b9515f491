"""Figures in the style of the paper's Fig. 1-4 (and Fig. 5, levels and flows of the nonlinear
plant), drawn from a :class:`~mmctl.trace.Trace`.

Every function returns a matplotlib Figure and writes nothing; it chooses no backend (a
notebook keeps its own). A trace of any length is drawn in bounded memory
(:mod:`mmctl.plots.envelope`). The registry of these figures is :mod:`mmctl.plots.registry`."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import yaml

from mmctl.core.disturbance import Disturbance, parse_expression
from mmctl.errors import ExpressionError
from mmctl.plots._common import WIDTH, component_label, layout, log_y, sub, subplots
from mmctl.plots.envelope import plot_series, rows_series, trace_series

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from mmctl.trace import Trace

def _bounds(trace: Trace, key: str) -> np.ndarray | None:
    b = trace.attrs.get(key)
    return None if b is None else np.asarray(b, dtype=float)


def _disturbance_exprs(trace: Trace) -> list[str]:
    """The configured phi(t) expressions, for the zoom of fig1; none when phi is not a function
    of t alone (it uses the state, or noise is added: only the recorded phi says what ran)."""
    try:
        cfg = yaml.safe_load(trace.attrs.get("config", "")) or {}
        dist = cfg.get("disturbance") or {}
        exprs = list(dist.get("expr") or [])
        if dist.get("noise") or any(parse_expression(e, trace.shape("x")[1]).uses_state
                                    for e in exprs):
            return []
        return exprs
    except (yaml.YAMLError, ExpressionError, AttributeError, IndexError):
        return []


def _alpha_rows(block: dict) -> np.ndarray:
    return block["alpha"].astype(int) - 1


def fig1(trace: Trace) -> Figure:
    """The paper's Fig. 1: state x(t) with the active model's state box (dashed red) and the
    disturbance phi(t) (zoomed on the first 2 s, from the configured expressions, when it is
    a function of t alone and the run is longer than 40 s).

    Parameters
    ----------
    trace : Trace
        A run's trace (lazy or in memory): its ``x``, ``phi`` and ``alpha``, and the state
        boxes of its attributes.

    Returns
    -------
    matplotlib.figure.Figure
        A panel per state component (one panel for more than 6), then phi (nothing saved).
    """
    n = trace.shape("x")[1]
    lo, hi = _bounds(trace, "x_lower"), _bounds(trace, "x_upper")
    panels = n if n <= 6 else 1
    signals = {"x": lambda b: b["x"], "phi": lambda b: b["phi"]}
    if panels > 1 and lo is not None and hi is not None:
        signals["lo"] = lambda b: lo[_alpha_rows(b)]
        signals["hi"] = lambda b: hi[_alpha_rows(b)]
    _, ser = trace_series(trace, signals, ("x", "phi", "alpha"))
    fig, axes = subplots(panels + 1, 1, figsize=(WIDTH, 1.6 * (panels + 1) + 0.6), sharex=True)
    for i in range(n):
        ax = axes[i if panels > 1 else 0]
        plot_series(ax, ser["x"], i, lw=1.2, label=component_label(trace.attrs, "state", i, "x"))
        if "lo" in ser:
            for name in ("lo", "hi"):
                tb, b, _ = ser[name]  # piecewise constant: the line through min/max pairs
                if np.all(np.isfinite(b[:, i])):
                    ax.plot(tb, b[:, i], "r--", lw=0.9)
        if panels > 1:
            ax.set_ylabel(component_label(trace.attrs, "state", i, "x"))
    if panels == 1:
        axes[0].legend(ncol=4, fontsize="small")
    axes[0].set_title("Fig. 1: state (dashed red: constraints of the active model)", y=1.0)
    ax = axes[-1]
    phi = ser["phi"][1]
    for j in range(phi.shape[1]):
        plot_series(ax, ser["phi"], j, lw=0.6, label=sub("φ", f"m,{j + 1}"))
    ax.set_ylabel(sub("φ", "m"))
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper left", fontsize="small")
    exprs = _disturbance_exprs(trace)
    span = trace.time_span()
    if exprs and span and span[1] - span[0] > 40.0:
        # the recorded phi is sampled every record_every fine steps and aliases a fast
        # disturbance; the zoom evaluates the configured expressions on a fine grid instead
        # (in axes of its own below the panels: an inset would hide part of the record)
        tf = np.linspace(span[0], span[0] + 2.0, 2001)
        phf = Disturbance(exprs, phi.shape[1])(tf)
        w, h = fig.get_size_inches()
        zoom, room = 1.1, 0.95  # inches: the zoom's axes, the room above them (the phi
        # panel's tick labels and x label, the zoom's title)
        fig.set_size_inches(w, h + zoom + room)
        layout(fig, bottom=0.5 + zoom + room)
        H = h + zoom + room
        ins = fig.add_axes((0.9 / w, 0.5 / H, 1 - 1.1 / w, zoom / H))
        for j in range(phf.shape[1]):
            ins.plot(tf, phf[:, j], lw=0.8)
        ins.set_title("φₘ over the first 2 s, from the config (the record above is sampled every "
                      "record_every fine steps)", fontsize="small", y=1.0)
        ins.set_ylabel(sub("φ", "m"))
        ins.set_xlabel("t [s]")
        return fig
    layout(fig)
    return fig


def fig2(trace: Trace) -> Figure:
    """The paper's Fig. 2: MPC input u0(t) with its box U0 (dashed red) and the sliding variable s(t).

    Parameters
    ----------
    trace : Trace
        A run's trace (lazy or in memory): its ``u0`` and ``s``, and the box U0 of its ``mpc``
        attributes.

    Returns
    -------
    matplotlib.figure.Figure
        A panel per input component, then s (nothing saved).
    """
    m = trace.shape("u0")[1]
    lo = np.asarray(trace.mpc_attrs.get("u0_lower", np.full(m, np.nan)), dtype=float)
    hi = np.asarray(trace.mpc_attrs.get("u0_upper", np.full(m, np.nan)), dtype=float)
    _, ser = trace_series(trace, {"u0": lambda b: b["u0"], "s": lambda b: b["s"]}, ("u0", "s"))
    fig, axes = subplots(m + 1, 1, figsize=(WIDTH, 1.8 * (m + 1) + 0.6), sharex=True)
    for j in range(m):
        ax = axes[j]
        plot_series(ax, ser["u0"], j, step=True, lw=1.2)
        for b in (lo[j], hi[j]):
            if np.isfinite(b):
                ax.axhline(b, color="r", ls="--", lw=0.9)
        ax.set_ylabel(sub("u", f"0,{j + 1}") if "input_names" not in trace.attrs else
                      "u₀ " + component_label(trace.attrs, "input", j, "u"))
    axes[0].set_title("Fig. 2: MPC input (dashed red: U₀) and sliding variable", y=1.0)
    ax = axes[-1]
    for j in range(ser["s"][1].shape[1]):
        plot_series(ax, ser["s"], j, lw=0.6, label=sub("s", j + 1))
    # s is of the order of the fine step: ticks as mantissas and a 1e-k offset above the axis
    # (labels such as -0.00025 do not fit the left margin and clip the axis label)
    ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4))
    ax.set_ylabel("s")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize="small")
    layout(fig)
    return fig


def fig3(trace: Trace) -> Figure:
    """The paper's Fig. 3: cost J(t_k) of the applied plan (mu°-weighted) and each model's cost.

    Parameters
    ----------
    trace : Trace
        A run's trace (lazy or in memory): its ``mpc/J`` and ``mpc/J_models`` (a row per
        sample).

    Returns
    -------
    matplotlib.figure.Figure
        One panel, log scale when every J is positive (nothing saved).
    """
    tk, J, Jm = trace.mpc["t"], trace.mpc["J"], trace.mpc["J_models"]
    fig, ax = subplots(figsize=(WIDTH, 3.4))
    series = rows_series(tk, Jm)
    for a in range(series[1].shape[1]):
        plot_series(ax, series, a, step=True, lw=0.8, alpha=0.6, label=sub("J", a + 1))
    plot_series(ax, rows_series(tk, J), 0, step=True, color="k", lw=1.6, label="J(μ°)")
    if np.all(J > 0):
        log_y(ax)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("J")
    ax.set_title("Fig. 3: min-max cost", y=1.0)
    ax.legend(fontsize="small", ncol=3)
    layout(fig)
    return fig


def fig4(trace: Trace) -> Figure:
    """The paper's Fig. 4: optimal weights mu°(t_k) and the active model alpha(t).

    Parameters
    ----------
    trace : Trace
        A run's trace (lazy or in memory): its ``mpc/mu`` and ``alpha``.

    Returns
    -------
    matplotlib.figure.Figure
        μ° above, α below (nothing saved).
    """
    tk, mu = trace.mpc["t"], trace.mpc["mu"]
    N = mu.shape[1]
    fig, (ax1, ax2) = subplots(2, 1, figsize=(WIDTH, 4.6), sharex=True)
    series = rows_series(tk, mu)
    for a in range(N):
        plot_series(ax1, series, a, step=True, lw=1.2, label=sub("μ", a + 1))
    ax1.set_ylim(-0.05, 1.05)
    ax1.set_ylabel("μ°")
    ax1.legend(fontsize="small", ncol=min(N, 8))
    ax1.set_title("Fig. 4: optimal parameter μ and active model α", y=1.0)
    _, ser = trace_series(trace, {"alpha": lambda b: b["alpha"]}, ("alpha",))
    plot_series(ax2, ser["alpha"], 0, step=True, color="k", lw=1.2)
    ax2.set_yticks(range(1, N + 1))
    ax2.set_ylim(0.5, N + 0.5)
    ax2.set_ylabel("α")
    ax2.set_xlabel("t [s]")
    layout(fig)
    return fig


def fig5(trace: Trace) -> Figure:
    """Nonlinear plant: levels h(t) (dotted: reference levels) and saturated pump flows q(t)
    (dashed red: the pump limits), in physical units.

    Parameters
    ----------
    trace : Trace
        A trace of the nonlinear plant (it records ``h`` and ``q``).

    Returns
    -------
    matplotlib.figure.Figure
        The figure (nothing saved).
    """
    unit = trace.plant_attrs.get("flow_unit", "")
    href = trace.plant_attrs.get("h_ref")
    qmax = trace.plant_attrs.get("q_max")
    _, ser = trace_series(trace, {"h": lambda b: b["h"], "q": lambda b: b["q"]}, ("h", "q"))
    fig, (ax1, ax2) = subplots(2, 1, figsize=(WIDTH, 5.2), sharex=True)
    for i in range(ser["h"][1].shape[1]):
        (ln,) = plot_series(ax1, ser["h"], i, lw=1.2, label=sub("h", i + 1))
        if href is not None:
            ax1.axhline(float(np.asarray(href)[i]), color=ln.get_color(), ls=":", lw=0.9)
    ax1.set_ylabel("level [m]")
    ax1.legend(fontsize="small", ncol=4)
    ax1.set_title("Fig. 5: nonlinear plant, levels (dotted: reference) and pump flows", y=1.0)
    nq = ser["q"][1].shape[1]
    for j in range(nq):
        plot_series(ax2, ser["q"], j, lw=0.6, label=sub("q", 'ab'[j] if nq == 2 else j + 1))
    if qmax is not None:
        for b in np.asarray(qmax, dtype=float):
            ax2.axhline(b, color="r", ls="--", lw=0.9)
    ax2.axhline(0.0, color="r", ls="--", lw=0.9)
    ax2.set_ylabel(f"flow [{unit}]")
    ax2.set_xlabel("t [s]")
    ax2.legend(fontsize="small", ncol=2)
    layout(fig)
    return fig

