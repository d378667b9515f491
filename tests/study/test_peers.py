"""mmctl's scenario MPC against do-mpc's robust multi-stage MPC on the paper's four tanks.

The same problem in both (mmctl/study/peers.py, docs/paper-notes.md "Scenario MPC"): the four
plant models A^a discretised by ZOH at Ts (do-mpc: a discrete-time model whose uncertain
parameter takes the N model indices), the same B, stage cost x_k^T Q x_k + u_k^T R u_k at the
samples, terminal cost x_Np^T Q x_Np (do-mpc's mterm; mmctl's ``terminal: stage``), the box U0
on every move, no state bounds, robust horizon ``n_robust = 1`` with the four scenarios
weighted equally (mmctl's ``scenario_cost: mean``). do-mpc solves it with IPOPT (tolerance
1e-12, bounds not relaxed); mmctl condenses it and uses piqp. do-mpc is built once and
solves every state.
"""


from __future__ import annotations

import numpy as np

from mmctl.build import build
from mmctl.config import validate
from mmctl.study.peers import (
    box_states,
    comparable_controller,
    dompc_controller,
    dompc_first_move,
    peer_config,
    run_states,
)

SAMPLES = 20


def agreement(kind: str) -> tuple[list[float], list[str]]:
    """Relative first-move errors |u_mmctl - u_do-mpc| / |u_do-mpc| at the run's SAMPLES
    states, then at box_states (where U0 binds), and mmctl's qp_status at each."""
    raw = peer_config(kind=kind, samples=SAMPLES)
    exp = build(validate(raw))
    states = run_states(raw)
    assert len(states) == SAMPLES
    ours, theirs = comparable_controller(exp), dompc_controller(exp)
    errors, statuses = [], []
    for x in [*states, *box_states(states)]:
        u_theirs = dompc_first_move(theirs, x)
        step = ours.step(x)
        assert step.status == "solved"
        statuses.append(step.qp_status)
        errors.append(float(np.linalg.norm(step.u0 - u_theirs) / np.linalg.norm(u_theirs)))
    return errors, statuses


def test_multistage_gives_do_mpcs_first_move_at_20_states_of_the_paper_run():
    errors, statuses = agreement("multistage")
    assert max(errors[:SAMPLES]) <= 1e-4, errors  # the requirement: the run's 20 states
    assert max(errors) <= 1e-4, errors
    assert statuses[SAMPLES:].count("solved") >= 2  # piqp with U0 binding, not only U°


def test_ism_multistage_gives_do_mpcs_first_move_on_the_sliding_models():
    """The same with the sliding dynamics Abar^a: mmctl predicts in the reduced coordinates
    (17)-(22), do-mpc with Abar^a in x; the first moves agree."""
    errors, _ = agreement("ism_multistage")
    assert max(errors) <= 1e-4, errors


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
    ctrl = comparable_controller(exp)
    assert np.all(np.isinf(ctrl.constraints.lower)) and np.all(np.isinf(ctrl.constraints.upper))
