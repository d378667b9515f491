"""Controller per sample (mu° + QP) against a bare piqp solve of the same QP.

    python benchmarks/bench_controller.py [--repeats 5]

States: the 80 sample states x(t_k) of the paper run (configs/four_tank.yaml, simulated once
here). For each, `MinMaxMPC.step(x)` is timed whole (state -> mu° by (27) -> QP update ->
piqp solve -> first move); the bare reference is a separate piqp DenseSolver, set up once
with the same matrices and updated with the same data, timing `solve()` alone. Medians over
states x repeats; both measured side by side in this process.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import piqp

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from mmctl.config import load
    from mmctl.core.simulate import MemoryRecorder
    from mmctl.experiment import build

    exp = build(load(ROOT / "configs" / "four_tank.yaml"))
    rec = MemoryRecorder()
    exp.run(rec)
    states = [x for _, x, _ in rec.samples]
    ctrl = exp.controller()
    bare = piqp.DenseSolver()
    bare.settings.eps_abs, bare.settings.eps_rel = ctrl.qp.settings.eps_abs, ctrl.qp.settings.eps_rel
    bare.settings.verbose = False
    ctrl.step(states[0])
    bare.setup(np.asfortranarray(ctrl._Pqp), ctrl._c, None, None, np.asfortranarray(ctrl._G),
               ctrl._h_l, ctrl._h_u, ctrl._xl_s, ctrl._xu_s)
    step_t, mu_t, bare_t = [], [], []
    for _ in range(args.repeats):
        ctrl.reset()
        for x in states:
            t0 = time.perf_counter()
            s = ctrl.step(x)
            step_t.append(time.perf_counter() - t0)
            mu_t.append(s.mu_time)
            bare.update(P=np.asfortranarray(ctrl._Pqp), c=ctrl._c, h_l=ctrl._h_l, h_u=ctrl._h_u,
                        x_l=ctrl._xl_s, x_u=ctrl._xu_s)
            t0 = time.perf_counter()
            bare.solve()
            bare_t.append(time.perf_counter() - t0)
            c = ctrl.model_data(x)[1]
            sigma = np.sqrt(c.max()) if c.max() > 0 else 1.0  # the QP is solved for U / sigma
            assert np.allclose(np.asarray(bare.result.x)[: ctrl.nu] * sigma, s.U, atol=1e-6)
    ms = lambda v: 1e3 * statistics.median(v)  # noqa: E731
    print(f"QP: {ctrl.nu} inputs + {ctrl.ns} slacks, {ctrl._G.shape[0]} constraint rows; "
          f"{len(states)} states x {args.repeats} repeats")
    print(f"mmctl controller step    : {ms(step_t):6.3f} ms  (of which mu°: {ms(mu_t):.3f} ms)")
    print(f"bare piqp solve          : {ms(bare_t):6.3f} ms")
    print(f"ratio controller / piqp  : {statistics.median(step_t) / statistics.median(bare_t):6.2f}x "
          "(target <= 2x)")
    try:
        import do_mpc  # noqa: F401
    except ImportError:
        print("do-mpc: not installed (pip install do-mpc); the 10x comparison is not run")


if __name__ == "__main__":
    main()
