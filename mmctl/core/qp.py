"""Dense QP problem and solution objects, solved with piqp (one fresh solver a solve: dense,
or sparse for structured problems)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import piqp
import scipy.sparse as sp

_STATUS = {
    piqp.PIQP_SOLVED: "solved",
    piqp.PIQP_MAX_ITER_REACHED: "max_iter",
    piqp.PIQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    piqp.PIQP_DUAL_INFEASIBLE: "dual_infeasible",
    piqp.PIQP_NUMERICS: "numerics",
    piqp.PIQP_UNSOLVED: "unsolved",
    piqp.PIQP_INVALID_SETTINGS: "invalid_settings",
}


@dataclass
class QPProblem:
    """min 1/2 v^T P v + c^T v  s.t.  h_l <= G v <= h_u,  x_l <= v <= x_u."""

    P: np.ndarray
    c: np.ndarray
    G: np.ndarray
    h_l: np.ndarray
    h_u: np.ndarray
    x_l: np.ndarray
    x_u: np.ndarray


@dataclass(slots=True)
class QPSolution:
    """Outcome of one solve: ``status`` is ``"solved"`` or the solver's reason for failing."""

    x: np.ndarray
    status: str
    iterations: int
    solve_time: float
    objective: float = float("nan")
    info: dict = field(default_factory=dict)


def solve_qp(problem: QPProblem, settings, sparse: bool = False) -> QPSolution:
    """Solve ``problem`` once with a fresh piqp dense solver (``settings``: eps_abs, eps_rel,
    max_iter and, if it has one that is not None, eps_gap for the duality gap), or its sparse
    solver (``sparse``: for structured problems such as the scenario QPs, whose rows touch one
    scenario each). An empty G (no rows) is passed as none; infinite bounds go to piqp as they are."""
    p = problem
    solver = piqp.SparseSolver() if sparse else piqp.DenseSolver()
    s = solver.settings
    s.eps_abs = settings.eps_abs
    s.eps_rel = settings.eps_rel
    s.max_iter = settings.max_iter
    gap = getattr(settings, "eps_gap", None)
    if gap is not None:
        s.eps_duality_gap_abs = s.eps_duality_gap_rel = gap
    s.verbose = False
    G = p.G if p.G.shape[0] else None
    t0 = time.perf_counter()
    if sparse:
        Pm = sp.csc_matrix(np.triu(p.P))
        Gm = None if G is None else sp.csc_matrix(G)
    else:
        Pm = np.asfortranarray(p.P)
        Gm = None if G is None else np.asfortranarray(G)
    solver.setup(
        Pm, p.c, None, None, Gm, None if G is None else p.h_l, None if G is None else p.h_u,
        p.x_l, p.x_u,
    )
    status = solver.solve()
    elapsed = time.perf_counter() - t0
    res = solver.result
    return QPSolution(
        x=np.array(res.x, copy=True),
        status=_STATUS.get(status, str(status)),
        iterations=int(res.info.iter),
        solve_time=elapsed,
        objective=float(res.info.primal_obj),
        # the multipliers of h_l <= G v and G v <= h_u (>= 0), for callers that need them
        info={"z_l": np.array(res.z_l, copy=True), "z_u": np.array(res.z_u, copy=True)},
    )
