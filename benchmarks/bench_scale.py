"""Time per sample against the number of models N, the state dimension n and the horizon Np,
for the reduced ((n-m)N+m states) and the full (nN) formulation.

    python benchmarks/bench_scale.py [--steps 10] [--plot docs/img/scale.png]

Random stable multi-models (m = 2), state boxes that are active at the start, the controller
designed once per size, then `MinMaxMPC.step` timed on --steps states along a decaying
trajectory (median). Also timed: the offline design, and the paper's Riccati recursion (28) for
V(mu) on the stacked system, where the dimension of the extended state shows directly.
Growth exponents are least-squares slopes of log(time) against log(size).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def measure(n, N, Np, form, steps, seed=0):
    from mmctl.core.battery import random_multimodel
    from mmctl.core.controller import MinMaxMPC, MPCSettings, design
    from mmctl.core.minmax import project_simplex
    from mmctl.core.models import MultiModel
    from mmctl.core.riccati import riccati_recursion

    rng = np.random.default_rng(seed)
    m = 2
    A, B = random_multimodel(rng, n, m, N)
    st = MPCSettings(Np=Np, Ts=0.2, Q=np.stack([np.eye(n)] * N), R=np.stack([0.1 * np.eye(m)] * N),
                     x_lower=np.full((N, n), -0.8), x_upper=np.full((N, n), 0.8),
                     u0_lower=np.full(m, -2.0), u0_upper=np.full(m, 2.0), formulation=form)
    t0 = time.perf_counter()
    d = design(MultiModel(A, B), st)
    ctrl = MinMaxMPC(d)
    t_design = time.perf_counter() - t0
    x = np.ones(n)
    times = []
    for k in range(steps):
        s = ctrl.step(x * 0.8**k)
        times.append(s.solve_time)
    ext = d.ext
    Ad, Bd = d.Ad_ext, d.Bd_ext
    mu = project_simplex(rng.random(N))
    t0 = time.perf_counter()
    riccati_recursion(Ad, Bd, ext.stack(d.Qd, mu), ext.stack_cross(d.Md, mu),
                      np.tensordot(mu, d.Rd, axes=1), ext.stack(d.Pw, mu), Np)
    t_ric = time.perf_counter() - t0
    return statistics.median(times), t_design, t_ric, ext.ne


def slope(xs, ys):
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--plot", type=Path, default=None)
    args = ap.parse_args()
    sweeps = {
        "N": ([2, 4, 8, 16, 32, 64], lambda v: (4, v, 10)),
        "n": ([4, 8, 16, 32], lambda v: (v, 4, 10)),
        "Np": ([5, 10, 20, 50], lambda v: (4, 4, v)),
    }
    results = {}
    for name, (vals, dims) in sweeps.items():
        for form in ("reduced", "full"):
            rows = [measure(*dims(v), form, args.steps) for v in vals]
            results[(name, form)] = (vals, rows)
            step = [r[0] for r in rows]
            ric = [r[2] for r in rows]
            print(f"{name:>2} {form:7s}: per sample " +
                  " ".join(f"{1e3 * t:7.2f}" for t in step) + f" ms   exponent {slope(vals, step):5.2f}"
                  f" | recursion (28) exponent {slope(vals, ric):5.2f}, ne = {[r[3] for r in rows]}")
            sys.stdout.flush()
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker

        fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
        for ax, name in zip(axes, sweeps, strict=True):
            for form, style in (("reduced", "o-"), ("full", "s--")):
                vals, rows = results[(name, form)]
                ax.loglog(vals, [1e3 * r[0] for r in rows], style, label=f"{form}: sample")
                ax.loglog(vals, [1e3 * r[2] for r in rows], style, alpha=0.5,
                          label=f"{form}: recursion (28)")
            vals = sweeps[name][0]
            ax.set_xticks(vals, [str(v) for v in vals])
            ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
            ax.set_xlabel(name)
            ax.set_ylabel("ms")
            ax.grid(alpha=0.3, which="both")
        axes[0].legend(fontsize="x-small")
        fig.suptitle("time per controller sample (and the stacked Riccati recursion (28))")
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
