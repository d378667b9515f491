"""mmctl's scenario MPC against do-mpc's robust multi-stage MPC on the paper's four tanks.

The same problem in both (docs/paper-notes.md, "Scenario MPC"): the four plant models A^a
discretised by ZOH at Ts (do-mpc: a discrete-time model whose uncertain parameter takes the N
model indices), the same B, stage cost x_k^T Q x_k + u_k^T R u_k at the samples, terminal cost
x_Np^T Q x_Np (do-mpc's mterm; mmctl's ``terminal: stage``), the box U0 on every move, no
state bounds, robust horizon ``n_robust = 1`` with the four scenarios weighted equally
(mmctl's ``scenario_cost: mean``). do-mpc solves it with IPOPT (tolerances tightened, bounds
not relaxed); mmctl condenses it and uses piqp.
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import replace

import numpy as np
import pytest
from conftest import PAPER_CONFIG

from mmctl.config import read_yaml, validate
from mmctl.core.controller import design
from mmctl.core.discretize import zoh
from mmctl.core.multistage import MultistageMPC
from mmctl.core.simulate import MemoryRecorder
from mmctl.experiment import build

try:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # do-mpc warns about its optional features
        import casadi
        import do_mpc
except ImportError as exc:  # pragma: no cover - the test extra installs it (mmctl[peers])
    pytest.skip(f"do-mpc is not importable ({exc}); pip install -e '.[peers]'",
                allow_module_level=True)

SAMPLES = 20


def peer_config() -> dict:
    """configs/four_tank.yaml with the discrete-time design do-mpc writes."""
    raw = copy.deepcopy(read_yaml(PAPER_CONFIG))
    raw["controller"] = {"kind": "multistage", "scenario_cost": "mean"}
    raw["mpc"].update(cost_discretization="sampled", terminal="stage")
    raw["simulation"]["duration"] = SAMPLES * raw["mpc"]["Ts"]
    return raw


def run_states(raw: dict) -> list[np.ndarray]:
    """The sampled states of an mmctl run of the configuration (one per MPC sample)."""
    rec = MemoryRecorder()
    build(validate(raw)).run(rec)
    return [x for _, x, _ in rec.samples]


def dompc_controller(cfg, st, tol: float = 1e-12):
    """do-mpc's robust multi-stage MPC of the module docstring, built once."""
    N, n, m = cfg.N, cfg.n, cfg.m
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (n, 1))
    u = model.set_variable("_u", "u", (m, 1))
    alpha = model.set_variable("_p", "alpha")
    pairs = [zoh(cfg.A[a], cfg.B, st.Ts) for a in range(N)]

    def select(mats):
        expr = casadi.DM(mats[-1])
        for a in range(N - 2, -1, -1):
            expr = casadi.if_else(alpha == a, casadi.DM(mats[a]), expr)
        return expr

    model.set_rhs("x", select([p[0] for p in pairs]) @ x + select([p[1] for p in pairs]) @ u)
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
    mpc.set_uncertainty_values(alpha=np.arange(N, dtype=float))  # equal scenario weights
    mpc.setup()
    return mpc


def peer_problem():
    """(config, states of the run, mmctl's multistage without state bounds, do-mpc's MPC)."""
    raw = peer_config()
    cfg = validate(raw)
    exp = build(cfg)
    states = run_states(raw)
    N, n = cfg.N, cfg.n
    st = replace(exp.mpc, x_lower=np.full((N, n), -np.inf), x_upper=np.full((N, n), np.inf))
    ours = MultistageMPC(design(exp.model, st), "mean")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = dompc_controller(cfg, st)
    theirs.x0 = states[0].reshape(-1, 1)
    theirs.set_initial_guess()
    return cfg, states, ours, theirs


def test_multistage_gives_do_mpcs_first_move_at_20_states_of_the_paper_run():
    _cfg, states, ours, theirs = peer_problem()
    assert len(states) == SAMPLES
    # the run's states, then four farther out where U0 binds (the QP path, not only the
    # unconstrained solution)
    extra = [2.0 * states[0], 3.0 * states[0], -4.0 * states[0], 6.0 * states[3]]
    errors, statuses = [], []
    for x in [*states, *extra]:
        u_theirs = np.asarray(theirs.make_step(x.reshape(-1, 1))).ravel()
        assert theirs.solver_stats["return_status"] == "Solve_Succeeded"
        step = ours.step(x)
        assert step.status == "solved"
        statuses.append(step.qp_status)
        errors.append(np.linalg.norm(step.u0 - u_theirs) / np.linalg.norm(u_theirs))
    assert max(errors[:SAMPLES]) <= 1e-4, errors  # the requirement: the run's 20 states
    assert max(errors) <= 1e-4, errors
    assert statuses.count("solved") >= 2  # some states went through piqp with U0 binding
    assert statuses.count("unconstrained") >= SAMPLES


def test_the_peer_problem_is_the_multistage_of_the_config():
    """The do-mpc comparison uses the configuration's own weights, boxes and models."""
    raw = peer_config()
    cfg = validate(raw)
    exp = build(cfg)
    st = exp.mpc
    assert st.cost_discretization == "sampled" and st.terminal == "stage"
    assert st.dynamics == "plant" and exp.controller().scenario_cost == "mean"
    assert np.array_equal(st.u0_lower, cfg.u0_lower) and np.array_equal(st.u0_upper, cfg.u0_upper)
    assert np.allclose(cfg.Q, np.eye(4)) and np.allclose(cfg.R, 0.01 * np.eye(2))
