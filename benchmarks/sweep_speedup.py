"""Speed-up of a sweep on 2 workers over 1 worker (issue: mmctl sweep, target >= 1.8x).

    python benchmarks/sweep_speedup.py [--runs 8] [--repeats 3] [--duration 1200] [--no-plots]

Both sides run the same sweep (the paper example, --duration seconds, one run per
value of mpc.Np) through the same code path (`mmctl.study.sweep.run_sweep`, local process pool),
alternating 1 and 2 workers in each repeat, and report the median wall times and their ratio.
Start-up of the pool (spawned workers importing numpy, scipy, piqp, h5py) is included: it is
part of what a user waits for.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=1200.0)
    ap.add_argument("--no-plots", action="store_true", help="skip per-run figures (not the default "
                    "of mmctl sweep)")
    args = ap.parse_args()

    from mmctl.config import apply_overrides, read_yaml
    from mmctl.study.spec import build_sweep
    from mmctl.study.sweep import run_sweep

    base = apply_overrides(read_yaml(ROOT / "configs" / "four_tank.yaml"),
                           [f"simulation.duration={args.duration}"])
    spec = build_sweep(base, {"mpc.Np": list(range(2, 2 + args.runs))}, None)
    times: dict[int, list[float]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            for workers in (1, 2):
                out = Path(tmp) / f"w{workers}-r{rep}"
                t0 = time.perf_counter()
                res = run_sweep(spec, out, "four_tank.yaml", workers=workers, plots=not args.no_plots,
                                stream=open(os.devnull, "w"))
                times[workers].append(time.perf_counter() - t0)
                assert res.all_ok, [r["status"] for r in res.rows]
    m1, m2 = statistics.median(times[1]), statistics.median(times[2])
    print(f"machine: {os.cpu_count()} cores, Python {sys.version.split()[0]}")
    print(f"sweep of {args.runs} runs ({args.duration:g} s of the paper example each, figures "
          f"{'off' if args.no_plots else 'on'}), {args.repeats} repeats")
    print(f"1 worker : median {m1:7.2f} s   {[round(t, 2) for t in times[1]]}")
    print(f"2 workers: median {m2:7.2f} s   {[round(t, 2) for t in times[2]]}")
    print(f"speed-up 2 workers / 1 worker: {m1 / m2:.2f}x (target >= 1.8x)")


if __name__ == "__main__":
    main()
