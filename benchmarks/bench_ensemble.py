"""Throughput of an ensemble (issue 13, item 6): runs per second of the paper example.

    python benchmarks/bench_ensemble.py [--runs 200] [--repeats 1] [--config configs/four_tank.yaml]
                                        [--no-dask] [--no-cli] [--where]

The same R runs (the config as it is, seeds 0..R-1, no figures) through:

* ``limit``: a sequential in-process loop of ``mmctl.simulate`` after one warm-up run: the
  pure compute (design, controller, fine steps, disturbance; no files), the limit of one core;
* ``in-process + files``: the same loop writing each run folder (``mmctl.run``, no figures);
* ``pool, 1 worker`` and ``pool, 2 workers``: ``mmctl.study.sweep.run_sweep`` with the local process
  pool, pool start-up included (what a user waits for);
* ``dask, 2 workers``: the same on a Dask LocalCluster (if dask is installed), cluster start-up
  included;
* ``CLI, 2 workers``: ``mmctl sweep CONFIG --seeds R --no-plots -w 2`` as a process, from the
  interpreter's start to its exit (the issue's goal: 200 runs in <= 60 s on 2 cores).

Each line shows runs/s, the ratio to the sequential limit and, for 2 workers, to twice it (two
cores), and the CPU time per run (this process and its children: the pool's workers, the
cluster's processes): wall-clock throughput depends on what else the machine runs (the load
average is printed before and after; another busy process on a 2-core machine halves what 2
workers can reach), the CPU per run much less, so ``limit CPU / CPU`` is the efficiency of
each path whatever the load. ``--where`` first prints where one run's time goes, cold (a
fresh process) and warm (the next run in the same process).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WHERE = """
import json, sys, time
t0 = time.perf_counter()
from pathlib import Path
import mmctl
from mmctl.config import load
from mmctl.runs.pipeline import run
cfg = load(sys.argv[1])
t_load = time.perf_counter() - t0
out = []
for k in range(2):
    t = time.perf_counter()
    s = run(cfg, Path(sys.argv[2]) / f"r{k}", plots=False).summary
    out.append({**{x: s[x] for x in ("import_time", "design_time", "jit_time", "controller_time",
                                      "fine_time", "write_time")}, "wall": time.perf_counter() - t})
print(json.dumps({"load": t_load, "runs": out}))
"""


def where(config: Path, tmp: Path) -> None:
    """One run cold (a fresh interpreter) and the next one warm, split by the run's timers."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", WHERE, str(config), str(tmp / "where")],
                         capture_output=True, text=True, check=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    total = time.perf_counter() - t0
    d = json.loads(res.stdout.strip().splitlines()[-1])
    print(f"where one run's time goes (process total {total:.2f} s; interpreter start-up, "
          f"imports of mmctl and config {d['load']:.2f} s):")
    labels = {"import_time": "imports of the numerical stack", "design_time": "controller design",
              "jit_time": "fine-step kernel: compile or cache load", "controller_time": "controller",
              "fine_time": "fine steps (kernel)", "write_time": "closing the trace"}
    print(f"  {'':44s} {'cold':>8s} {'warm':>8s}")
    for k, label in labels.items():
        print(f"  {label:44s} {d['runs'][0][k]:8.3f} {d['runs'][1][k]:8.3f}")
    rest = [r["wall"] - sum(r[k] for k in labels) for r in d["runs"]]
    print(f"  {'the rest (disturbance, recording, HDF5, ...)':44s} {rest[0]:8.3f} {rest[1]:8.3f}")
    print(f"  {'the run (mmctl.run)':44s} {d['runs'][0]['wall']:8.3f} {d['runs'][1]['wall']:8.3f}")


def cpu() -> float:
    """CPU seconds (user + system) of this process and of its waited-for descendants."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=1, help="rounds of every mode, interleaved "
                    "(each round in another order); medians over the rounds")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "four_tank.yaml")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask LocalCluster")
    ap.add_argument("--no-cli", action="store_true", help="skip the command-line run")
    ap.add_argument("--where", action="store_true", help="first show where one run's time goes")
    args = ap.parse_args()
    R = args.runs

    import mmctl
    from mmctl.config import read_yaml, validate
    from mmctl.study.spec import build_sweep
    from mmctl.study.sweep import run_sweep

    print(f"machine: {os.cpu_count()} cores, Python {sys.version.split()[0]}, load average {load()}")
    print(f"{R} runs of {args.config.name} (seeds 0..{R - 1}), no figures, {args.repeats} round(s)")
    devnull = open(os.devnull, "w")  # the progress lines of the sweeps
    with tempfile.TemporaryDirectory() as tmp_:
        tmp = Path(tmp_)
        if args.where:
            where(args.config, tmp)
        base = read_yaml(args.config)
        configs = [validate({**base, "seed": k}) for k in range(R)]
        mmctl.simulate(configs[0])  # warm-up: imports, kernel, caches
        spec = build_sweep(base, {"seed": list(range(R))}, None)
        counter = iter(range(10**6))

        def limit() -> None:
            for cfg in configs:
                mmctl.simulate(cfg)

        def inprocess() -> None:
            d = tmp / f"inproc{next(counter)}"
            for k, cfg in enumerate(configs):
                mmctl.run(cfg, d / f"{k:04d}", plots=False)

        def sweep(executor: str, workers: int):
            def go() -> None:
                res = run_sweep(spec, tmp / f"{executor}{workers}-{next(counter)}", str(args.config),
                                workers=workers, executor=executor, plots=False, stream=devnull)
                assert res.all_ok, [r["status"] for r in res.rows if r["status"] != "ok"][:3]
            return go

        def cli() -> None:
            subprocess.run([sys.executable, "-m", "mmctl", "sweep", str(args.config), "--seeds", str(R),
                            "--no-plots", "-w", "2", "--out", str(tmp / f"cli{next(counter)}")],
                           check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})

        modes = [("limit: in-process loop, mmctl.simulate", "limit", 1, limit),
                 ("in-process loop + run folders (mmctl.run)", "in-process", 1, inprocess),
                 ("pool, 1 worker (start-up included)", "pool 1", 1, sweep("local", 1)),
                 ("pool, 2 workers (start-up included)", "pool 2", 2, sweep("local", 2))]
        if not args.no_dask:
            try:
                import dask.distributed  # noqa: F401
                modes.append(("dask LocalCluster, 2 workers (start-up included)", "dask 2", 2,
                              sweep("dask", 2)))
            except ImportError:
                print("(dask is not installed: no Dask line)")
        if not args.no_cli:
            modes.append(("CLI: mmctl sweep --seeds R --no-plots -w 2", "CLI", 2, cli))
        walls: dict[str, list[float]] = {m[0]: [] for m in modes}
        cpus: dict[str, list[float]] = {m[0]: [] for m in modes}
        for rnd in range(args.repeats):
            k = rnd % len(modes)
            for name, _, _, fn in modes[k:] + modes[:k]:  # each round in another order
                t0, c0 = time.perf_counter(), cpu()
                fn()
                walls[name].append(time.perf_counter() - t0)
                cpus[name].append(cpu() - c0)
    first = modes[0][0]
    limit_wall, limit_cpu = statistics.median(walls[first]), statistics.median(cpus[first]) / R
    print(f"\n{'(medians)':52s} {'wall s':>8s} {'runs/s':>8s} {'/ limit':>8s} {'/ 2 x limit':>12s} "
          f"{'CPU ms/run':>11s} {'limit CPU / CPU':>16s}")
    for name, _, workers, _ in modes:
        wall, used = statistics.median(walls[name]), statistics.median(cpus[name]) / R
        rate = R / wall
        per_core = f"{rate * limit_wall / (workers * R):12.2f}" if workers > 1 else " " * 12
        print(f"{name:52s} {wall:8.2f} {rate:8.2f} {rate * limit_wall / R:8.2f} {per_core} "
              f"{1e3 * used:11.1f} {limit_cpu / used:16.2f}")
    if args.repeats > 1:
        print("\nwall s of every round: " + "; ".join(
            f"{short} {', '.join(f'{x:.1f}' for x in walls[name])}" for name, short, _, _ in modes))
    print(f"\nload average after: {load()}")


if __name__ == "__main__":
    main()
