"""Peak memory against the duration: traces stream to HDF5 (target: 10x the duration, +< 20 %).

    python benchmarks/bench_memory.py

The paper example with every fine step recorded (record_every = 1), 60 s and 600 s, each in
its own process; the peak resident set size (ru_maxrss) of each.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from tempfile import TemporaryDirectory

ROOT = Path(__file__).resolve().parents[1]
def peak(duration: float, out: Path) -> int:
    """Peak RSS (KiB) of one ``mmctl run``, from the kernel's account of the finished child."""
    proc = subprocess.Popen([sys.executable, "-m", "mmctl", "run", str(ROOT / "configs" / "four_tank.yaml"),
                             "--out", str(out), "--no-plots", "--set", f"simulation.duration={duration}",
                             "--set", "simulation.record_every=1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"mmctl run failed (duration {duration})")
    return usage.ru_maxrss


def main() -> None:
    with TemporaryDirectory() as d:
        a, b = peak(60.0, Path(d) / "a"), peak(600.0, Path(d) / "b")
    print(f"peak RSS, 60 s (60k recorded steps) : {a / 1024:7.1f} MiB")
    print(f"peak RSS, 600 s (600k recorded steps): {b / 1024:7.1f} MiB")
    print(f"growth for 10x the duration          : {100 * (b / a - 1):+6.1f} % (target < +20 %)")


if __name__ == "__main__":
    main()
