"""Figure time and plotting memory.

    python benchmarks/bench_plots.py                 # the paper run's plot_time (3 runs)
    python benchmarks/bench_plots.py --rss RUN_DIR   # peak RSS of `mmctl plot RUN_DIR`

The first runs ``mmctl run configs/four_tank.yaml`` and prints summary.json's ``plot_time``
(from the committed trace to the four saved figures, matplotlib imported and the figures drawn
in the run's process) and ``wall_time``. The second redraws the figures of a run
folder in a subprocess and prints its peak RSS (``ru_maxrss`` of the child) and the trace's
size: a 1 GB trace is ``--set simulation.duration=8400 --set simulation.record_every=1``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}


def plot_time(repeats: int = 3) -> list[tuple[float, float]]:
    """(plot_time, wall_time) of ``repeats`` paper runs."""
    out = []
    env = _env()
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            d = Path(tmp) / f"r{i}"
            subprocess.run([sys.executable, "-m", "mmctl", "run", str(ROOT / "configs/four_tank.yaml"),
                            "--out", str(d)], env=env, check=True, capture_output=True)
            s = json.loads((d / "summary.json").read_text())
            out.append((s["plot_time"], s["wall_time"]))
    return out


def plot_rss(run_dir: Path) -> tuple[float, float]:
    """(peak RSS in MB, wall time in s) of ``mmctl plot run_dir``."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mmctl", "plot", str(run_dir)], env=_env(), check=True,
                   capture_output=True)
    wall = time.perf_counter() - t0
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rss", type=Path, help="a run folder to redraw")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    if a.rss:
        size = (a.rss / "traces.h5").stat().st_size / 1e6
        rss, wall = plot_rss(a.rss)
        print(f"mmctl plot {a.rss}: trace {size:.0f} MB, peak RSS {rss:.0f} MB, {wall:.1f} s")
        return
    r = plot_time(a.repeats)
    print(f"{'paper run':16s} {'plot_time [s]':>28s} {'wall_time [s]':>28s}")
    print(f"{'in-process':16s} {', '.join(f'{p:.3f}' for p, _ in r):>28s} "
          f"{', '.join(f'{w:.3f}' for _, w in r):>28s}")


if __name__ == "__main__":
    main()
