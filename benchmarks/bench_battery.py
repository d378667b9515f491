"""Run the seeded battery of random well-posed systems (mmctl.core.battery) and report, per system
and overall, sample statuses and per-sample times (median, mean, max; mu° and QP apart).

    python benchmarks/bench_battery.py [--seed 0] [--size K] [--samples 60] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from threadpoolctl import threadpool_limits

from mmctl.build import build
from mmctl.config import validate
from mmctl.core.battery import battery, random_config
from mmctl.core.simulate import MemoryRecorder


def run_one(spec, samples: int) -> dict:
    cfg = validate(random_config(spec, duration_samples=samples))
    exp = build(cfg)
    rec = MemoryRecorder()
    t0 = time.perf_counter()
    res = exp.run(rec)
    wall = time.perf_counter() - t0
    st = [s for _, _, s in rec.samples]
    tt = np.array([s.solve_time for s in st])
    mt = np.array([s.mu_time for s in st])
    qt = np.array([s.qp_time for s in st])
    return {
        "label": spec.label, "status_counts": res.status_counts, "samples": len(st),
        "final_norm_x": float(np.linalg.norm(res.x_final)), "run_status": res.status,
        "median_ms": 1e3 * float(np.median(tt)), "mean_ms": 1e3 * float(tt.mean()),
        "max_ms": 1e3 * float(tt.max()), "mu_median_ms": 1e3 * float(np.median(mt)),
        "qp_median_ms": 1e3 * float(np.median(qt)),
        "mu_max_iter_hit": int(sum(not s.mu_converged for s in st)),
        "wall_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=None)
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows = []
    with threadpool_limits(1):
        for spec in battery(a.seed, a.size):
            r = run_one(spec, a.samples)
            rows.append(r)
            c = r["status_counts"]
            print(f"{r['label']:34s} solved {c['solved']:3d} soft {c['softened']:3d} "
                  f"fb {c['fallback']:3d} fail {c['failed']:3d}  |x|={r['final_norm_x']:.1e} "
                  f"med {r['median_ms']:6.2f} mean {r['mean_ms']:6.2f} max {r['max_ms']:7.2f} ms "
                  f"(mu {r['mu_median_ms']:.2f}, qp {r['qp_median_ms']:.2f}) mu-cap {r['mu_max_iter_hit']}",
                  flush=True)
    bad = sum(r["status_counts"]["fallback"] + r["status_counts"]["failed"] for r in rows)
    med = np.median([r["median_ms"] for r in rows])
    print(f"systems {len(rows)}; fallback+failed samples {bad}; median of medians {med:.2f} ms; "
          f"worst mean/median {max(r['mean_ms'] / r['median_ms'] for r in rows):.2f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
