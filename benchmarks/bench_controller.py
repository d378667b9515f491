"""Controller per sample (mu° + QP) against a bare piqp solve of the same QP.

    python benchmarks/bench_controller.py [--repeats 5]

Also, when do-mpc is installed (`pip install do-mpc`, an optional benchmark dependency), its
robust multi-stage MPC on the same problem (see dompc_step_time).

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
        t_dompc = dompc_step_time(exp, states)
    except ImportError:
        print("do-mpc: not installed (pip install do-mpc); the 10x comparison is not run")
        return
    print(f"do-mpc robust multi-stage: {1e3 * t_dompc:6.3f} ms  (IPOPT, 4 scenarios, n_robust=1)")
    print(f"ratio do-mpc / controller: {t_dompc / statistics.median(step_t):6.2f}x (target >= 10x)")


def dompc_step_time(exp, states) -> float:
    """do-mpc's robust multi-stage MPC on the same problem: the four sliding-mode models
    discretised exactly with Ts as the scenarios (n_robust = 1), the same stage weights
    (Ts/2 (|x|^2 + R |u|^2), right end point), terminal P^1, u0 box, per-model state boxes as
    soft constraints (penalty 1e4). Median time of make_step over the same states."""
    import warnings

    warnings.filterwarnings("ignore")
    import casadi as ca
    import do_mpc

    from mmctl.core.controller import design
    from mmctl.core.discretize import zoh

    cfg = exp.config
    d = design(exp.model, exp.mpc)
    Ts, n, m, N = exp.mpc.Ts, cfg.n, cfg.m, cfg.N
    pairs = [zoh(d.Abar[a], cfg.B, Ts) for a in range(N)]
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (n, 1))
    u = model.set_variable("_u", "u", (m, 1))
    alpha = model.set_variable("_p", "alpha")

    def select(mats):
        expr = ca.DM(mats[-1])
        for a in range(N - 2, -1, -1):
            expr = ca.if_else(alpha == a, ca.DM(mats[a]), expr)
        return expr

    model.set_rhs("x", select([p[0] for p in pairs]) @ x + select([p[1] for p in pairs]) @ u)
    r = float(cfg.R[0][0, 0])
    model.set_expression("cost", 0.5 * Ts * (ca.sumsqr(x) + r * ca.sumsqr(u)))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.set_param(n_horizon=exp.mpc.Np, t_step=Ts, n_robust=1, store_full_solution=False,
                  nlpsol_opts={"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"})
    mpc.set_objective(lterm=model.aux["cost"], mterm=0.5 * ca.bilin(ca.DM(d.P[0]), x, x))
    mpc.set_rterm(u=0.0)
    mpc.bounds["lower", "_u", "u"] = cfg.u0_lower
    mpc.bounds["upper", "_u", "u"] = cfg.u0_upper
    hi = select([h.reshape(-1, 1) for h in cfg.x_upper])
    lo = select([v.reshape(-1, 1) for v in cfg.x_lower])
    mpc.set_nl_cons("x_upper", x - hi, ub=0, soft_constraint=True, penalty_term_cons=1e4)
    mpc.set_nl_cons("x_lower", lo - x, ub=0, soft_constraint=True, penalty_term_cons=1e4)
    mpc.set_uncertainty_values(alpha=np.arange(N, dtype=float))
    mpc.setup()
    mpc.x0 = states[0].reshape(-1, 1)
    mpc.set_initial_guess()
    times = []
    for xk in states:
        t0 = time.perf_counter()
        mpc.make_step(xk.reshape(-1, 1))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


if __name__ == "__main__":
    main()
