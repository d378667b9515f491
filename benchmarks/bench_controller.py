"""Controller per sample (mu° + QP + bookkeeping) against a bare solve of the same QP, on the
paper example and on the seeded battery of random systems (mmctl.core.battery); QP solvers compared.

    python benchmarks/bench_controller.py [--repeats 5] [--battery 40] [--no-dompc]

Reference QP: the hard-box condensed QP at the sample's mu° (P = sum mu_a H_a, c = sum mu_a
f_a, the box U0, no state rows), the problem a bare MPC solver gets. It is timed with piqp
(a DenseSolver set up once and updated per state: solve() alone, the solver's best case) and,
when installed, with DAQP (active set, `pip install daqp`) on the same data. The controller
is timed whole (state -> mu° by (27) -> screened QP -> first move) along the closed loop of
each system, warm starts included. All in this process, one BLAS thread, medians over states
and repeats; do-mpc's robust multi-stage MPC on the example when do-mpc is installed.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import piqp
from threadpoolctl import threadpool_limits

ROOT = Path(__file__).resolve().parents[1]


def closed_loop(exp):
    from mmctl.core.simulate import MemoryRecorder

    rec = MemoryRecorder()
    exp.run(rec)
    return [x for _, x, _ in rec.samples]


def measure(exp, states, repeats: int) -> dict:
    """Controller step times and the bare hard-box QP at the same states (see module doc)."""
    try:
        import daqp
    except ImportError:
        daqp = None
    ctrl = exp.controller()
    st = exp.mpc
    lo, hi = np.tile(st.u0_lower, st.Np), np.tile(st.u0_upper, st.Np)
    step_t, mu_t, bare_t, daqp_t, fresh_t = [], [], [], [], []
    bare = None
    for _ in range(repeats):
        ctrl.reset()
        for x in states:
            t0 = time.perf_counter()
            s = ctrl.step(x)
            step_t.append(time.perf_counter() - t0)
            mu_t.append(s.mu_time)
            f, _c, _ = ctrl.model_data(x)
            P = np.asfortranarray(np.tensordot(s.mu, ctrl.H, axes=1))
            q = s.mu @ f
            if bare is None:
                bare = piqp.DenseSolver()
                bare.settings.verbose = False
                bare.settings.eps_abs, bare.settings.eps_rel = 1e-9, 1e-10
                bare.setup(P, q, None, None, None, None, None, lo, hi)
            bare.update(P=P, c=q)
            t0 = time.perf_counter()
            bare.solve()
            bare_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            fresh = piqp.DenseSolver()
            fresh.settings.verbose = False
            fresh.settings.eps_abs, fresh.settings.eps_rel = 1e-9, 1e-10
            fresh.setup(P, q, None, None, None, None, None, lo, hi)
            fresh.solve()
            fresh_t.append(time.perf_counter() - t0)
            if daqp is not None:
                H = np.ascontiguousarray(P)
                A = np.zeros((0, ctrl.nu))
                t0 = time.perf_counter()
                daqp.solve(H, q, A, hi.copy(), lo.copy())
                daqp_t.append(time.perf_counter() - t0)
    med = statistics.median
    return {
        "step_med": med(step_t), "step_mean": statistics.fmean(step_t), "step_max": max(step_t),
        "mu_med": med(mu_t), "piqp_med": med(bare_t), "fresh_med": med(fresh_t),
        "daqp_med": med(daqp_t) if daqp_t else float("nan"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--battery", type=int, default=40, help="systems of the battery (0: none)")
    ap.add_argument("--no-dompc", action="store_true")
    args = ap.parse_args()
    from mmctl.build import build
    from mmctl.config import load, validate
    from mmctl.core.battery import battery, random_config

    us = lambda v: f"{1e6 * v:7.1f} us"  # noqa: E731
    with threadpool_limits(1):
        exp = build(load(ROOT / "configs" / "four_tank.yaml"))
        states = closed_loop(exp)
        r = measure(exp, states, args.repeats)
        print(f"paper example ({len(states)} states x {args.repeats}):")
        print(f"  mmctl controller step : median {us(r['step_med'])}, mean {us(r['step_mean'])}, "
              f"max {us(r['step_max'])} (mu° median {us(r['mu_med'])})")
        print(f"  bare piqp, hard box   : {us(r['piqp_med'])}   ratio {r['step_med'] / r['piqp_med']:.2f}x "
              "(goal <= 3x; controller <= 250 us)")
        print(f"  piqp set up+solve    : {us(r['fresh_med'])}  ratio {r['step_med'] / r['fresh_med']:.2f}x")
        print(f"  bare DAQP, hard box   : {us(r['daqp_med'])}")
        example = r
        if args.battery:
            rows = []
            for spec in battery(0)[: args.battery]:
                e = build(validate(random_config(spec)))
                rows.append(measure(e, closed_loop(e), 1))
            ratio = [x["step_med"] / x["piqp_med"] for x in rows]
            ratio_f = [x["step_med"] / x["fresh_med"] for x in rows]
            mm = [x["step_mean"] / x["step_med"] for x in rows]
            mq = [x["mu_med"] / x["piqp_med"] for x in rows]
            dq = [x["daqp_med"] / x["piqp_med"] for x in rows]
            print(f"battery ({len(rows)} systems, closed loop, per system then median over systems):")
            med = statistics.median
            print(f"  controller median     : {us(med(x['step_med'] for x in rows))}; / bare piqp "
                  f"solve: median {med(ratio):.2f}x, worst {max(ratio):.2f}x (goal <= 3x)")
            print(f"  / piqp set up+solve   : median {med(ratio_f):.2f}x, worst {max(ratio_f):.2f}x")
            print(f"  mean / median         : median {med(mm):.2f}, worst {max(mm):.2f} (goal <= 2)")
            print(f"  mu° / bare piqp solve : median {med(mq):.2f}, worst {max(mq):.2f} (goal <= 1)")
            print(f"  DAQP / piqp (hard box): median {statistics.median(dq):.2f}, "
                  f"range {min(dq):.2f}-{max(dq):.2f}")
    if args.no_dompc:
        return
    try:
        t_dompc = dompc_step_time(exp, states)
    except ImportError:
        print("do-mpc: not installed (pip install do-mpc); the comparison is not run")
        return
    print(f"do-mpc robust multi-stage: {1e3 * t_dompc:6.3f} ms  (IPOPT, 4 scenarios, n_robust=1)")
    print(f"ratio do-mpc / controller: {t_dompc / example['step_med']:6.1f}x (goal >= 12x)")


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
