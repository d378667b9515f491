"""Figures in the style of the paper's Fig. 1-4, drawn from a :class:`~mmctl.trace.Trace`."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mmctl.trace import Trace

FIGURES = (1, 2, 3, 4)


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


_DRAW = {1: fig1, 2: fig2, 3: fig3, 4: fig4}


def save_figures(trace: Trace, out: str | Path, figures=FIGURES, formats=("png",)) -> list[Path]:
    """Draw the requested figures and save them as ``out/fig{k}.{fmt}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for k in figures:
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


def compare_plot(traces: list[Trace], labels: list[str]) -> plt.Figure:
    """Overlay the states and inputs u0 of several runs."""
    n = traces[0]["x"].shape[1]
    m = traces[0]["u0"].shape[1]
    fig, axes = plt.subplots(n + m, 1, figsize=(8, 1.5 * (n + m) + 0.8), sharex=True)
    for tr, label in zip(traces, labels, strict=True):
        for i in range(min(n, tr["x"].shape[1])):
            axes[i].plot(tr["t"], tr["x"][:, i], lw=1.1, label=label)
        for j in range(min(m, tr["u0"].shape[1])):
            axes[n + j].step(tr["t"], tr["u0"][:, j], where="post", lw=1.1, label=label)
    for i in range(n):
        axes[i].set_ylabel(f"$x_{i + 1}$")
    for j in range(m):
        axes[n + j].set_ylabel(f"$u_{{0,{j + 1}}}$")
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
