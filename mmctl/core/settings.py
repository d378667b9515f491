"""The settings of the controller and of the simulation: the one definition of every setting
(the configuration's sections take their keys, defaults and choices from these classes).
numpy only, so that reading and validating a configuration stays light."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from mmctl.core.ism import ISMLaw

Formulation = Literal["reduced", "full"]
CostDiscretization = Literal["exact", "paper", "sampled"]
Terminal = Literal["care", "dare", "stage"]

#: the sliding mode counts as lost when max |s_i| exceeds this many times 2 beta_max tau (the
#: ISM keeps ||s|| <= 2 beta_max tau, see docs/paper-notes.md)
SLIDING_LOSS_FACTOR = 10.0
#: :func:`sliding_loss_threshold` as the status messages write it
SLIDING_LOSS_RULE = f"{SLIDING_LOSS_FACTOR:g} x 2 beta_max tau"


def sliding_loss_threshold(ism: ISMLaw, tau: float) -> float:
    """max |s_i| above which the sliding mode counts as lost (:data:`SLIDING_LOSS_RULE`).

    Parameters
    ----------
    ism
        The ISM law (its ``enabled`` and ``beta_max``).
    tau
        The fine step (s).

    Returns
    -------
    float
        SLIDING_LOSS_FACTOR x 2 beta_max tau; inf without an ISM.
    """
    return SLIDING_LOSS_FACTOR * 2.0 * float(ism.beta_max) * tau if ism.enabled else np.inf


@dataclass(frozen=True)
class MPCSettings:
    """Design parameters of the min-max MPC.

    This class is the one definition of these settings: the configuration's ``mpc:`` keys of
    the same names take their defaults from here (a new field needs a config key of its name
    or to be listed as derived there; the tests check it).

    Attributes
    ----------
    Np, Ts
        Horizon and sampling time (s).
    Q, R
        (N, n, n) and (N, m, m) weights Q^alpha, R^alpha of (13).
    x_lower, x_upper
        (N, n) per-model state boxes X^alpha (may hold +-inf).
    u0_lower, u0_upper
        (m,) box U0 of the MPC input (25b).
    cost_discretization
        ``"exact"`` (Van Loan ZOH equivalent of (13)), ``"paper"`` (Ts * Gamma of (24)) or
        ``"sampled"`` (the discrete-time design: sum_{k=0}^{Np-1} x_k^T Q x_k + u_k^T R u_k at
        the samples, no Ts factor, as a discrete-time MPC such as do-mpc's writes it;
        docs/paper-notes.md, "The discrete-time design mode").
    terminal
        ``"care"`` (the paper: continuous ARE of (Abar, B, Qbar, R)), ``"dare"`` (discrete ARE
        of the discretised stage cost, whichever ``cost_discretization`` gives) or ``"stage"``
        (P = the state block Qd of the discrete stage weight, one more stage with zero input:
        with ``sampled`` this is Q^alpha itself, do-mpc's usual ``mterm``).
    formulation
        ``"reduced"`` ((n-m)N+m states, the paper) or ``"full"`` (nN states).
    dynamics
        ``"sliding"``: predict with the sliding-mode dynamics Abar^alpha of (8) and the cost
        (13) (the paper: an ISM removes the matched terms). ``"plant"``: predict with A^alpha
        itself and the plain cost x^T Q x + u^T R u (a baseline without ISM; full form only,
        since the reduction needs B+ Abar = 0).
    slack_penalty, slack_quadratic
        l1 and quadratic weights of the state-constraint slacks (exact penalty when the l1
        weight exceeds the constraint multipliers).
    slack_tol
        A sample whose largest slack exceeds this (state units) is reported ``softened``.
    mu_tol
        Relative duality-gap tolerance of (27).
    soft_constraints
        False makes the state constraints hard (the slacks are fixed at 0): the QP can then be
        infeasible and the fallback ladder takes over.
    qp_max_iter, qp_retry, qp_retry_max_iter
        piqp iteration limit; whether a failed solve is retried once with a fresh solver,
        looser tolerances and ``qp_retry_max_iter`` iterations (the first rung of the ladder).
    """

    Np: int
    Ts: float
    Q: np.ndarray
    R: np.ndarray
    x_lower: np.ndarray
    x_upper: np.ndarray
    u0_lower: np.ndarray
    u0_upper: np.ndarray
    cost_discretization: CostDiscretization = "exact"
    terminal: Terminal = "care"
    formulation: Formulation = "reduced"
    dynamics: Literal["sliding", "plant"] = "sliding"
    slack_penalty: float = 1e4
    slack_quadratic: float = 1.0
    slack_tol: float = 1e-7
    mu_tol: float = 1e-10
    mu_max_iter: int = 50
    soft_constraints: bool = True
    qp_max_iter: int = 200
    qp_retry: bool = True
    qp_retry_max_iter: int = 2000


@dataclass(frozen=True)
class RegulationSettings:
    """What counts as regulating, for the run status and the regulation metrics
    (docs/status.md); the configuration's ``simulation.regulation`` keys.

    Attributes
    ----------
    fraction
        The run is ``not_regulated`` (status ``degraded``) when ||x(T)|| > fraction ||x0||
        at the end of the run.
    settle
        ``settling_time`` is the first time after which ||x|| stays at or below
        settle ||x0|| up to the end of the run (checked at every fine step).
    box_tol
        The state leaves its box (``state_constraints_violated``, status ``degraded``) when,
        at some fine step, a component is outside the active model's box by more than this
        (state units) beyond what x0 itself violated that model's box by.
    """

    fraction: float = 0.5
    settle: float = 0.05
    box_tol: float = 1e-6


@dataclass(frozen=True)
class SimulationSettings:
    """Duration (s), fine step tau_i (s), recording stride and sampling time Ts (s).

    The one definition of these settings: the configuration's ``simulation:`` keys of the same
    names take their defaults from here (Ts is the MPC's; ``regulation`` is the section
    ``simulation.regulation``)."""

    duration: float
    step: float
    Ts: float
    record_every: int = 1
    divergence_bound: float = 1e6
    regulation: RegulationSettings = RegulationSettings()

    @property
    def steps_per_sample(self) -> int:
        return round(self.Ts / self.step)

    @property
    def total_steps(self) -> int:
        return round(self.duration / self.step)
