"""Time per sample against the number of models N in closed loop (n = 6, m = 2, Np = 10):
random well-posed systems of mmctl.core.battery run from x0 to the origin, ISM on and off, bounds
binding and not; per-sample median and mean for N = 4, 8, 16, 32 and the ratio to N = 4
(goal: N = 32 costs <= 10x N = 4).

    python benchmarks/bench_models.py [--samples 50] [--seeds 2]
"""

from __future__ import annotations

import argparse

import numpy as np
from threadpoolctl import threadpool_limits

from mmctl.build import build
from mmctl.config import validate
from mmctl.core.battery import SystemSpec, random_config
from mmctl.core.simulate import MemoryRecorder


def per_sample(spec: SystemSpec, samples: int) -> tuple[np.ndarray, dict]:
    exp = build(validate(random_config(spec, duration_samples=samples, Ts=0.2)))
    rec = MemoryRecorder()
    res = exp.run(rec)
    return np.array([s.solve_time for _, _, s in rec.samples]), res.status_counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=50)
    ap.add_argument("--seeds", type=int, default=2)
    a = ap.parse_args()
    Ns = (4, 8, 16, 32)
    print(f"{'N':>3} {'median ms':>10} {'mean ms':>9} {'max ms':>8}  statuses")
    med = {}
    with threadpool_limits(1):
        for N in Ns:
            times, counts = [], {}
            for seed in range(a.seeds):
                for ism in (True, False):
                    for binding in (False, True):
                        t, c = per_sample(SystemSpec(6, 2, N, 10, ism, binding, 100 * N + seed),
                                          a.samples)
                        times.append(t)
                        for k, v in c.items():
                            counts[k] = counts.get(k, 0) + v
            t = np.concatenate(times) * 1e3
            med[N] = float(np.median(t))
            print(f"{N:3d} {med[N]:10.3f} {t.mean():9.3f} {t.max():8.2f}  {counts}", flush=True)
    print(f"N = 32 / N = 4: {med[32] / med[4]:.2f}x per sample (median; goal <= 10x)")


if __name__ == "__main__":
    main()
