"""The derived values ``mmctl info`` prints: :class:`Diagnostics` (what :func:`~mmctl.diagnostics.diagnose`
returns) and its parts, the nonlinear plant (:class:`TankInfo`), the uncertainty
(:class:`UncertaintyInfo`) and the unstable modes against x0 (:class:`ModeCheck`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mmctl.core.models import NonlinearFourTank
from mmctl.diagnostics.findings import Finding

if TYPE_CHECKING:
    from mmctl.config import Config

@dataclass
class TankInfo:
    """The nonlinear four-tank plant around its reference point."""

    reference: int
    reference_levels: str
    h_ref: np.ndarray
    q_ref: np.ndarray
    q_max: np.ndarray
    drift_matched: np.ndarray
    drift_unmatched_norm: float


@dataclass
class UncertaintyInfo:
    """What the configuration adds to the paper's setting (docs/paper-notes.md, Uncertainty).

    ``phi_state_gain``: max over sampled (t, x) of ||phi(t, x) - phi(t, 0)|| / ||x|| (None
    when phi does not use the state); ``prop2_gain_true``: ||B+|| max||A_true^a|| + gamma of the
    simulated models (None without mismatch); ``switch_times``/``switch_models`` (1-based)
    the schedule drawn from the seed (None without switching.random).
    """

    seed: int | None
    random_elements: list[str]
    gamma: float
    state_dependent: bool
    phi_state_gain: float | None
    unmatched: list[str]
    unmatched_state_dependent: bool
    noise: object | None  # core.uncertainty.NoiseSpec
    noise_std: np.ndarray | None  # stationary std of each component
    switch_times: np.ndarray | None
    switch_models: np.ndarray | None
    mismatch_source: str | None
    mismatch_relative: np.ndarray | None
    prop2_gain_true: float | None


@dataclass(frozen=True)
class ModeCheck:
    """One unstable mode of the dynamics the loop meets, against x0 (``x0-unrecoverable``).

    ``model`` is 1-based; ``view`` is ``plant`` (A^a, or A_true^a, with the inputs the run
    applies) or ``sliding`` (Abar^a of (8) with U0: the ISM holds s = 0); ``dynamics`` and
    ``inputs`` name them in messages; ``coordinate`` = |w^T x0|, ``authority`` what the inputs
    can push the mode back with on x0's side (max -sign(w^T x0) w^T B u; a complex pair:
    max |w^T B u|), ``radius`` = authority / Re(lambda); ``recoverable`` =
    :meth:`mmctl.core.modes.UnstableMode.recoverable_from`.
    """

    model: int
    view: str
    dynamics: str
    inputs: str
    eigenvalue: complex
    coordinate: float
    authority: float
    radius: float
    recoverable: bool
    active_from: float | None  # first time the schedule activates the model (None: never)


@dataclass
class Diagnostics:
    """Derived values of a configuration and the findings of the linter.

    Model indices in lists are 0-based (model a + 1 in the paper's numbering); ``x0_outside``
    holds 1-based state components, as ``mmctl info`` prints them.
    """

    name: str
    n: int
    m: int
    N: int
    full_dim: int
    reduced_dim: int
    controller_kind: str
    ism_enabled: bool  # ism.enabled
    ism_active: bool  # ism.enabled and an ism_* controller
    gain: float
    offset: float
    beta_max: float
    gamma: float
    delta: float
    B_singular_values: np.ndarray
    B_condition: float
    Bplus_norm: float
    max_A_norm: float
    max_BplusA_norm: float  # max_a ||B+ A^a||
    prop2_gain: float  # max_a ||B+ A^a|| + gamma: the bound the proof uses (decides)
    prop2_gain_paper: float  # ||B+|| max_a ||A^a|| + gamma: the paper's bound (>= prop2_gain)
    norm_x0: float
    beta_x0: float  # gain |x0| + offset (uncapped)
    beta_required_x0: float  # prop2_gain |x0| + delta
    prop2_region: tuple[float, float] | None  # |x| in (lo, hi) where beta(x) > g|x| + delta
    prop2_at_zero: bool  # min(offset, beta_max) >= delta (prop2_zero is not "fails")
    prop2_zero: str  # prop2_zero_verdict(): "holds", "equality" or "fails"
    sup_phi: float | None
    phi_horizon: float | None
    u_lower: np.ndarray
    u_upper: np.ndarray
    u0_lower: np.ndarray
    u0_upper: np.ndarray
    u0_source: str
    u0_key: str
    u0_plus_beta_inside_u: bool
    x0_outside: list[list[int]]
    time_constants: list[np.ndarray] | None
    eigenvalues: list[np.ndarray] | None
    tank: TankInfo | None
    Ts: float
    step: float
    steps_per_sample: int
    total_steps: int
    samples: int
    same_dynamics: bool
    design_ok: bool
    findings: list[Finding] = field(default_factory=list)
    uncertainty: UncertaintyInfo | None = None
    mode_checks: list[ModeCheck] = field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        """The findings of severity ``error`` (``mmctl run`` would refuse the configuration)."""
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        """The findings of severity ``warning`` (it runs, an assumption does not hold)."""
        return [f for f in self.findings if f.severity == "warning"]

    @property
    def prop2_at_x0(self) -> bool:
        """beta(x0) > prop2_gain |x0| + delta, cap included (Proposition 2 holds at x0).

        With a finite cap it never holds for every x: only for |x| < (beta_max - delta) / gain.
        """
        if self.norm_x0 == 0:
            return self.prop2_at_zero
        r = self.prop2_region
        return r is not None and r[0] < self.norm_x0 < r[1]


def plant_info(cfg: Config) -> tuple[list[np.ndarray] | None, list[np.ndarray] | None,
                                     TankInfo | None]:
    """What ``info`` prints of the plant.

    Parameters
    ----------
    cfg : Config
        The validated configuration.

    Returns
    -------
    time_constants : list of ndarray or None
        Per operating point of the four-tank plant, its time constants [s] (None otherwise).
    eigenvalues : list of ndarray or None
        Per model of a linear plant, the eigenvalues of A^a (None for the four-tank plant).
    tank : TankInfo or None
        The nonlinear plant around its reference point (None when the plant is linear).
    """
    c = cfg.cfg
    tcs = cfg.plant_kind.time_constants(cfg.plant_spec)  # the plant kind's, if it has them
    eigs = None if tcs is not None else [np.linalg.eigvals(Ai) for Ai in cfg.A]
    tank = None
    if isinstance(cfg.simulated_plant, NonlinearFourTank):
        tk = cfg.simulated_plant
        matched, unmatched = tk.drift()
        tank = TankInfo(c.plant.reference, c.plant.reference_levels or "table", tk.h_ref,
                        tk.q_ref, tk.q_max, matched, float(np.linalg.norm(unmatched)))
    return tcs, eigs, tank


def info_record(cfg: Config, d: Diagnostics) -> dict:
    """The machine-readable derived values of ``mmctl info --json`` and :func:`mmctl.info`.

    Parameters
    ----------
    cfg : Config
        The validated configuration.
    d : Diagnostics
        Its :func:`~mmctl.diagnostics.diagnose`.

    Returns
    -------
    dict
        Plain values (lists, floats, strings): ``name``, ``plant_kind``, ``n``, ``m``, ``N``;
        ``states`` and ``inputs`` (``[{name, unit}]``); ``models``, one per model: ``name``,
        ``x_op``, ``u_op`` (the point it linearises the plant at, absolute, in the plant's own
        units), ``A``, ``B`` (deviation variables x - x_op, u - u_op: x' = A x + B u),
        ``residual`` (||f(x_op, u_op)||_2, state unit per s); ``prop2_gain``, ``design_ok``
        and ``findings`` (``[{code, key, message, severity}]``, what ``validate`` prints).
    """
    spec = cfg.plant_spec
    points = cfg.plant_kind.operating_points(spec)
    models = [{"name": str(p["name"]), "x_op": np.asarray(p["x_op"], float).tolist(),
               "u_op": np.asarray(p["u_op"], float).tolist(), "A": cfg.A[a].tolist(),
               "B": cfg.B.tolist(), "residual": float(p["residual"])}
              for a, p in enumerate(points)]
    return {
        "name": cfg.name, "plant_kind": spec.kind, "n": cfg.n, "m": cfg.m, "N": cfg.N,
        "states": spec.states(), "inputs": spec.inputs(), "models": models,
        "prop2_gain": float(d.prop2_gain), "design_ok": bool(d.design_ok),
        "findings": [{"code": f.code, "key": f.key, "message": f.message,
                      "severity": f.severity} for f in d.findings],
    }
