"""Peak memory against the duration: traces stream to HDF5 (target: 10x the duration, +< 20 %).

    python benchmarks/bench_memory.py

The paper example with every fine step recorded (record_every = 1), 60 s and 600 s, each in
its own process; the peak resident set size (ru_maxrss) of each.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from tempfile import TemporaryDirectory

ROOT = Path(__file__).resolve().parents[1]
PROBE = """
import resource, sys
from mmctl.cli import app
try:
    app(sys.argv[1:])
except SystemExit as e:
    assert e.code in (0, None), e.code
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def peak(duration: float, out: Path) -> int:
    res = subprocess.run([sys.executable, "-c", PROBE, "run", str(ROOT / "configs" / "four_tank.yaml"),
                          "--out", str(out), "--no-plots", "--set", f"simulation.duration={duration}",
                          "--set", "simulation.record_every=1"], capture_output=True, text=True, check=True)
    return int(res.stdout.strip().splitlines()[-1])


def main() -> None:
    with TemporaryDirectory() as d:
        a, b = peak(60.0, Path(d) / "a"), peak(600.0, Path(d) / "b")
    print(f"peak RSS, 60 s (60k recorded steps) : {a / 1024:7.1f} MiB")
    print(f"peak RSS, 600 s (600k recorded steps): {b / 1024:7.1f} MiB")
    print(f"growth for 10x the duration          : {100 * (b / a - 1):+6.1f} % (target < +20 %)")


if __name__ == "__main__":
    main()
