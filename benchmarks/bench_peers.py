"""mmctl's scenario MPC against do-mpc's robust multi-stage MPC on the identical problem,
per sample, ratios side by side in one run:

    python benchmarks/bench_peers.py [--repeats 5]

The problem is mmctl/study/peers.py's (the four-tank models, sampled cost x'Qx + u'Ru, terminal Q,
U0 on every move, no state bounds, n_robust = 1, four equally weighted scenarios): for
``multistage`` the plant models A^a, for ``ism_multistage`` the sliding dynamics Abar^a. The
states are the 20 sampled states of an mmctl run of configs/four_tank.yaml with that design
(U0 binds at none of them, so mmctl's step is the unconstrained solution plus its checks),
and four states farther out where U0 binds (mmctl solves a piqp QP there). Timed in this
process, one BLAS thread, each controller in its own loop over the states (as each runs in a
closed loop): mmctl's whole ``step`` (state -> first move, with the bookkeeping of the trace)
and do-mpc's ``make_step`` (IPOPT, tolerance 1e-12, warm-started from the previous solution as
do-mpc does); medians over the states and repeats. Goal: mmctl >= 10x faster per sample.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import warnings
from pathlib import Path

from threadpoolctl import threadpool_limits

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def measure(kind: str, repeats: int) -> list[dict]:
    from mmctl.build import build
    from mmctl.config import validate
    from mmctl.study.peers import (
        box_states,
        comparable_controller,
        dompc_controller,
        peer_config,
        run_states,
        timed_first_moves,
    )

    raw = peer_config(kind=kind)
    exp = build(validate(raw))
    states = run_states(raw)
    ours, theirs = comparable_controller(exp), dompc_controller(exp)
    rows = []
    for label, xs in (("run states (U0 free)", states), ("U0 binding", box_states(states))):
        t_ours, t_theirs, err = [], [], []
        for _ in range(repeats):  # each controller in its own loop over the states, as it runs
            ours.reset()
            e, to, tt = timed_first_moves(ours, theirs, xs)
            err += e
            t_ours += to
            t_theirs += tt
        med_o, med_t = statistics.median(t_ours), statistics.median(t_theirs)
        rows.append({"kind": kind, "states": f"{label}, {len(xs)}", "ours": med_o,
                     "theirs": med_t, "ratio": med_t / med_o, "err": max(err)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    try:
        import do_mpc  # noqa: F401
    except ImportError:
        print("do-mpc: not installed (pip install -e '.[peers]'); the comparison is not run")
        return
    with threadpool_limits(1):
        rows = [r for kind in ("multistage", "ism_multistage") for r in measure(kind, args.repeats)]
    print(f"{'kind':16s} {'states':26s} {'mmctl step':>12s} {'do-mpc make_step':>17s} "
          f"{'do-mpc/mmctl':>13s} {'max rel |du0|':>14s}")
    for r in rows:
        print(f"{r['kind']:16s} {r['states']:26s} {1e6 * r['ours']:9.1f} us {1e3 * r['theirs']:14.2f} ms "
              f"{r['ratio']:12.1f}x {r['err']:14.1e}")
    worst = min(r["ratio"] for r in rows)
    print(f"slowest ratio {worst:.1f}x (goal >= 10x)")


if __name__ == "__main__":
    main()
