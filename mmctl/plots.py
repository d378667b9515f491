"""Figures in the style of the paper's Fig. 1-4, drawn from a :class:`~mmctl.trace.Trace`.

Every figure function returns a matplotlib Figure and writes nothing. The module does not
choose a backend (a notebook keeps its own); the CLI and sweep workers use Agg."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from mmctl.trace import Trace

FIGURES = (1, 2, 3, 4, 5)  # 5: levels and flows, only for the nonlinear plant


def _bounds_over_time(trace: Trace, key: str) -> np.ndarray | None:
    b = trace.attrs.get(key)
    if b is None:
        return None
    b = np.asarray(b, dtype=float)
    alpha = trace["alpha"].astype(int) - 1
    return b[alpha]


def _disturbance_exprs(trace: Trace) -> list[str]:
    import yaml

    try:
        cfg = yaml.safe_load(trace.attrs.get("config", "")) or {}
        return list((cfg.get("disturbance") or {}).get("expr") or [])
    except yaml.YAMLError:
        return []


def fig1(trace: Trace) -> plt.Figure:
    """State x(t) with the active model's state box (dashed red) and the disturbance phi(t)."""
    t, x, phi = trace["t"], trace["x"], trace["phi"]
    n = x.shape[1]
    lo, hi = _bounds_over_time(trace, "x_lower"), _bounds_over_time(trace, "x_upper")
    panels = n if n <= 6 else 1
    fig, axes = plt.subplots(panels + 1, 1, figsize=(8, 1.6 * (panels + 1) + 0.6), sharex=True)
    for i in range(n):
        ax = axes[i if panels > 1 else 0]
        ax.plot(t, x[:, i], lw=1.2, label=f"$x_{i + 1}$")
        if panels > 1 and lo is not None:
            for b in (lo[:, i], hi[:, i]):
                if np.all(np.isfinite(b)):
                    ax.plot(t, b, "r--", lw=0.9)
        if panels > 1:
            ax.set_ylabel(f"$x_{i + 1}$")
    if panels == 1:
        axes[0].legend(ncol=4, fontsize="small")
    axes[0].set_title("Fig. 1: state (dashed red: constraints of the active model)")
    ax = axes[-1]
    for j in range(phi.shape[1]):
        ax.plot(t, phi[:, j], lw=0.6, label=rf"$\phi_{{m,{j + 1}}}$")
    ax.set_ylabel(r"$\phi_m$")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper left", fontsize="small")
    exprs = _disturbance_exprs(trace)
    if exprs and t.size and t[-1] - t[0] > 40.0:
        # the recorded phi is sampled every record_every fine steps and aliases a fast
        # disturbance; the zoom evaluates the configured expressions on a fine grid instead
        from mmctl.core.disturbance import Disturbance

        tf = np.linspace(t[0], t[0] + 2.0, 2001)
        phf = Disturbance(exprs, phi.shape[1])(tf)
        ins = ax.inset_axes([0.68, 0.2, 0.3, 0.72])
        for j in range(phf.shape[1]):
            ins.plot(tf, phf[:, j], lw=0.8)
        ins.text(0.02, 0.98, "first 2 s (from the config)", transform=ins.transAxes,
                 fontsize="xx-small", va="top")
        ins.tick_params(labelsize="xx-small")
    fig.tight_layout()
    return fig


def fig2(trace: Trace) -> plt.Figure:
    """MPC input u0(t) with its box U0 (dashed red) and the sliding variable s(t)."""
    t, u0, s = trace["t"], trace["u0"], trace["s"]
    m = u0.shape[1]
    lo = np.asarray(trace.mpc_attrs.get("u0_lower", np.full(m, np.nan)), dtype=float)
    hi = np.asarray(trace.mpc_attrs.get("u0_upper", np.full(m, np.nan)), dtype=float)
    fig, axes = plt.subplots(m + 1, 1, figsize=(8, 1.8 * (m + 1) + 0.6), sharex=True)
    for j in range(m):
        ax = axes[j]
        ax.step(t, u0[:, j], where="post", lw=1.2)
        for b in (lo[j], hi[j]):
            if np.isfinite(b):
                ax.axhline(b, color="r", ls="--", lw=0.9)
        ax.set_ylabel(f"$u_{{0,{j + 1}}}$")
    axes[0].set_title("Fig. 2: MPC input (dashed red: $U_0$) and sliding variable")
    ax = axes[-1]
    for j in range(s.shape[1]):
        ax.plot(t, s[:, j], lw=0.6, label=f"$s_{j + 1}$")
    ax.set_ylabel("s")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    return fig


def fig3(trace: Trace) -> plt.Figure:
    """Cost J(t_k) of the applied plan (mu°-weighted) and each model's cost."""
    tk, J, Jm = trace.mpc["t"], trace.mpc["J"], trace.mpc["J_models"]
    fig, ax = plt.subplots(figsize=(8, 3.4))
    for a in range(Jm.shape[1]):
        ax.step(tk, Jm[:, a], where="post", lw=0.8, alpha=0.6, label=f"$J_{a + 1}$")
    ax.step(tk, J, where="post", color="k", lw=1.6, label=r"$J(\mu^o)$")
    if np.all(J > 0):
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("J")
    ax.set_title("Fig. 3: min-max cost")
    ax.legend(fontsize="small", ncol=3)
    fig.tight_layout()
    return fig


def fig4(trace: Trace) -> plt.Figure:
    """Optimal weights mu°(t_k) and the active model alpha(t)."""
    tk, mu = trace.mpc["t"], trace.mpc["mu"]
    t, alpha = trace["t"], trace["alpha"]
    N = mu.shape[1]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 4.6), sharex=True)
    for a in range(N):
        ax1.step(tk, mu[:, a], where="post", lw=1.2, label=rf"$\mu_{a + 1}$")
    ax1.set_ylim(-0.05, 1.05)
    ax1.set_ylabel(r"$\mu^o$")
    ax1.legend(fontsize="small", ncol=min(N, 8))
    ax1.set_title(r"Fig. 4: optimal parameter $\mu$ and active model $\alpha$")
    ax2.step(t, alpha, where="post", color="k", lw=1.2)
    ax2.set_yticks(range(1, N + 1))
    ax2.set_ylim(0.5, N + 0.5)
    ax2.set_ylabel(r"$\alpha$")
    ax2.set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def fig5(trace: Trace) -> plt.Figure:
    """Nonlinear plant: levels h(t) (dotted: reference levels) and saturated pump flows q(t)
    (dashed red: the pump limits), in physical units."""
    t, h, q = trace["t"], trace["h"], trace["q"]
    unit = trace.plant_attrs.get("flow_unit", "")
    href = trace.plant_attrs.get("h_ref")
    qmax = trace.plant_attrs.get("q_max")
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5.2), sharex=True)
    for i in range(h.shape[1]):
        (line,) = ax1.plot(t, h[:, i], lw=1.2, label=f"$h_{i + 1}$")
        if href is not None:
            ax1.axhline(float(np.asarray(href)[i]), color=line.get_color(), ls=":", lw=0.9)
    ax1.set_ylabel("level [m]")
    ax1.legend(fontsize="small", ncol=4)
    ax1.set_title("Fig. 5: nonlinear plant, levels (dotted: reference) and pump flows")
    for j in range(q.shape[1]):
        ax2.plot(t, q[:, j], lw=0.6, label=f"$q_{'ab'[j] if q.shape[1] == 2 else j + 1}$")
    if qmax is not None:
        for b in np.asarray(qmax, dtype=float):
            ax2.axhline(b, color="r", ls="--", lw=0.9)
    ax2.axhline(0.0, color="r", ls="--", lw=0.9)
    ax2.set_ylabel(f"flow [{unit}]")
    ax2.set_xlabel("t [s]")
    ax2.legend(fontsize="small", ncol=2)
    fig.tight_layout()
    return fig


_DRAW = {1: fig1, 2: fig2, 3: fig3, 4: fig4, 5: fig5}


def save_figures(trace: Trace, out: str | Path, figures=FIGURES, formats=("png",)) -> list[Path]:
    """Draw the requested figures and save them as ``out/fig{k}.{fmt}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for k in figures:
        if k == 5 and not trace.nonlinear:
            continue
        fig = _DRAW[k](trace)
        for fmt in formats:
            p = out / f"fig{k}.{fmt}"
            fig.savefig(p, dpi=130)
            written.append(p)
        plt.close(fig)
    return written


def metric_plot(rows: list[dict], x: str, metric: str, hue: str | None = None) -> plt.Figure:
    """A metric of summary.csv against a swept key, one line per value of ``hue``."""

    def num(v: str) -> float:
        try:
            return float(v)
        except ValueError:
            return float("nan")

    ok = [r for r in rows if r.get("status") == "ok"]
    groups: dict[str, list[dict]] = {}
    for r in ok:
        groups.setdefault(r.get(hue, "") if hue else "", []).append(r)
    fig, ax = plt.subplots(figsize=(7, 4))
    numeric_x = all(np.isfinite(num(r[x])) for r in ok)
    cats = sorted({r[x] for r in ok}, key=lambda v: (num(v), v)) if not numeric_x else None
    for label, rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: (num(r[x]), r[x]))
        xs = [num(r[x]) for r in rs] if numeric_x else [cats.index(r[x]) for r in rs]
        ax.plot(xs, [num(r[metric]) for r in rs], "o-", label=f"{hue} = {label}" if hue else None)
    if cats is not None:
        ax.set_xticks(range(len(cats)), cats)
    ys = [num(r[metric]) for r in ok]
    if ys and all(y > 0 for y in ys) and max(ys) / min(ys) > 100:
        ax.set_yscale("log")
    ax.set_xlabel(x)
    ax.set_ylabel(metric)
    failed = len(rows) - len(ok)
    ax.set_title(f"{metric} against {x}" + (f" ({failed} runs not ok, not shown)" if failed else ""))
    if hue:
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


_SIGNAL_LABELS = {
    "x": ("x_{{{i}}}", "state x (deviation)"),
    "u0": ("u_{{0,{i}}}", "MPC input u0"),
    "u": ("u_{{{i}}}", "total input u = u0 + u1 (recorded steps)"),
    "s": ("s_{{{i}}}", "sliding variable s"),
    "h": ("h_{{{i}}}", "levels h [m]"),
    "q": ("q_{{{i}}}", "pump flows q"),
}


def _overlay_axes(axes, traces: list[Trace], labels: list[str], key: str) -> None:
    """Draw signal ``key`` of every trace, one component per axis."""
    sym, _ = _SIGNAL_LABELS[key]
    for tr, label in zip(traces, labels, strict=True):
        if key not in tr.data:
            continue
        y = tr[key]
        for i in range(min(len(axes), y.shape[1])):
            if key == "u0":
                axes[i].step(tr["t"], y[:, i], where="post", lw=1.1, label=label)
            else:
                axes[i].plot(tr["t"], y[:, i], lw=0.6 if key in ("u", "s") else 1.1, label=label)
    for i, ax in enumerate(axes):
        ax.set_ylabel(f"${sym.format(i=i + 1)}$")


def _legend_columns(labels: list[str]) -> int:
    """Up to three columns for short labels, one for long ones (they would overflow)."""
    return min(len(labels), 3) if max(map(len, labels)) <= 20 else 1


def overlay_plot(traces: list[Trace], labels: list[str], key: str) -> plt.Figure:
    """One signal of several runs overlaid: x, u0, u, s, h, q (a panel per component) or J."""
    if key == "J":
        fig, ax = plt.subplots(figsize=(8, 3.6))
        positive = True
        for tr, label in zip(traces, labels, strict=True):
            J = tr.mpc["J"]
            positive &= bool(np.all(J > 0))
            ax.step(tr.mpc["t"], J, where="post", lw=1.1, label=label)
        if positive:
            ax.set_yscale("log")
        ax.set_ylabel("J")
        ax.set_xlabel("t [s]")
        ax.set_title("cost J(t_k) of the applied plan")
        ax.legend(fontsize="small", ncol=_legend_columns(labels))
        fig.tight_layout()
        return fig
    k = max(tr[key].shape[1] for tr in traces if key in tr.data)
    fig, axes = plt.subplots(k, 1, figsize=(8, 1.5 * k + 1.0), sharex=True, squeeze=False)
    axes = axes[:, 0]
    _overlay_axes(axes, traces, labels, key)
    if key == "h":
        for tr in traces[:1]:
            ref = tr.plant_attrs.get("h_ref")
            if ref is not None:
                for i, ax in enumerate(axes):
                    ax.axhline(float(np.asarray(ref)[i]), color="0.5", ls=":", lw=0.9)
    axes[0].legend(fontsize="small", ncol=_legend_columns(labels))
    axes[0].set_title(_SIGNAL_LABELS[key][1])
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def compare_plot(traces: list[Trace], labels: list[str]) -> plt.Figure:
    """Overlay the states and inputs u0 of several runs."""
    n = traces[0]["x"].shape[1]
    m = traces[0]["u0"].shape[1]
    fig, axes = plt.subplots(n + m, 1, figsize=(8, 1.5 * (n + m) + 0.8), sharex=True)
    _overlay_axes(axes[:n], traces, labels, "x")
    _overlay_axes(axes[n:], traces, labels, "u0")
    axes[0].legend(fontsize="small", ncol=min(len(labels), 4))
    axes[0].set_title("comparison of runs")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def save(fig: plt.Figure, path: Path, formats=("png",)) -> list[Path]:
    out = []
    for fmt in formats:
        p = Path(path)
        p = p.with_name(f"{p.name}.{fmt}")
        fig.savefig(p, dpi=130)
        out.append(p)
    plt.close(fig)
    return out
