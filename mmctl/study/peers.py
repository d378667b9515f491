"""mmctl's scenario MPC and the same problem in do-mpc (the ``peers`` extra), for the agreement
test (tests/study/test_peers.py), the benchmark (benchmarks/bench_peers.py) and docs/results.md.

The problem (docs/paper-notes.md, "Scenario MPC"): N prediction models x_{k+1} = Ad^a x_k +
Bd^a u_k (the exact ZOH at Ts of A^a, or of the sliding dynamics Abar^a), the stage cost
x_k^T Q x_k + u_k^T R u_k at the samples k = 0..Np-1 and the terminal cost x_Np^T Q x_Np
(mmctl: ``cost_discretization: sampled``, ``terminal: stage``; do-mpc: ``lterm``, ``mterm``),
the box U0 on every move, no state bounds, a scenario tree with robust horizon 1 whose N
scenarios are weighted equally (mmctl: ``scenario_cost: mean``; do-mpc: ``n_robust = 1``,
one uncertain parameter taking the N model indices). do-mpc solves it with IPOPT.
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from mmctl.build import Experiment, build
from mmctl.config import Config, read_yaml, validate
from mmctl.core.discretize import zoh
from mmctl.core.ism import left_inverse, projected_dynamics
from mmctl.core.multistage import MultistageMPC

PAPER = Path(__file__).resolve().parents[2] / "configs" / "four_tank.yaml"  # mmctl/study/peers.py


def peer_config(raw: dict | None = None, kind: str = "multistage", samples: int = 20) -> dict:
    """The configuration (default configs/four_tank.yaml) with the discrete-time design do-mpc
    writes: ``kind`` (multistage or ism_multistage), mean over the scenarios, the sampled cost
    with the stage weight as terminal, ``samples`` MPC samples long."""
    raw = copy.deepcopy(read_yaml(PAPER) if raw is None else raw)
    raw["controller"] = {"kind": kind, "scenario_cost": "mean"}
    raw["mpc"].update(cost_discretization="sampled", terminal="stage")
    raw["simulation"]["duration"] = samples * raw["mpc"]["Ts"]
    return raw


def run_states(raw: dict) -> list[np.ndarray]:
    """The sampled states x(t_k) of an mmctl run of the configuration (in memory)."""
    from mmctl.core.simulate import MemoryRecorder

    rec = MemoryRecorder()
    build(validate(raw)).run(rec)
    return [x for _, x, _ in rec.samples]


def comparable_controller(exp: Experiment) -> MultistageMPC:
    """The experiment's scenario MPC with the state bounds removed (the peer problem has
    none; do-mpc would carry them as nonlinear constraints with its own slacks)."""
    N, n = exp.model.N, exp.model.n
    st = replace(exp.mpc, x_lower=np.full((N, n), -np.inf), x_upper=np.full((N, n), np.inf))
    from mmctl.core.controller import design

    return MultistageMPC(design(exp.model, st), exp.config.cfg.controller.scenario_cost)


def prediction_models(exp: Experiment) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of every model as mmctl predicts with them, in x coordinates: the exact ZOH
    at Ts of A^a (``multistage``) or of Abar^a (``ism_multistage``)."""

    cfg: Config = exp.config
    A = cfg.A if exp.mpc.dynamics == "plant" else projected_dynamics(cfg.A, cfg.B,
                                                                     left_inverse(cfg.B))
    pairs = [zoh(A[a], cfg.B, exp.mpc.Ts) for a in range(cfg.N)]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def dompc_controller(exp: Experiment, tol: float = 1e-12):
    """do-mpc's robust multi-stage MPC of the module docstring, set up once (do-mpc and casadi
    are imported here: ``pip install -e '.[peers]'``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # do-mpc warns about its optional features
        import casadi
        import do_mpc

    st = exp.mpc
    N, n, m = exp.model.N, exp.model.n, exp.model.m
    if not (np.allclose(st.Q, st.Q[0]) and np.allclose(st.R, st.R[0])):
        raise ValueError("the do-mpc problem takes one Q and one R for every model")
    Ad, Bd = prediction_models(exp)
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (n, 1))
    u = model.set_variable("_u", "u", (m, 1))
    alpha = model.set_variable("_p", "alpha")

    def select(mats: np.ndarray):
        expr = casadi.DM(mats[-1])
        for a in range(N - 2, -1, -1):
            expr = casadi.if_else(alpha == a, casadi.DM(mats[a]), expr)
        return expr

    model.set_rhs("x", select(Ad) @ x + select(Bd) @ u)
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = st.Np
    mpc.settings.t_step = st.Ts
    mpc.settings.n_robust = 1
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {
        "ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": tol,
        "ipopt.bound_relax_factor": 0.0,  # IPOPT relaxes bounds by 1e-8 by default
    }
    Q, R = casadi.DM(st.Q[0]), casadi.DM(st.R[0])
    mpc.set_objective(lterm=casadi.bilin(Q, x, x) + casadi.bilin(R, u, u),
                      mterm=casadi.bilin(Q, x, x))
    mpc.set_rterm(u=0.0)
    mpc.bounds["lower", "_u", "u"] = st.u0_lower
    mpc.bounds["upper", "_u", "u"] = st.u0_upper
    mpc.set_uncertainty_values(alpha=np.arange(N, dtype=float))  # N equally weighted scenarios
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mpc.setup()
    mpc.x0 = np.zeros((n, 1))
    mpc.set_initial_guess()  # then each make_step starts from the previous solution
    return mpc


def dompc_first_move(mpc, x: np.ndarray) -> np.ndarray:
    """do-mpc's first move at x (make_step), checked to have converged."""
    u = np.asarray(mpc.make_step(np.asarray(x, dtype=float).reshape(-1, 1))).ravel()
    status = mpc.solver_stats["return_status"]
    if status != "Solve_Succeeded":
        raise RuntimeError(f"IPOPT in do-mpc ended {status}")
    return u


def box_states(states: list[np.ndarray]) -> list[np.ndarray]:
    """States farther out than the run's, where U0 binds (the QP path of the scenario MPC)."""
    return [2.0 * states[0], 3.0 * states[0], -4.0 * states[0], 6.0 * states[3]]


def timed_first_moves(ours, theirs, states: list[np.ndarray]
                      ) -> tuple[list[float], list[float], list[float]]:
    """mmctl's controller ``ours`` and do-mpc's ``theirs`` at ``states``, each in its own loop
    over them (as each runs): (relative first-move errors |u - u_do-mpc| / |u_do-mpc|, mmctl's
    times per step, do-mpc's times per make_step), times in seconds."""
    import time

    u_ours, t_ours, t_theirs, err = [], [], [], []
    for x in states:
        t0 = time.perf_counter()
        u_ours.append(ours.step(x).u0)
        t_ours.append(time.perf_counter() - t0)
    for x, u in zip(states, u_ours, strict=True):
        t0 = time.perf_counter()
        u_theirs = dompc_first_move(theirs, x)
        t_theirs.append(time.perf_counter() - t0)
        err.append(float(np.linalg.norm(u - u_theirs) / np.linalg.norm(u_theirs)))
    return err, t_ours, t_theirs
