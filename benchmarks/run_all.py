"""Run every benchmark, side by side, on this machine:  python benchmarks/run_all.py"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

for script in ("bench_fine_step.py", "bench_controller.py", "bench_peers.py", "bench_battery.py",
               "bench_models.py", "bench_scale.py", "bench_memory.py", "sweep_speedup.py",
               "bench_ensemble.py", "bench_plots.py"):
    print(f"== {script}", flush=True)
    subprocess.run([sys.executable, str(HERE / script)], check=True)
