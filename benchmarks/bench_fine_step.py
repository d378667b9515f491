"""Fine-step loop: mmctl's marginal wall time per fine step against a C loop of the same arithmetic.

    python benchmarks/bench_fine_step.py [--repeats 5] [--cases paper,state,noise,uncertain]
                                         [--clock wall|cpu] [--mode run|inprocess]

* C reference: benchmarks/c/fine_step.c compiled with the system compiler (cc -O2, no
  fast-math, as mmctl's kernel keeps IEEE order), fed the paper's four-tank matrices; with
  -DSTATE_PHI it also evaluates the state-dependent terms of the "state" case natively.
* mmctl: the real `mmctl run CONFIG --no-plots` in a subprocess, at the fine steps 1e-3 s and
  5e-4 s (the same 80 MPC samples, 1.2 M and 2.4 M fine steps): the difference of the wall
  times over the difference of the step counts, so start-up, compilation and the controller
  cancel. Medians over the repeats, measured side by side (the cases interleaved).
* ``--clock cpu``: CPU time instead of wall time on both sides (the subprocess's user + system
  time, from getrusage; the C loop's CLOCK_PROCESS_CPUTIME_ID), for a machine shared with
  other work, where wall-time differences of runs are dominated by the other processes.
* ``--mode inprocess``: instead of the marginal of two subprocess runs, the closed loop of
  CONFIG in this process with the controller replaying the moves of a first run (so it costs
  nothing): the fine-step path as `mmctl run` takes it (chunks, precomputed phi and noise, the
  kernel, the recorded rows; no HDF5), per fine step, the least over the repeats of its thread
  CPU time (with ``--clock cpu``) or wall time. On a busy machine the subprocess marginal
  (0.1 s of difference between two runs of several seconds) can be noise; this cannot.
* Cases (issue 13 adds the last three), each against its C reference:
  - paper: configs/four_tank.yaml (phi(t) precomputed, vectorised) / C paper loop;
  - state: phi_1 + 0.5 norm(x) cos(t), phi_2 - 0.5 x3: both expressions, the paper's terms
    included, run by the stack machine at every fine step (target <= 2x) / C with STATE_PHI;
  - noise: the paper plus band-limited noise (std 0.02, 0.5 Hz) clipped to delta (target
    <= 1.5x) / C paper loop (the C loop draws no noise: the ratio counts mmctl's noise);
  - uncertain: configs/four_tank_uncertain.yaml (noise, random switching, 5 % mismatch) /
    C paper loop.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "four_tank.yaml"
STATE_EXPR = [
    "0.2*sin(pi/8*cos(3*pi*t) + pi/7*sin(5*pi*t) + 0.04) + 0.5*norm(x)*cos(t)",
    "-0.2*cos(pi/8*cos(4*pi*t) + pi/9*cos(3*pi*t) - 0.03) - 0.5*x3",
]
NOISE = {"kind": "band_limited", "std": 0.02, "bandwidth": 0.5, "clip_to_delta": True}
TARGETS = {"paper": 1.5, "state": 2.0, "noise": 1.5, "uncertain": 1.5}


def c_matrix(name: str, a: np.ndarray) -> str:
    def rec(x):
        if np.ndim(x) == 0:
            return repr(float(x))
        return "{" + ", ".join(rec(v) for v in x) + "}"

    dims = "".join(f"[{d}]" for d in a.shape)
    return f"static const double {name}{dims} = {rec(a)};\n"


def build_c(tmp: Path, defines: tuple[str, ...] = (), name: str = "fine_step",
            cpu: bool = False) -> Path:
    from mmctl.config import load
    from mmctl.core.discretize import zoh
    from mmctl.core.ism import left_inverse

    cfg = load(PAPER)
    tau = cfg.cfg.simulation.step
    Ad, Bd = zip(*(zoh(A, cfg.B, tau) for A in cfg.A), strict=True)
    ism = cfg.cfg.ism
    header = (
        f"#define N {cfg.N}\n#define NX {cfg.n}\n#define NU {cfg.m}\n#define TAU {tau!r}\n"
        f"#define GAIN {ism.gain!r}\n#define OFFSET {ism.offset!r}\n#define BMAX {ism.beta_max!r}\n"
        f"#define REC {cfg.cfg.simulation.record_every}\n#define SWITCH_EVERY 150.0\n"
        + c_matrix("AD", np.array(Ad)) + c_matrix("BD", np.array(Bd))
        + c_matrix("BP", left_inverse(cfg.B)) + c_matrix("X0", cfg.x0)
        + c_matrix("U0", np.array([0.01, -0.02]))
    )
    (tmp / "params.h").write_text(header)
    shutil.copy(ROOT / "benchmarks" / "c" / "fine_step.c", tmp / "fine_step.c")
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        sys.exit("no C compiler (cc) found")
    exe = tmp / name
    if cpu:
        defines = (*defines, "CLOCK_ID=CLOCK_PROCESS_CPUTIME_ID")
    subprocess.run([cc, "-O2", *(f"-D{d}" for d in defines), "-o", str(exe),
                    str(tmp / "fine_step.c"), "-lm"], check=True)
    return exe


def case_config(case: str, tmp: Path) -> Path:
    """The configuration file of a case."""
    if case == "paper":
        return PAPER
    if case == "uncertain":
        return ROOT / "configs" / "four_tank_uncertain.yaml"
    raw = yaml.safe_load(PAPER.read_text())
    raw = copy.deepcopy(raw)
    if case == "state":
        raw["disturbance"]["expr"] = STATE_EXPR
    elif case == "noise":
        raw["disturbance"]["noise"] = NOISE
    else:
        raise SystemExit(f"unknown case {case!r}")
    path = tmp / f"{case}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def mmctl_cpu(config: Path, step: float, out: Path) -> float:
    """CPU time (user + system) of a real `mmctl run` subprocess: its import, kernel load and
    controller are the same at both steps and cancel in the marginal."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-m", "mmctl", "run", str(config), "--no-plots", "--out",
                    str(out), "--set", f"simulation.step={step}"], check=True, capture_output=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def mmctl_wall(config: Path, step: float, out: Path) -> float:
    """Wall time of a real `mmctl run` as the run records it (summary.json: from the start of
    the run to its end, so the interpreter's start-up is out), less its import and kernel-load
    (JIT) times: those vary by +-0.3 s between processes, more than the whole difference
    being measured (1.2 M fine steps of ~100 ns)."""
    subprocess.run([sys.executable, "-m", "mmctl", "run", str(config), "--no-plots", "--out",
                    str(out), "--set", f"simulation.step={step}"], check=True, capture_output=True)
    summary = json.loads((out / "summary.json").read_text())
    return (float(summary["wall_time"]) - float(summary["jit_time"])
            - float(summary["import_time"]))


def c_ns(exe: Path, steps: int) -> float:
    return float(subprocess.run([str(exe), str(steps)], capture_output=True, text=True,
                                check=True).stdout.split()[0])


class _Replay:
    """A controller that returns the moves of a recorded run, in order."""

    def __init__(self, steps: list) -> None:
        self.steps = steps
        self.k = 0

    def step(self, x):
        out = self.steps[self.k]
        self.k += 1
        return out


class _Null:
    def fine(self, block) -> None:
        pass

    def sample(self, t, x, step) -> None:
        pass


def inprocess_ns(config: Path, step: float, repeats: int, cpu: bool) -> float:
    """Least time per fine step of the closed loop of ``config`` in this process, the
    controller replaying the moves of a first run."""
    import time

    from mmctl.build import build
    from mmctl.config import load
    from mmctl.core.simulate import MemoryRecorder

    exp = build(load(config, [f"simulation.step={step}"]))
    first = MemoryRecorder()
    result = exp.run(first)
    moves = [s[2] for s in first.samples]
    clock = time.thread_time if cpu else time.perf_counter
    best = float("inf")
    for _ in range(repeats):
        t0 = clock()
        exp.run(_Null(), _Replay(moves))
        best = min(best, clock() - t0)
    return 1e9 * best / result.fine_steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cases", default="paper,state,noise,uncertain")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    ap.add_argument("--mode", choices=("run", "inprocess"), default="run")
    args = ap.parse_args()
    cpu = args.clock == "cpu"
    measure = mmctl_cpu if cpu else mmctl_wall
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        exe = {"paper": build_c(tmp, cpu=cpu),
               "state": build_c(tmp, ("STATE_PHI",), "fine_step_state", cpu=cpu)}
        ref = {c: "state" if c == "state" else "paper" for c in cases}
        configs = {c: case_config(c, tmp) for c in cases}
        c_times: dict[str, list[float]] = {k: [] for k in exe}
        marg: dict[str, list[float]] = {c: [] for c in cases}
        n1, n2 = 1_200_000, 2_400_000
        for rep in range(args.repeats):
            for k, e in exe.items():
                c_times[k].append(c_ns(e, n1))
            for c in cases:
                if args.mode == "inprocess":
                    marg[c].append(inprocess_ns(configs[c], 1e-3, 3, cpu))
                    continue
                w1 = measure(configs[c], 1e-3, tmp / f"{c}-a{rep}")
                w2 = measure(configs[c], 5e-4, tmp / f"{c}-b{rep}")
                marg[c].append(1e9 * (w2 - w1) / (n2 - n1))
    print(f"clock: {args.clock} time; mmctl: "
          + ("the fine-step path in process (controller replayed)" if args.mode == "inprocess"
             else "the marginal of two `mmctl run` subprocesses"))
    cm = {k: statistics.median(v) for k, v in c_times.items()}
    cmin = {k: min(v) for k, v in c_times.items()}
    for k, v in c_times.items():
        print(f"C reference loop ({k:5s})     : {cm[k]:7.1f} ns per fine step (min {cmin[k]:6.1f})"
              f"   {[round(x, 1) for x in v]}")
    for c in cases:
        m = statistics.median(marg[c])
        print(f"mmctl ({c:9s})             : {m:7.1f} ns per fine step (min {min(marg[c]):6.1f})"
              f"   {[round(x, 1) for x in marg[c]]}")
    print("ratios (mmctl / C reference; medians, and mins: the least disturbed repeats of a busy "
          "machine):")
    for c in cases:
        m = statistics.median(marg[c])
        print(f"  {c:9s} / C {ref[c]:5s}: {m / cm[ref[c]]:5.2f}x, min/min "
              f"{min(marg[c]) / cmin[ref[c]]:5.2f}x (target <= {TARGETS[c]}x)")


if __name__ == "__main__":
    main()
