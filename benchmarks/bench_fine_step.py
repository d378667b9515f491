"""Fine-step loop: mmctl's marginal wall time per fine step against a C loop of the same arithmetic.

    python benchmarks/bench_fine_step.py [--repeats 5]

* C reference: benchmarks/c/fine_step.c compiled with the system compiler (cc -O2, no
  fast-math, as mmctl's kernel keeps IEEE order), fed the paper's four-tank matrices.
* mmctl: the real `mmctl run configs/four_tank.yaml --no-plots` in a subprocess, at the fine
  steps 1e-3 s and 5e-4 s (the same 80 MPC samples, 1.2 M and 2.4 M fine steps): the
  difference of the wall times over the difference of the step counts, so start-up,
  compilation and the controller cancel. Medians over the repeats, measured side by side.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def c_matrix(name: str, a: np.ndarray) -> str:
    def rec(x):
        if np.ndim(x) == 0:
            return repr(float(x))
        return "{" + ", ".join(rec(v) for v in x) + "}"

    dims = "".join(f"[{d}]" for d in a.shape)
    return f"static const double {name}{dims} = {rec(a)};\n"


def build_c(tmp: Path) -> Path:
    from mmctl.config import load
    from mmctl.core.discretize import zoh
    from mmctl.core.ism import left_inverse

    cfg = load(ROOT / "configs" / "four_tank.yaml")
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
    exe = tmp / "fine_step"
    subprocess.run([cc, "-O2", "-o", str(exe), str(tmp / "fine_step.c"), "-lm"], check=True)
    return exe


def mmctl_wall(step: float, out: Path) -> float:
    """Wall time of a real `mmctl run` as the run records it (summary.json: from the start of
    the run to its end, so the interpreter's start-up is out), less its import and kernel-load
    (JIT) times: those vary by +-0.3 s between processes, more than the whole difference
    being measured (1.2 M fine steps of ~100 ns)."""
    subprocess.run([sys.executable, "-m", "mmctl", "run", str(ROOT / "configs" / "four_tank.yaml"),
                    "--no-plots", "--out", str(out), "--set", f"simulation.step={step}"],
                   check=True, capture_output=True)
    summary = json.loads((out / "summary.json").read_text())
    return (float(summary["wall_time"]) - float(summary["jit_time"])
            - float(summary["import_time"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        exe = build_c(tmp)
        c_ns, marg = [], []
        n1, n2 = 1_200_000, 2_400_000
        for rep in range(args.repeats):
            c_ns.append(float(subprocess.run([str(exe), str(n1)], capture_output=True, text=True,
                                             check=True).stdout.split()[0]))
            w1 = mmctl_wall(1e-3, tmp / f"a{rep}")
            w2 = mmctl_wall(5e-4, tmp / f"b{rep}")
            marg.append(1e9 * (w2 - w1) / (n2 - n1))
    c, m = statistics.median(c_ns), statistics.median(marg)
    print(f"C reference loop        : {c:7.1f} ns per fine step   {[round(v, 1) for v in c_ns]}")
    print(f"mmctl run, marginal     : {m:7.1f} ns per fine step   {[round(v, 1) for v in marg]}")
    print(f"ratio mmctl / C         : {m / c:7.2f}x (target <= 1.5x)")


if __name__ == "__main__":
    main()
