"""The fine step of an equations plant against the built-in four-tank (issue 21: <= 1.3x).

    python benchmarks/bench_equations.py [--repeats 3] [--duration 60]

configs/four_tank_nonlinear.yaml (kind four_tank: the hand-written tank_step) and
configs/four_tank_equations.yaml (the same tanks as plant.kind: equations: f run by the stack
machine in the kernel), both with ``controller.kind: minmax`` (no ISM: the two closed loops
are the same to 1e-9, so both take the same path), simulated in this process by
``mmctl.simulate`` at the fine steps 1e-3 s and 5e-4 s over the same MPC samples: the
difference of the wall times over the difference of the fine-step counts is the marginal cost
of one fine step (the controller, the set-up and the compilation cancel). The least time over
the repeats, the two plants interleaved; one line per plant and the ratio.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mmctl

ROOT = Path(__file__).resolve().parents[1]
PLANTS = {"four_tank": ROOT / "configs" / "four_tank_nonlinear.yaml",
          "equations": ROOT / "configs" / "four_tank_equations.yaml"}
TARGET = 1.3


def wall(path: Path, duration: float, step: float) -> float:
    cfg = mmctl.load_config(path, {"controller.kind": "minmax", "simulation.duration": duration,
                                   "simulation.step": step, "simulation.record_every": 1000})
    t0 = time.perf_counter()
    mmctl.simulate(cfg)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    steps = (1e-3, 5e-4)
    for path in PLANTS.values():  # compile the kernels (numba cache) before timing
        wall(path, 15.0, steps[0])
    best = {(k, s): float("inf") for k in PLANTS for s in steps}
    for _ in range(args.repeats):
        for k, path in PLANTS.items():
            for s in steps:
                best[k, s] = min(best[k, s], wall(path, args.duration, s))
    extra = args.duration / steps[1] - args.duration / steps[0]
    per = {k: (best[k, steps[1]] - best[k, steps[0]]) / extra for k in PLANTS}
    for k, v in per.items():
        print(f"{k:10s} {v * 1e9:7.1f} ns per fine step (marginal)")
    ratio = per["equations"] / per["four_tank"]
    print(f"ratio equations / four_tank = {ratio:.3f} (target <= {TARGET})")


if __name__ == "__main__":
    main()
