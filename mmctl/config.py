"""Configuration: YAML loading, ``--set`` overrides, schema and consistency checks.

Loading never executes anything: YAML is read with ``yaml.safe_load`` and disturbance
expressions go through :mod:`mmctl.core.disturbance`'s whitelist. Every problem is reported
as a :class:`~mmctl.errors.ConfigError` naming the dotted key. This module imports the core
(numpy, scipy, piqp: the settings dataclasses it maps onto) but neither h5py nor matplotlib.

Each setting is defined once: a section that configures a core object (:class:`MPCCfg`,
:class:`SimulationCfg`, :class:`ISMCfg`, :class:`PlantCfg`, :class:`OperatingPointCfg`) is a
:class:`CoreSection` that names its core dataclass, takes its defaults from it
(:func:`core_defaults`) and builds it with :meth:`CoreSection.to_core`, which copies the fields
shared by name and requires the few ``derived`` ones (arrays computed by :class:`Config`, or
what :func:`mmctl.experiment.build` decides from the controller kind). The section's keys the
core does not take are listed as ``config_only``; tests/test_settings.py checks that every
field of the core dataclass has a source and that shared defaults agree.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, get_args

import numpy as np
import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from mmctl.core.disturbance import parse_expression
from mmctl.core.ism import ISMLaw
from mmctl.core.models import Dimensions, FourTankParameters, OperatingPoint
from mmctl.core.settings import (
    CostDiscretization,
    MPCSettings,
    RegulationSettings,
    SimulationSettings,
    Terminal,
)
from mmctl.core.uncertainty import (
    MAX_SWITCHES,
    Mismatch,
    NoiseKind,
    NoiseSpec,
    RandomSwitching,
    perturbed_models,
    random_schedule,
    relative_norms,
    stream,
)
from mmctl.errors import ConfigError, ExpressionError

MAX_STATES = 200
MAX_MODELS = 256
MAX_HORIZON = 200  # mpc.Np: at 1000 a run needed 2.4 GB and 75 s per sample
MAX_FINE_STEPS = 2_000_000_000
# n * N * Np: the rows of the stacked predictions of all models; with m <= n the condensed
# design holds about 8 * N * (Np n) * (Np m) bytes, which this keeps under ~1 GB
MAX_PREDICTION_ROWS = 20_000
# the scenario kinds' decision variables m + N m (Np - 1): dense matrices of them (~72 MB each)
MAX_SCENARIO_VARIABLES = 3_000
MAX_TRACE_BYTES = 20 * 10**9  # refused beyond this (or the free disk) unless --force
TRACE_KEYS = "simulation.duration, simulation.step, simulation.record_every"

def _no_bool(v: Any) -> Any:
    if isinstance(v, bool):  # pydantic's lax mode would read true as 1
        raise ValueError("an integer (not true/false)")
    return v


Int = Annotated[int, BeforeValidator(_no_bool)]
MAX_SEED = 2**64 - 1


def _seed(v: Any) -> Any:
    """A seed numpy's ``default_rng`` accepts and a trace attribute can hold: 0..2**64 - 1."""
    if isinstance(v, int) and not isinstance(v, bool):
        if not 0 <= v <= MAX_SEED:
            raise ValueError("a seed in 0..2**64 - 1 (numpy's default_rng takes no negative "
                             "seed; the trace stores it as a 64-bit integer)")
        try:
            np.random.default_rng(v)
        except (ValueError, TypeError, OverflowError) as exc:
            raise ValueError(f"a seed numpy's default_rng accepts ({exc})") from None
    return v


Seed = Annotated[Int, AfterValidator(_seed)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


def core_defaults(cls: type) -> dict[str, Any]:
    """name -> default of each field of the core dataclass ``cls`` that has one (the defaults
    of the config keys of the same name: written once, in the core)."""
    return {f.name: f.default for f in dataclasses.fields(cls)
            if f.default is not dataclasses.MISSING}


class CoreSection(_Strict):
    """A section that configures one core dataclass, ``core``.

    Every field of ``core`` is either a key of this section of the same name (copied as it is,
    a list as a tuple) or one of ``derived`` (name -> where its value comes from, passed to
    :meth:`to_core`); every key of this section is either a field of ``core`` or one of
    ``config_only`` (name -> why the core does not take it).
    """

    core: ClassVar[type]
    derived: ClassVar[dict[str, str]] = {}
    config_only: ClassVar[dict[str, str]] = {}

    def to_core(self, **values: Any) -> Any:
        """``core`` built from the fields shared by name and ``values``: every derived field,
        and any shared one whose value the caller decides instead (e.g. mpc.formulation forced
        to full)."""
        names = [f.name for f in dataclasses.fields(self.core)]
        missing = [k for k in self.derived if k not in values]
        unknown = [k for k in values if k not in names]
        if missing or unknown:
            raise TypeError(f"{type(self).__name__}.to_core: derived fields missing {missing}, "
                            f"not fields of {self.core.__name__} {unknown}")
        shared = {k: _frozen(getattr(self, k)) for k in names if k not in values}
        return self.core(**shared, **values)


def _frozen(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


class OperatingPointCfg(CoreSection):
    """One row of Table I."""

    core: ClassVar[type] = OperatingPoint

    h_lin: list[Finite] = Field(min_length=2, max_length=2, description=(
        "Levels of tanks 1 and 2 (m) at which Table I linearises the plant."))
    q_lin: list[Finite] = Field(min_length=2, max_length=2, description=(
        "Pump flows of the linearisation (`plant.flow_unit`), Table I."))
    h_s: list[Positive] = Field(min_length=4, max_length=4, description=(
        "Steady-state levels of the four tanks (m): they give the model's A (Section IV)."))
    q_s: list[Finite] = Field(min_length=2, max_length=2, description=(
        "Steady-state pump flows (`plant.flow_unit`); with `plant.simulate: nonlinear`, "
        "u = q - q_s around the reference row."))


class MismatchCfg(CoreSection):
    """plant.mismatch: the simulated A^a are perturbed by a seeded E^a, ||E^a|| = relative ||A^a||."""

    core: ClassVar[type] = Mismatch

    relative: NonNeg = Field(description=(
        "eps: each simulated model is A^a + E^a with a seeded E^a, ||E^a||_2 = eps ||A^a||_2 "
        "(B unchanged). Needs `seed`."))


class PlantCfg(CoreSection):
    """The plant; for four_tank its physical parameters are a :class:`FourTankParameters`."""

    core: ClassVar[type] = FourTankParameters
    derived: ClassVar[dict[str, str]] = {
        "gamma_a": "plant.gamma[0]", "gamma_b": "plant.gamma[1]",
        "flow_scale": "plant.flow_unit (1/3600 for m3/h, 1 for m3/s)",
    }
    config_only: ClassVar[dict[str, str]] = {
        "kind": "which plant", "A": "linear: Config.A", "B": "linear: Config.B",
        "gamma": "gamma_a, gamma_b", "flow_unit": "flow_scale",
        "operating_points": "four_tank: OperatingPointCfg, then Config.A, Config.B",
        "simulate": "Config.tank", "reference": "Config.tank and the schedule",
        "reference_levels": "Config.tank", "q_max": "Config.tank",
        "mismatch": "Config.A_true (the simulated models; core.uncertainty.perturbed_models)",
        "true_A": "Config.A_true (the simulated models, given)",
    }

    kind: Literal["linear", "four_tank"] = Field(description=(
        "`linear`: the multi-model is given by `plant.A`, `plant.B`; `four_tank`: built from "
        "the physical parameters and `plant.operating_points` (Section IV)."))
    # linear
    A: Any = Field(default=None, json_schema_extra={"doc_type": "list of N n x n matrices"},
                   description="linear: the models A^1..A^N of the multi-model (3).")
    B: Any = Field(default=None, json_schema_extra={"doc_type": "n x m matrix"},
                   description=("linear: the input matrix B, of full column rank (Assumption "
                                "A3; checked by the `b-*` findings)."))
    # four_tank
    S: Positive | None = Field(default=None, description=(
        "four_tank: cross section of every tank, m^2."))
    a: list[Positive] | None = Field(default=None, min_length=4, max_length=4, description=(
        "four_tank: discharge areas a_1..a_4, m^2."))
    g: Positive = Field(default=9.81, description="four_tank: gravity, m/s^2.")
    gamma: list[Annotated[float, Field(gt=0, lt=1)]] | None = Field(
        default=None, min_length=2, max_length=2, description=(
            "four_tank: [gamma_a, gamma_b], the ratios of the three-way valves of pumps a "
            "and b.")
    )
    flow_unit: Literal["m3/h", "m3/s"] = Field(default="m3/h", description=(
        "four_tank: the unit of the flows (the input unit); m3/h is the reading under which "
        "the paper's numbers are consistent (docs/paper-notes.md)."))
    operating_points: list[OperatingPointCfg] | None = Field(
        default=None, min_length=1, description=(
            "four_tank: the rows of Table I, one model each (N rows give N models)."))
    # what the closed loop integrates: the multi-model itself, or (four_tank) the physical tanks
    simulate: Literal["linear", "nonlinear"] = Field(default="linear", description=(
        "What the closed loop integrates: `linear` the multi-model itself; `nonlinear` "
        "(four_tank only) the tank equations S h' = -a sqrt(2 g h) + inflow, pumps saturated "
        "to [0, `q_max`], levels >= 0, while the controller keeps the linear models; then "
        "`plant.reference` and `plant.q_max` are required and `switching` is not allowed."))
    reference: Int | None = Field(default=None, ge=1, description=(
        "nonlinear: the operating point (1-based row of `plant.operating_points`) around "
        "which x = h - h_ref and u = q - q_s."))
    reference_levels: Literal["table", "equilibrium"] | None = Field(
        default=None, description=(
            "nonlinear: h_ref is the row's printed levels (`table`, also when absent) or the "
            "levels at which q_s holds the tanks at rest (`equilibrium`)."))
    q_max: list[Positive] | None = Field(default=None, min_length=2, max_length=2, description=(
        "nonlinear: the limits of the two pumps (`plant.flow_unit`)."))
    # the simulated models differ from the controller's: a seeded perturbation, or given
    mismatch: MismatchCfg | None = Field(default=None, description=(
        "The simulated models differ from the controller's by a seeded perturbation; not with "
        "`plant.simulate: nonlinear`."))
    true_A: Any = Field(default=None, json_schema_extra={"doc_type": "list of N n x n matrices"},
                        description=("The simulated models, given (instead of "
                                     "`plant.mismatch`); the controller keeps `plant.A`. Not "
                                     "with `plant.simulate: nonlinear`."))


_NOISE = core_defaults(NoiseSpec)


class NoiseCfg(CoreSection):
    """disturbance.noise: a :class:`NoiseSpec` (std and amplitude: one number for every
    component or a list of m; which keys a kind takes is checked in :class:`Config`)."""

    core: ClassVar[type] = NoiseSpec

    kind: NoiseKind = Field(description=(
        "`white` (N(0, std^2) per fine step; takes `std`), `band_limited` (a first-order "
        "low-pass of cutoff `bandwidth` Hz with stationary std `std`) or `random_steps` "
        "(uniform in [-amplitude, amplitude], held for `dwell` s). Needs `seed`."))
    std: Any = Field(default=_NOISE["std"],  # a positive number or a list of m (checked in Config)
                     json_schema_extra={"doc_type": "number > 0 or list of m"},
                     description="white, band_limited: standard deviation, input unit.")
    amplitude: Any = Field(default=_NOISE["amplitude"],
                           json_schema_extra={"doc_type": "number > 0 or list of m"},
                           description="random_steps: half-width of the values, input unit.")
    bandwidth: Positive | None = Field(default=_NOISE["bandwidth"], description=(
        "band_limited: cutoff (-3 dB) frequency of the low-pass, Hz."))
    dwell: Positive | None = Field(default=_NOISE["dwell"], description=(
        "random_steps: hold time of each value, s."))
    clip_to_delta: bool = Field(default=_NOISE["clip_to_delta"], description=(
        "Clip the applied phi (expression plus noise) radially to ||phi|| <= gamma ||x|| + "
        "delta (Assumption A2) at every fine step."))


class DisturbanceCfg(_Strict):
    expr: list[str] = Field(default_factory=list, description=(
        "The matched disturbance phi(t, x): m expressions in `t` (s), the state `x1`..`xn` "
        "(1-based) and `norm(x)` (||x||_2): numbers, `pi`, `e`, `+ - * / **`, `sin cos tan exp "
        "log sqrt abs tanh`; parsed, never evaluated as Python. Expressions in t alone are "
        "precomputed (vectorised); those in the state run at every fine step in the kernel "
        "(a stack program, docs/paper-notes.md \"Uncertainty\"). Empty: no disturbance."))
    gamma: NonNeg = Field(default=0.0, description=(
        "gamma of the bound ||phi|| <= gamma ||x|| + delta of Assumption A2: used by "
        "`validate` and `info`, by the run's `a2_margin` and by `noise.clip_to_delta`."))
    delta: NonNeg = Field(default=0.0, description="delta of the bound of Assumption A2.")
    unmatched: list[str] = Field(default_factory=list, description=(
        "n expressions (the same language) of an unmatched d(t, x): x' = Ax + B(u + phi) + d, "
        "state unit per s (four_tank: m/s of the level deviations); recorded as the trace's "
        "`d`."))
    noise: NoiseCfg | None = Field(default=None, description=(
        "Seeded noise added to phi at every fine step."))


_RANDOM_SWITCHING = core_defaults(RandomSwitching)


class RandomSwitchingCfg(CoreSection):
    """switching.random: a :class:`RandomSwitching`, drawn when the configuration is built."""

    core: ClassVar[type] = RandomSwitching

    dwell: list[Positive] = Field(min_length=2, max_length=2, description=(
        "[min, max] (s): each dwell time is uniform in it."))
    models: list[Int] | None = Field(default=_RANDOM_SWITCHING["models"], min_length=2,
                                     description=(
        "The models switched among (1-based, distinct); absent: all N. The next model is "
        "uniform among them without the current one."))
    first: Int | None = Field(default=_RANDOM_SWITCHING["first"], description=(
        "The model active from t = 0 (1-based); absent: the first of `models`."))


class SwitchingCfg(_Strict):
    times: list[NonNeg] | None = Field(default=None, min_length=1, description=(
        "alpha(t) = `models[i]` from `times[i]` (s). No `switching` section: model 1 "
        "throughout."))
    models: list[Int] | None = Field(default=None, min_length=1, description=(
        "The model (1-based) active from each of `times`."))
    random: RandomSwitchingCfg | None = Field(default=None, description=(
        "A random switching signal instead of `times`/`models`, drawn from `seed` when the "
        "configuration is validated (its times and models are in summary.json)."))


class ISMCfg(CoreSection):
    """beta(x) = min(gain ||x|| + offset, beta_max). With ``enabled`` (the default when the
    section is given) gain, offset and beta_max are required (checked in :class:`Config`, which
    names the key); disabled, the missing ones are 0 (no ISM: beta = 0, U0 not shrunk).
    No ``ism:`` section at all means ``enabled: false``."""

    core: ClassVar[type] = ISMLaw
    derived: ClassVar[dict[str, str]] = {"Bplus": "left inverse of Config.B"}

    enabled: bool = Field(default=core_defaults(ISMLaw)["enabled"], description=(
        "The ISM is on (the default when the section is given): `gain`, `offset` and "
        "`beta_max` are then required; `enabled: false` needs none of them. No `ism:` section "
        "at all means `enabled: false` (beta = 0, U0 not shrunk), and `controller.kind` must "
        "then be one without ISM (`minmax`, `nominal`, `multistage`): an `ism_*` kind without "
        "the section is a config error naming `ism`."))
    gain: NonNeg | None = Field(default=None, description=(
        "The gain of beta(x) = min(gain ||x|| + offset, beta_max) in the ISM law (5)-(6); "
        "Proposition 2 asks for at least max||B+ A^a|| + gamma, the bound its proof uses (at "
        "most the paper's ||B+|| max||A^a|| + gamma; finding `ism-gain`)."))
    offset: NonNeg | None = Field(default=None, description=(
        "The offset of beta(x); at least delta for the reaching condition near x = 0."))
    beta_max: NonNeg | None = Field(default=None, description=(
        "The cap beta-bar of beta(x) (> 0 when enabled); also shrinks U to U0 by (11)."))

    @model_validator(mode="after")
    def _zero_when_disabled(self) -> ISMCfg:
        if not self.enabled:
            for key in ("gain", "offset", "beta_max"):
                if getattr(self, key) is None:
                    setattr(self, key, 0.0)
        return self


_MPC = core_defaults(MPCSettings)


class MPCCfg(CoreSection):
    """The min-max MPC: a :class:`MPCSettings` (its defaults are the defaults here)."""

    core: ClassVar[type] = MPCSettings
    derived: ClassVar[dict[str, str]] = {
        "Q": "Config.Q (from mpc.Q)", "R": "Config.R (from mpc.R)",
        "x_lower": "Config.x_lower (from mpc.x_bounds)",
        "x_upper": "Config.x_upper (from mpc.x_bounds)",
        "u0_lower": "Config.u0_lower (mpc.u0_bounds, or mpc.u_bounds shrunk by (11))",
        "u0_upper": "Config.u0_upper (mpc.u0_bounds, or mpc.u_bounds shrunk by (11))",
        "dynamics": "controller.kind: sliding with ISM, plant without",
    }
    config_only: ClassVar[dict[str, str]] = {
        "x_bounds": "x_lower, x_upper", "u_bounds": "u0_lower, u0_upper and the plant's U",
        "u0_bounds": "u0_lower, u0_upper",
    }

    Np: Int = Field(ge=1, le=MAX_HORIZON, description=(
        "Prediction horizon N_p (samples); n N N_p is capped by MAX_PREDICTION_ROWS."))
    Ts: Positive = Field(description=(
        "Sampling time of the MPC (s); a multiple of `simulation.step`."))
    Q: Any = Field(default=1.0, json_schema_extra={"doc_type": "weight (see description)"},
                   description=(
        "State weight of (13). One weight for every model: a scalar (times I), a flat list of "
        "n numbers (always the diagonal, whatever N is) or an n x n matrix; one per model: "
        "`{per_model: [W1, ..., WN]}`, each item one of those three forms (e.g. `Q: "
        "{per_model: [1, 10]}`), or a list of N matrices."))
    R: Any = Field(default=1.0, json_schema_extra={"doc_type": "weight (see description)"},
                   description="Input weight of (13): the forms of `mpc.Q`, with m for n.")
    x_bounds: Any = Field(default=None, json_schema_extra={"doc_type": "box or list of N boxes"},
                          description=(
        "State box (25a): `{lower, upper}` (numbers or lists of n; `.inf` allowed) or a list "
        "of N such boxes, one per model. Absent (or a side absent): unbounded."))
    u_bounds: Any = Field(default=None, json_schema_extra={"doc_type": "box"}, description=(
        "The box U on the applied input u = u0 + u1: `{lower, upper}` (numbers or lists of "
        "m). Absent: unbounded."))
    u0_bounds: Any = Field(default=None, json_schema_extra={"doc_type": "box or list of N boxes"},
                           description=(
        "The box U0 on the MPC input u0 (25b), or N boxes (intersected). Absent: `u_bounds` "
        "shrunk by `ism.beta_max` as in (11) when the ISM is on (it must leave a box wider "
        "than a point), `u_bounds` itself without ISM."))
    cost_discretization: CostDiscretization = Field(
        default=_MPC["cost_discretization"], description=(
            "`exact` (Van Loan ZOH equivalent of (13)), `paper` (T_s Gamma of (24)) or "
            "`sampled` (the discrete-time design: the sum over k < N_p of x_k'Qx_k + "
            "u_k'Ru_k at the samples, no T_s factor)."))
    terminal: Terminal = Field(default=_MPC["terminal"], description=(
        "`care` (the paper), `dare` (the DARE of the chosen discrete stage cost) or `stage` "
        "(P = the stage cost's state weight: Q itself with `sampled`, do-mpc's usual "
        "`mterm`)."))
    formulation: Literal["reduced", "full"] = Field(default=_MPC["formulation"], description=(
        "`reduced` ((n-m)N+m states, (20)) or `full` (nN states, (14))."))
    slack_penalty: Positive = Field(default=_MPC["slack_penalty"], description=(
        "l1 weight of the state-constraint slacks (an exact penalty when it exceeds the "
        "constraint multipliers)."))
    slack_quadratic: NonNeg = Field(default=_MPC["slack_quadratic"], description=(
        "Quadratic weight of the state-constraint slacks."))
    slack_tol: Positive = Field(default=_MPC["slack_tol"], description=(
        "A sample whose largest slack exceeds this (state units) is `softened`."))
    mu_tol: Positive = Field(default=_MPC["mu_tol"], description=(
        "Relative duality-gap tolerance of the mu of (27)."))
    mu_max_iter: Int = Field(default=_MPC["mu_max_iter"], ge=1, le=10_000, description=(
        "Iteration limit of the mu of (27)."))
    soft_constraints: bool = Field(default=_MPC["soft_constraints"], description=(
        "false makes the state constraints hard (the slacks fixed at 0): the QP can then be "
        "infeasible and the fallback ladder takes over (the paper example at t = 0)."))
    qp_max_iter: Int = Field(default=_MPC["qp_max_iter"], ge=1, le=100_000, description=(
        "piqp's iteration limit."))
    qp_retry: bool = Field(default=_MPC["qp_retry"], description=(
        "A failed solve is retried once in a fresh solver with looser tolerances (the first "
        "rung of the fallback ladder, `retry`)."))
    qp_retry_max_iter: Int = Field(default=_MPC["qp_retry_max_iter"], ge=1, le=100_000,
                                   description="piqp's iteration limit of the retry.")


_SIM = core_defaults(SimulationSettings)
_REG = core_defaults(RegulationSettings)


class RegulationCfg(CoreSection):
    """What counts as regulating (docs/status.md): a :class:`RegulationSettings`."""

    core: ClassVar[type] = RegulationSettings

    fraction: Positive = Field(default=_REG["fraction"], description=(
        "A finished run whose ||x(T)|| exceeds fraction * ||x0|| is `degraded` "
        "(`not_regulated`)."))
    settle: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = Field(
        default=_REG["settle"], description=(
            "The metric `settling_time` is the first time after which ||x|| stays at most "
            "settle * ||x0|| (checked at every fine step)."))
    box_tol: NonNeg = Field(default=_REG["box_tol"], description=(
        "A state beyond its active model's box by more than this (in state units), beyond "
        "x0's own violation of that box, makes the run `degraded` "
        "(`state_constraints_violated`)."))


class SimulationCfg(CoreSection):
    """The closed-loop simulation: a :class:`SimulationSettings`."""

    core: ClassVar[type] = SimulationSettings
    derived: ClassVar[dict[str, str]] = {"Ts": "mpc.Ts",
                                         "regulation": "simulation.regulation (RegulationCfg)"}

    duration: Positive = Field(description="Length of the simulation (s).")
    step: Positive = Field(description=(
        "The fine step tau_i (s) of the sampled-data loop; must divide `mpc.Ts`."))
    record_every: Int = Field(default=_SIM["record_every"], ge=1, le=MAX_FINE_STEPS,
                              description="Stride of the fine steps recorded in the trace.")
    divergence_bound: Positive = Field(default=_SIM["divergence_bound"], description=(
        "A state or input that is not finite or exceeds this stops the run with status "
        "`diverged` (the trace up to that point is kept)."))
    regulation: RegulationCfg = Field(default_factory=RegulationCfg, description=(
        "When a finished run is not `ok`: the state must end within `fraction` of |x0| and "
        "stay within `box_tol` of its box beyond x0's own violation (docs/status.md)."))

    def to_core(self, **values: Any) -> Any:
        """The :class:`SimulationSettings`; ``regulation`` from its own section unless given."""
        values.setdefault("regulation", self.regulation.to_core())
        return super().to_core(**values)


ControllerKind = Literal["ism_minmax", "ism_minmax_full", "ism_minmax_exact", "minmax",
                         "ism_nominal", "nominal", "multistage", "ism_multistage"]
CONTROLLER_KINDS: tuple[str, ...] = get_args(ControllerKind)
# the scenario (robust multi-stage) MPCs: the kinds that read controller.scenario_cost
SCENARIO_KINDS: tuple[str, ...] = ("multistage", "ism_multistage")


def uses_ism(kind: str) -> bool:
    """Whether controller ``kind`` runs the integral sliding mode (the ism_* kinds)."""
    return kind.startswith("ism_")


class ControllerCfg(_Strict):
    """Which controller runs (the paper's is ism_minmax); the others are baselines.

    ``nominal_model`` is read by the nominal kinds only and ``scenario_cost`` (``mean``: the
    equal-weight sum over the scenarios / N, do-mpc's; ``max``: the worst scenario) by the
    scenario kinds (:data:`SCENARIO_KINDS`) only; the other kinds ignore them, so that one
    configuration serves ``mmctl compare`` over any kinds."""

    kind: ControllerKind = Field(default="ism_minmax", description=(
        "`ism_minmax` (the paper), `ism_minmax_full` (the same on the nN extended system), "
        "`ism_minmax_exact` (the exact constrained min-max: one Clarabel SOCP per sample, "
        "its multipliers recorded as mu), `minmax` (min-max MPC on the plant models A^a, no "
        "ISM), `ism_nominal` (ISM + MPC on one model), `nominal` (plain MPC on one model), "
        "`multistage` (scenario MPC, robust horizon 1, on A^a, no ISM), `ism_multistage` (the "
        "same on the sliding dynamics Abar^a, with ISM). The `ism_*` kinds need an `ism:` "
        "section."))
    nominal_model: Int = Field(default=1, ge=1, description=(
        "The model (1-based) of the nominal kinds; ignored by the others."))
    scenario_cost: Literal["mean", "max"] = Field(default="mean", description=(
        "The scenario kinds: `mean` (the equal-weight sum over the scenarios / N, do-mpc's) "
        "or `max` (the worst scenario, an epigraph variable; solved by SQP, each step a piqp "
        "QP); ignored by the other kinds, so one config serves `mmctl compare` over any "
        "kinds."))


class RawConfig(_Strict):
    name: str = Field(min_length=1, max_length=200, description=(
        "The run's name (the run folder is named after it)."))
    seed: Seed | None = Field(default=None, description=(
        "Seed (0..2^64 - 1), recorded; required by the random elements "
        "(`disturbance.noise`, `switching.random`, `plant.mismatch`), each drawn from its own "
        "stream of SeedSequence(seed)."))
    plant: PlantCfg = Field(description="The plant and its models.")
    x0: list[Finite] = Field(description="The initial state (n).")
    disturbance: DisturbanceCfg | None = Field(default=None, description=(
        "The matched disturbance phi, its bound (A2), an unmatched d and noise."))
    switching: SwitchingCfg | None = Field(default=None, description=(
        "The switching signal alpha(t) of the multi-model (3)."))
    ism: ISMCfg = Field(default_factory=lambda: ISMCfg(enabled=False),  # no section: no ISM
                        description="The integral sliding mode (5)-(6).")
    controller: ControllerCfg = Field(default_factory=ControllerCfg, description=(
        "Which controller runs (the paper's is ism_minmax); the others are baselines."))
    mpc: MPCCfg = Field(description="The MPC design.")
    simulation: SimulationCfg = Field(description="The closed-loop simulation.")


class Config(Dimensions):
    """A validated configuration: the raw mapping, the schema object and derived arrays.

    Attributes
    ----------
    raw
        The resolved mapping (defaults filled in), as written to ``config.yaml``.
    A, B
        (N, n, n) and (n, m) multi-model.
    x0
        (n,) initial state.
    Q, R
        (N, n, n), (N, m, m).
    x_lower, x_upper
        (N, n) per-model state boxes.
    u_lower, u_upper, u0_lower, u0_upper
        (m,) boxes of u and of u0.
    switch_times, switch_models
        Schedule of alpha(t), models 0-based (drawn from the seed with switching.random).
    switching_random
        Whether that schedule was drawn (switching.random).
    A_true
        (N, n, n) the simulated models when they differ from A (plant.mismatch, plant.true_A),
        else None; ``mismatch_relative`` (N,) their ||A_true^a - A^a||_2 / ||A^a||_2.
    noise
        The :class:`~mmctl.core.uncertainty.NoiseSpec` of disturbance.noise (std and
        amplitude as m-tuples), or None.
    expr, unmatched
        The matched (m) and unmatched (n or none) disturbance expressions;
        ``state_dependent``: whether any of them uses the state.
    """

    def __init__(self, cfg: RawConfig) -> None:
        self.cfg = cfg
        self.raw = cfg.model_dump(mode="python")
        self._derive()

    @property
    def name(self) -> str:
        return self.cfg.name

    @property
    def yaml(self) -> str:
        """The resolved configuration as written to config.yaml."""
        return to_yaml(self.raw)

    # ----------------------------------------------------------------------------------
    def _derive(self) -> None:
        c = self.cfg
        self._plant()
        N, n, m = self.N, self.n, self.m
        self.x0 = _vector(c.x0, n, "x0")
        if self.tank is not None and np.any(self.tank.h_ref + self.x0 < 0):
            raise ConfigError("x0", "initial levels h_ref + x0 >= 0 (plant.simulate: nonlinear, "
                              f"h_ref = {np.round(self.tank.h_ref, 4).tolist()} m)", c.x0)
        self._disturbance()
        self._switching(N)
        self._mismatch()
        if c.controller.nominal_model > N:
            raise ConfigError("controller.nominal_model", f"a model index in 1..{N}",
                              c.controller.nominal_model)
        self._ism()
        mp = c.mpc
        self.Q = _weights(mp.Q, N, n, "mpc.Q", definite=False)
        self.R = _weights(mp.R, N, m, "mpc.R", definite=True)
        self.x_lower, self.x_upper = _boxes(mp.x_bounds, N, n, "mpc.x_bounds")
        ul, uu = _boxes(mp.u_bounds, 1, m, "mpc.u_bounds", per_model=False)
        self.u_lower, self.u_upper = ul[0], uu[0]
        if mp.u0_bounds is None:
            with_ism = c.ism.enabled and uses_ism(c.controller.kind)
            shrink = c.ism.beta_max if with_ism else 0.0
            self.u0_lower = self.u_lower + shrink
            self.u0_upper = self.u_upper - shrink
            self.u0_source = "derived from mpc.u_bounds by (11)"
            key = "mpc.u_bounds"
            if shrink > 0 and np.any(self.u0_lower >= self.u0_upper):  # a point: u0 cannot move
                raise ConfigError(key, f"a box U wider than 2 ism.beta_max = {2 * shrink:g} in "
                                  "every component (U0 = U shrunk by beta_max, (11), must not be "
                                  "empty or a point); or give mpc.u0_bounds",
                                  f"lower {self.u0_lower.tolist()} upper {self.u0_upper.tolist()}")
        else:
            lo, hi = _boxes(mp.u0_bounds, N, m, "mpc.u0_bounds")
            self.u0_lower, self.u0_upper = lo.max(axis=0), hi.min(axis=0)
            self.u0_source = "mpc.u0_bounds (intersection over the boxes given)"
            key = "mpc.u0_bounds"
        if np.any(self.u0_lower > self.u0_upper):
            raise ConfigError(key, "a non-empty U0 box (lower <= upper after (11) or after "
                              "intersecting per-model boxes)",
                              f"lower {self.u0_lower.tolist()} upper {self.u0_upper.tolist()}")
        if self.tank is not None:  # the MPC must not plan flows the pumps cannot deliver
            lo_q, hi_q = -self.tank.q_ref, self.tank.q_max - self.tank.q_ref
            if np.any(self.u0_lower < lo_q - 1e-12) or np.any(self.u0_upper > hi_q + 1e-12):
                raise ConfigError(key, "a U0 box inside the pump range [-q_ref, q_max - q_ref] = "
                                  f"[{np.round(lo_q, 4).tolist()}, {np.round(hi_q, 4).tolist()}] "
                                  "(plant.q_max)", f"U0 = [{np.round(self.u0_lower, 4).tolist()}, "
                                  f"{np.round(self.u0_upper, 4).tolist()}]")
        sim = c.simulation
        if sim.step >= mp.Ts:
            raise ConfigError("simulation.step", f"a fine step smaller than mpc.Ts = {mp.Ts:g}",
                              sim.step)
        ratio = mp.Ts / sim.step
        if ratio > MAX_FINE_STEPS:  # e.g. Ts = 1e300: no design or simulation can use it
            raise ConfigError("mpc.Ts", f"at most {MAX_FINE_STEPS} fine steps per sample "
                              f"(mpc.Ts / simulation.step, simulation.step = {sim.step:g})", mp.Ts)
        if abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise ConfigError("simulation.step", f"a step that divides mpc.Ts = {mp.Ts:g} "
                              "into a whole number of fine steps", sim.step)
        steps = sim.duration / sim.step
        if abs(steps - round(steps)) > 1e-6 * max(steps, 1.0):
            raise ConfigError("simulation.duration", "a whole number of fine steps "
                              f"(simulation.step = {sim.step:g})", sim.duration)
        if steps > MAX_FINE_STEPS:
            raise ConfigError("simulation.duration", f"at most {MAX_FINE_STEPS} fine steps",
                              f"{steps:.3g} steps")
        rows = self.n * self.N * mp.Np
        if rows > MAX_PREDICTION_ROWS:
            raise ConfigError("mpc.Np", f"n * N * mpc.Np <= {MAX_PREDICTION_ROWS} (the size of "
                              f"the condensed design; n = {self.n} states, N = {self.N} models)",
                              f"{self.n} * {self.N} * {mp.Np} = {rows}")
        if c.controller.kind in SCENARIO_KINDS:
            nv = self.m + self.N * self.m * (mp.Np - 1)
            if nv > MAX_SCENARIO_VARIABLES:
                raise ConfigError("mpc.Np", f"m + N m (mpc.Np - 1) <= {MAX_SCENARIO_VARIABLES} "
                                  f"for controller.kind {c.controller.kind} (the scenario QP's "
                                  "moves: the shared first move and every scenario's own; its "
                                  f"dense Hessian; m = {self.m}, N = {self.N})",
                                  f"{self.m} + {self.N} * {self.m} * {mp.Np - 1} = {nv}")

    def trace_bytes(self) -> int:
        """The estimated size of traces.h5: 8 bytes a value (alpha 2) of each recorded fine
        step (t, x, u, u0, u1, s, phi, alpha, d of an unmatched disturbance, and h, q, q_out
        of the nonlinear plant) plus
        the mpc rows (t, x, u0, U, mu, J_models and 14 scalar fields, text ones counted 16
        bytes). Within a factor 1.5 of the file (tests/test_bounded.py)."""
        sim, mp = self.cfg.simulation, self.cfg.mpc
        n, m, N = self.n, self.m, self.N
        steps = round(sim.duration / sim.step)
        fine_row = 8 * (1 + n + 5 * m) + 2 + (8 * (2 * n + m) if self.tank is not None else 0)
        fine_row += 8 * n if self.unmatched else 0  # d
        mpc_row = 8 * (1 + n + m + mp.Np * m + 2 * N + 10) + 3 * 16
        samples = steps * sim.step / mp.Ts + 1
        rows = steps // sim.record_every

        def chunked(k: float, chunk: int) -> float:  # HDF5 allocates whole chunks
            return -(-k // chunk) * chunk

        # 8192 and 256: the rows of a chunk of TraceWriter; 64 kB of attributes and scales
        return int(fine_row * chunked(rows, 8192) + mpc_row * chunked(samples, 256) + 65536)

    # ---- uncertainty ---------------------------------------------------------------------
    RANDOM_KEYS = ("disturbance.noise", "switching.random", "plant.mismatch")

    def random_elements(self) -> list[str]:
        """The keys of the random elements of this configuration (each drawn from ``seed``)."""
        c = self.cfg
        out = []
        if c.disturbance is not None and c.disturbance.noise is not None:
            out.append("disturbance.noise")
        if c.switching is not None and c.switching.random is not None:
            out.append("switching.random")
        if c.plant.mismatch is not None:
            out.append("plant.mismatch")
        return out

    def _seed(self) -> int:
        """The seed the random elements are drawn from: ``seed``, required with any of them."""
        seed = self.cfg.seed
        if seed is None:
            raise ConfigError("seed", "an integer seed (0..2**64 - 1): "
                              f"{', '.join(self.random_elements())} draw from it, and a run must "
                              "be reproducible", None)
        return seed

    def _disturbance(self) -> None:
        """The expressions of phi (m, in t and x1..xn) and d (n), and the noise."""
        d = self.cfg.disturbance
        n, m = self.n, self.m
        self.expr = list(d.expr) if d is not None else []
        self.unmatched = list(d.unmatched) if d is not None else []
        self.noise = None
        state = []
        for key, exprs, size, what in (("disturbance.expr", self.expr, m, "m"),
                                       ("disturbance.unmatched", self.unmatched, n, "n")):
            if exprs and len(exprs) != size:
                raise ConfigError(key, f"a list of {what} = {size} expressions",
                                  f"{len(exprs)} expressions")
            for i, e in enumerate(exprs):
                try:
                    state.append(parse_expression(e, n).uses_state)
                except ExpressionError as exc:
                    raise ConfigError(f"{key}[{i}]", f"a safe expression in t and the state "
                                      f"x1..x{n} ({exc})", e) from None
        self.state_dependent = any(state)
        if d is not None and d.noise is not None:
            self.noise = self._noise(d.noise)

    def _noise(self, nz: NoiseCfg) -> NoiseSpec:
        m = self.m
        key = "disturbance.noise"
        takes = {"white": ("std",), "band_limited": ("std", "bandwidth"),
                 "random_steps": ("amplitude", "dwell")}[nz.kind]
        for k in ("std", "amplitude", "bandwidth", "dwell"):
            given = getattr(nz, k) is not None
            if k in takes and not given:
                raise ConfigError(f"{key}.{k}", f"a value (required by kind {nz.kind}: it takes "
                                  f"{' and '.join(takes)})", None)
            if k not in takes and given:
                raise ConfigError(f"{key}.{k}", f"no {k} with kind {nz.kind} (it takes "
                                  f"{' and '.join(takes)})", getattr(nz, k))
        step = self.cfg.simulation.step
        if nz.dwell is not None and nz.dwell < step:
            raise ConfigError(f"{key}.dwell", f"a hold of at least one fine step "
                              f"(simulation.step = {step:g} s)", nz.dwell)
        values = {}
        for k in ("std", "amplitude"):
            v = getattr(nz, k)
            if v is None:
                continue
            what = f"a positive number, or a list of m = {m} positive numbers (one per input)"
            items = v if isinstance(v, list) else [v]
            if isinstance(v, list) and len(v) != m:
                raise ConfigError(f"{key}.{k}", what, f"a list of {len(v)}")
            for i, a in enumerate(items):
                sub = f"{key}.{k}[{i}]" if isinstance(v, list) else f"{key}.{k}"
                if isinstance(a, bool) or not isinstance(a, (int, float)) or \
                        not (math.isfinite(a) and a > 0):
                    raise ConfigError(sub, what, a)
            values[k] = tuple(float(a) for a in np.broadcast_to(np.asarray(items, dtype=float), (m,)))
        self._seed()
        return nz.to_core(**values)

    def _mismatch(self) -> None:
        """plant.mismatch or plant.true_A: the simulated models A_true (the controller keeps A)."""
        p = self.cfg.plant
        self.A_true = None
        self.mismatch_relative = None
        if p.mismatch is not None and p.true_A is not None:
            raise ConfigError("plant.true_A", "either plant.mismatch or plant.true_A, not both",
                              "both")
        key = "plant.mismatch" if p.mismatch is not None else "plant.true_A"
        if (p.mismatch is not None or p.true_A is not None) and self.tank is not None:
            raise ConfigError(key, "no model mismatch with plant.simulate: nonlinear (the "
                              "physical plant is simulated, not the models: its mismatch is its "
                              "nonlinearity); use plant.simulate: linear", "a mismatch")
        if p.mismatch is not None:
            rng = stream(self._seed(), "mismatch")
            self.A_true, self.mismatch_relative = perturbed_models(self.A, p.mismatch.relative, rng)
        elif p.true_A is not None:
            A = _array(p.true_A, "plant.true_A")
            if A.ndim == 2 and self.N == 1:
                A = A[None]
            if A.shape != self.A.shape:
                raise ConfigError("plant.true_A", f"a list of N = {self.N} matrices of "
                                  f"{self.n} x {self.n} (the simulated models)", f"shape {A.shape}")
            self.A_true = A
            self.mismatch_relative = relative_norms(A, self.A)

    def _ism(self) -> None:
        """An ISM controller needs an ``ism:`` section, and an enabled ISM its three numbers."""
        c = self.cfg
        kind = c.controller.kind
        if "ism" not in c.model_fields_set and uses_ism(kind):
            default = "" if "controller" in c.model_fields_set and "kind" in \
                c.controller.model_fields_set else " (the default)"
            raise ConfigError("ism", f"an ism: section (enabled, gain, offset, beta_max): "
                              f"controller.kind {kind}{default} needs an ism: section; or use "
                              "controller.kind: minmax (MPC without ISM)", "no ism section")
        if c.ism.enabled:
            for key in ("gain", "offset", "beta_max"):
                if getattr(c.ism, key) is None:
                    raise ConfigError(f"ism.{key}", "a value (required when ism.enabled is true: "
                                      "beta(x) = min(gain |x| + offset, beta_max), and U0 is U "
                                      "shrunk by beta_max)", None)
            if c.ism.beta_max <= 0:
                raise ConfigError("ism.beta_max", "a positive bound (ism.enabled is true; "
                                  "ism.enabled: false for no ISM)", c.ism.beta_max)

    def _plant(self) -> None:
        p = self.cfg.plant
        if p.kind == "linear":
            for key in ("S", "a", "gamma", "operating_points"):
                if getattr(p, key) is not None:
                    raise ConfigError(f"plant.{key}", "no four-tank parameter with plant.kind: "
                                      "linear", getattr(p, key))
            if p.A is None:
                raise ConfigError("plant.A", "a list of N n x n matrices", None)
            if p.B is None:
                raise ConfigError("plant.B", "an n x m matrix", None)
            A = _array(p.A, "plant.A")
            if A.ndim == 2:
                A = A[None]
            if A.ndim != 3 or A.shape[1] != A.shape[2] or A.shape[1] == 0:
                raise ConfigError("plant.A", "a list of N square n x n matrices",
                                  f"shape {A.shape}")
            if A.shape[0] > MAX_MODELS or A.shape[1] > MAX_STATES:
                raise ConfigError("plant.A", f"at most {MAX_MODELS} models of at most "
                                  f"{MAX_STATES} states", f"shape {A.shape}")
            B = _array(p.B, "plant.B")
            if B.ndim != 2 or B.shape[0] != A.shape[1]:
                raise ConfigError("plant.B", f"an n x m matrix with n = {A.shape[1]}",
                                  f"shape {B.shape}")
            self.operating_points = None
            for key in ("reference", "reference_levels", "q_max"):
                if getattr(p, key) is not None:
                    raise ConfigError(f"plant.{key}", "no nonlinear-plant key with plant.kind: "
                                      "linear", getattr(p, key))
            if p.simulate != "linear":
                raise ConfigError("plant.simulate", "linear (a nonlinear plant exists only for "
                                  "plant.kind: four_tank)", p.simulate)
        else:
            for key in ("A", "B"):
                if getattr(p, key) is not None:
                    raise ConfigError(f"plant.{key}", "no matrix with plant.kind: four_tank "
                                      "(A and B are built from the operating points)",
                                      getattr(p, key))
            for key in ("S", "a", "gamma", "operating_points"):
                if getattr(p, key) is None:
                    raise ConfigError(f"plant.{key}", "a value (required for four_tank)", None)
            from mmctl.core.models import four_tank_multimodel

            mm = four_tank_multimodel(self.four_tank_parameters(), self.four_tank_points())
            A, B = mm.A, mm.B
            self.operating_points = self.four_tank_points()
        m = B.shape[1]
        if m == 0 or m > B.shape[0] or np.linalg.matrix_rank(B) != m:
            raise ConfigError("plant.B", f"full column rank (rank m = {m}, Assumption A3)",
                              f"rank {np.linalg.matrix_rank(B)}")
        self.A, self.B = A, B
        self.tank = self._nonlinear_tank() if p.kind == "four_tank" else None

    def _nonlinear_tank(self):
        """The physical four-tank plant for ``plant.simulate: nonlinear``, else None."""
        p = self.cfg.plant
        if p.simulate == "linear":
            for key in ("reference", "reference_levels", "q_max"):
                if getattr(p, key) is not None:
                    raise ConfigError(f"plant.{key}", "plant.simulate: nonlinear (this key is "
                                      "only used by the nonlinear plant)", getattr(p, key))
            return None
        from mmctl.core.models import NonlinearFourTank, four_tank_equilibrium

        if self.cfg.switching is not None:
            raise ConfigError("switching", "no switching signal with plant.simulate: nonlinear "
                              "(one physical plant; its linearisation follows its levels): remove "
                              "the key", "a schedule")
        N = len(p.operating_points)
        if p.reference is None:
            raise ConfigError("plant.reference", f"the operating point 1..{N} whose levels and "
                              "flows the deviations x, u are taken from (required for plant."
                              "simulate: nonlinear)", None)
        if p.reference > N:
            raise ConfigError("plant.reference", f"an operating point in 1..{N}", p.reference)
        if p.q_max is None:
            raise ConfigError("plant.q_max", "the two pump limits (flows are saturated to "
                              "[0, q_max]; required for plant.simulate: nonlinear)", None)
        op = p.operating_points[p.reference - 1]
        params = self.four_tank_parameters()
        q_ref = np.array(op.q_s, dtype=float)
        q_max = np.array(p.q_max, dtype=float)
        if np.any(q_ref < 0) or np.any(q_ref > q_max):
            raise ConfigError("plant.q_max", f"pump limits above the reference flows q_s = "
                              f"{q_ref.tolist()}", p.q_max)
        if p.reference_levels in (None, "table"):
            h_ref = np.array(op.h_s, dtype=float)
        else:
            h_ref = four_tank_equilibrium(params, q_ref)
        return NonlinearFourTank(params, h_ref, q_ref, q_max)

    def four_tank_parameters(self) -> FourTankParameters:
        p = self.cfg.plant
        return p.to_core(gamma_a=p.gamma[0], gamma_b=p.gamma[1],
                         flow_scale=1.0 / 3600.0 if p.flow_unit == "m3/h" else 1.0)

    def four_tank_points(self) -> list[OperatingPoint]:
        return [o.to_core() for o in self.cfg.plant.operating_points]

    def _switching(self, N: int) -> None:
        sw = self.cfg.switching
        self.switching_random = False
        if sw is None:
            self.switch_times = np.array([0.0])
            self.switch_models = np.array([0])
            return
        if sw.random is not None:
            for k in ("times", "models"):
                if getattr(sw, k) is not None:
                    raise ConfigError(f"switching.{k}", "no switching.times/models with "
                                      "switching.random (one or the other)", getattr(sw, k))
            self._random_switching(sw.random, N)
            return
        for k in ("times", "models"):
            if getattr(sw, k) is None:
                raise ConfigError(f"switching.{k}", "a value (switching takes times and models, "
                                  "or random)", None)
        if len(sw.times) != len(sw.models):
            raise ConfigError("switching.models", f"as many entries as switching.times "
                              f"({len(sw.times)})", f"{len(sw.models)} entries")
        if sw.times[0] != 0:
            raise ConfigError("switching.times[0]", "0 (the schedule starts at t = 0)",
                              sw.times[0])
        for i in range(1, len(sw.times)):
            if sw.times[i] <= sw.times[i - 1]:
                raise ConfigError(f"switching.times[{i}]", "strictly increasing times",
                                  sw.times[i])
        for i, a in enumerate(sw.models):
            if not 1 <= a <= N:
                raise ConfigError(f"switching.models[{i}]", f"a model index in 1..{N} "
                                  "(1-based, as in the paper)", a)
        self.switch_times = np.array(sw.times, dtype=float)
        self.switch_models = np.array(sw.models, dtype=int) - 1

    def _random_switching(self, rs: RandomSwitchingCfg, N: int) -> None:
        key = "switching.random"
        lo, hi = rs.dwell
        if lo > hi:
            raise ConfigError(f"{key}.dwell", "[min, max] with 0 < min <= max (s)", rs.dwell)
        duration = self.cfg.simulation.duration
        if duration / lo > MAX_SWITCHES:
            raise ConfigError(f"{key}.dwell", f"a min dwell of at least duration / "
                              f"{MAX_SWITCHES} = {duration / MAX_SWITCHES:g} s (at most "
                              f"{MAX_SWITCHES} switches)", rs.dwell)
        models = rs.models if rs.models is not None else list(range(1, N + 1))
        for i, a in enumerate(models):
            if not 1 <= a <= N:
                raise ConfigError(f"{key}.models[{i}]", f"a model index in 1..{N} (1-based)", a)
        if len(set(models)) != len(models):
            raise ConfigError(f"{key}.models", "distinct model indices", rs.models)
        if len(models) < 2:
            raise ConfigError(f"{key}.models", "at least two models to switch among", models)
        if rs.first is not None and not 1 <= rs.first <= N:
            raise ConfigError(f"{key}.first", f"a model index in 1..{N} (1-based)", rs.first)
        spec = rs.to_core()
        rng = stream(self._seed(), "switching")
        self.switch_times, self.switch_models = random_schedule(spec, duration, N, rng)
        self.switching_random = True


# -------------------------------------------------------------------------------------------
def _array(value: Any, key: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (ValueError, TypeError, OverflowError):
        raise ConfigError(key, "numbers in a regular (rectangular) nested list",
                          value) from None
    if arr.size and not np.all(np.isfinite(arr)):
        raise ConfigError(key, "finite numbers", value)
    return arr


def _vector(value: Any, size: int, key: str) -> np.ndarray:
    arr = _array(value, key)
    if arr.shape != (size,):
        raise ConfigError(key, f"a list of {size} numbers", f"shape {arr.shape}")
    return arr


def _weights(value: Any, N: int, k: int, key: str, definite: bool) -> np.ndarray:
    """One weight for every model, or one per model -> (N, k, k).

    One weight: a scalar (times I), a flat list of k numbers (always the diagonal) or a k x k
    matrix. Per model: ``{per_model: [W1, ..., WN]}``, each item one weight, or (unambiguous,
    kept as a shorthand) a list of N k x k matrices. A flat list is never per-model.
    """
    forms = (f"a scalar, a diagonal (a list of {k} numbers), a {k} x {k} matrix, or one weight "
             f"per model as {{per_model: [W1, ..., WN]}} with N = {N} (each a scalar, a diagonal "
             "or a matrix)")

    def one(v: Any, sub: str) -> np.ndarray:
        if isinstance(v, list) and not _is_regular(v):
            raise ConfigError(sub, forms, "a list mixing numbers and lists")
        arr = _array(v, sub)
        if arr.ndim == 0:
            W = float(arr) * np.eye(k)
        elif arr.ndim == 1:
            if arr.shape != (k,):
                raise ConfigError(sub, f"a diagonal: a list of {k} numbers (a flat list is always "
                                  "the diagonal; one weight per model is written {per_model: "
                                  f"[W1, ..., WN]}} with N = {N})", f"a list of {arr.shape[0]}")
            W = np.diag(arr)
        elif arr.shape == (k, k):
            W = arr
        else:
            raise ConfigError(sub, forms, f"shape {arr.shape}")
        if not np.allclose(W, W.T, rtol=1e-10, atol=1e-12):
            raise ConfigError(sub, "a symmetric matrix", v)
        try:
            with np.errstate(all="ignore"):
                eig = np.linalg.eigvalsh(0.5 * (W + W.T))
        except np.linalg.LinAlgError:
            raise ConfigError(sub, "a matrix of moderate finite numbers", v) from None
        if not np.all(np.isfinite(eig)):
            raise ConfigError(sub, "a matrix of moderate finite numbers", v)
        if definite and eig.min() <= 0:
            raise ConfigError(sub, "a positive definite matrix", f"smallest eigenvalue {eig.min():g}")
        if not definite and eig.min() < -1e-12 * max(1.0, abs(eig).max()):
            raise ConfigError(sub, "a positive semidefinite matrix",
                              f"smallest eigenvalue {eig.min():g}")
        return 0.5 * (W + W.T)

    if isinstance(value, dict):
        items = value.get("per_model")
        if set(value) != {"per_model"}:
            raise ConfigError(key, forms, f"a mapping with keys {sorted(map(str, value))}")
        if not isinstance(items, list) or len(items) != N:
            got = f"a list of {len(items)}" if isinstance(items, list) else items
            raise ConfigError(f"{key}.per_model", f"a list of N = {N} weights (each a scalar, a "
                              f"diagonal of {k} numbers or a {k} x {k} matrix)", got)
        return np.stack([one(v, f"{key}.per_model[{i}]") for i, v in enumerate(items)])
    if isinstance(value, list) and _is_regular(value) and np.ndim(np.array(value, dtype=float)) == 3:
        if len(value) != N:  # a list of matrices can only mean one per model
            raise ConfigError(key, f"one {k} x {k} matrix per model (N = {N}), or {forms}",
                              f"a list of {len(value)} matrices")
        return np.stack([one(v, f"{key}[{i}]") for i, v in enumerate(value)])
    W = one(value, key)
    return np.repeat(W[None], N, axis=0)


def _is_regular(value: Any) -> bool:
    try:
        np.array(value, dtype=float)
    except (ValueError, TypeError, OverflowError):
        return False
    return True


def _boxes(value: Any, N: int, k: int, key: str, per_model: bool = True):
    """None, one {lower, upper} box, or (if per_model) a list of N boxes -> (N, k) arrays."""
    if value is None:
        return np.full((N, k), -np.inf), np.full((N, k), np.inf)
    if isinstance(value, dict):
        lo, hi = _box(value, k, key)
        return np.repeat(lo[None], N, axis=0), np.repeat(hi[None], N, axis=0)
    if per_model and isinstance(value, list):
        if len(value) != N:
            raise ConfigError(key, f"one box or a list of N = {N} boxes", f"a list of {len(value)}")
        pairs = [_box(v, k, f"{key}[{i}]") for i, v in enumerate(value)]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    what = "a mapping {lower: [...], upper: [...]}" + (" or a list of N of them" if per_model else "")
    raise ConfigError(key, what, value)


def _box(value: Any, k: int, key: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(value, dict):
        raise ConfigError(key, "a mapping {lower: [...], upper: [...]}", value)
    extra = set(value) - {"lower", "upper"}
    if extra:
        raise ConfigError(f"{key}.{_loc((sorted(map(str, extra))[0],))}",
                          "only the keys lower and upper", None)
    out = []
    for side, default in (("lower", -np.inf), ("upper", np.inf)):
        v = value.get(side)
        sub = f"{key}.{side}"
        if v is None:
            out.append(np.full(k, default))
            continue
        try:
            arr = np.array(v, dtype=float)
        except (ValueError, TypeError, OverflowError):
            raise ConfigError(sub, f"a number or a list of {k} numbers", v) from None
        if arr.ndim == 0:
            arr = np.full(k, float(arr))
        if arr.shape != (k,):
            raise ConfigError(sub, f"a number or a list of {k} numbers", f"shape {arr.shape}")
        if np.any(np.isnan(arr)):
            raise ConfigError(sub, "numbers (not NaN; .inf is allowed)", v)
        if side == "lower" and np.any(arr == np.inf):
            raise ConfigError(sub, "a lower bound below +inf (-.inf means none)", v)
        if side == "upper" and np.any(arr == -np.inf):
            raise ConfigError(sub, "an upper bound above -inf (.inf means none)", v)
        out.append(arr)
    lo, hi = out
    bad = np.nonzero(lo > hi)[0]
    if bad.size:
        i = int(bad[0])
        raise ConfigError(f"{key}.lower[{i}]", f"lower <= upper ({hi[i]:g})", float(lo[i]))
    return lo, hi


# -------------------------------------------------------------------------------------------
MAX_FILE_BYTES = 10 * 1024 * 1024  # a config or sweep file larger than this is refused
MAX_INT_DIGITS = 4300  # Python's limit for int <-> str conversions (sys.get_int_max_str_digits)


def read_text_file(path: str | Path, key: str = "<file>", what: str = "YAML file") -> str:
    """The text of a regular file of at most :data:`MAX_FILE_BYTES`, checked before it is read:
    a directory, a device (``/dev/zero``), a FIFO (which would block) or a larger file is a
    ConfigError on ``key``. The file is opened non-blocking and checked again on the open
    descriptor, so that a file swapped for a FIFO meanwhile cannot hang the reader."""
    import os
    import stat

    path = Path(path)
    limit = f"a regular {what} of at most {MAX_FILE_BYTES // (1024 * 1024)} MB"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError(key, f"an existing {what}", str(path)) from None
    except OSError as exc:
        raise ConfigError(key, f"a readable {what}", f"{path} ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
                else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise ConfigError(key, limit, f"{path} ({kind})")
    if st.st_size > MAX_FILE_BYTES:
        raise ConfigError(key, limit, f"{path} ({st.st_size:,} bytes)")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise ConfigError(key, f"a readable {what}", f"{path} ({exc.strerror})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(key, limit, f"{path} (not a regular file)")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(key, f"a readable {what}", f"{path} ({exc.strerror})") from None
    finally:
        os.close(fd)
    if len(data) > MAX_FILE_BYTES:  # it grew meanwhile, or a size the system does not report
        raise ConfigError(key, limit, f"{path} (more than {MAX_FILE_BYTES:,} bytes)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(key, f"a UTF-8 {what}", f"{path} ({exc})") from None


def read_yaml(path: str | Path, key: str = "<file>", mapping: bool = True, *,
              loader: type | None = None) -> Any:
    """Read a YAML file (a mapping unless ``mapping`` is False); any problem is a ConfigError
    on ``key`` (see :func:`read_text_file` for what a readable file is). ``loader``: as in
    :func:`parse_yaml`."""
    text = read_text_file(path, key)
    return parse_yaml(text, str(path), key, mapping, loader=loader)


def parse_value(text: str, key: str) -> Any:
    """One YAML value (of --set or -p), with the loader's safety and the size limits."""
    try:
        value = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None)
        raise ConfigError(key, f"a YAML value ({problem})" if problem else "a YAML value",
                          text[:40]) from None
    except RecursionError:
        raise ConfigError(key, "a YAML value", text[:40]) from None
    check_size(value, key)
    return value


def parse_yaml(text: str, origin: str = "<string>", key: str = "<file>",
               mapping: bool = True, *, loader: type | None = None) -> Any:
    """A YAML document, read by ``loader`` (default: the config files' safe loader that
    refuses duplicate keys; a subclass of it for a variant), size-checked; any problem is a
    ConfigError on ``key`` naming ``origin``."""
    try:
        data = yaml.load(text, Loader=loader or _UniqueKeyLoader)
    except yaml.YAMLError as exc:
        where = ""
        mark = getattr(exc, "problem_mark", None)
        if mark is not None:
            where = f" at line {mark.line + 1}, column {mark.column + 1}"
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise ConfigError(key, f"valid YAML ({problem}{where})", origin) from None
    except RecursionError:
        raise ConfigError(key, "YAML nested less deeply", origin) from None
    if mapping and not isinstance(data, dict):
        raise ConfigError(key, "a YAML mapping of keys (name, plant, mpc, ...)",
                          type(data).__name__)
    check_size(data, key)
    return data


MAX_VALUES = 1_000_000
MAX_NESTING = 64


def check_size(data: Any, key: str) -> None:
    """Refuse documents with too many values or too deep a nesting (YAML aliases can make a
    tiny file expand into billions of values); stops counting as soon as a limit is hit."""
    count = 0
    stack = [(data, 0)]
    while stack:
        node, depth = stack.pop()
        count += 1
        if count > MAX_VALUES:
            raise ConfigError(key, f"at most {MAX_VALUES:,} values (check YAML aliases)", None)
        if depth > MAX_NESTING:
            raise ConfigError(key, f"nesting at most {MAX_NESTING} levels deep", None)
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)


class _UniqueKeyLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """Safe loader (libyaml's when available) that rejects a key given twice in one mapping."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # <<: *alias
            raise yaml.constructor.ConstructorError(
                None, None, "the YAML merge key << is not supported (write the keys out)",
                key_node.start_mark
            )
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, "a mapping key is not hashable", key_node.start_mark
            ) from None
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping
)


def _construct_int(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> int:
    """YAML's int, but an integer beyond Python's int-string limit (more than
    :data:`MAX_INT_DIGITS` digits) is a YAML error naming the limit, not a ValueError."""
    try:
        return yaml.constructor.SafeConstructor.construct_yaml_int(loader, node)
    except ValueError:
        raise yaml.constructor.ConstructorError(
            None, None, f"integers of at most {MAX_INT_DIGITS} digits (Python's limit)",
            node.start_mark
        ) from None


_UniqueKeyLoader.add_constructor("tag:yaml.org,2002:int", _construct_int)


def split_assignment(item: str, option: str, form: str) -> tuple[str, str]:
    """``KEY=TEXT`` of ``--set`` or ``-p`` -> (dotted KEY, TEXT); ``form`` names the syntax."""
    if "=" not in item:
        raise ConfigError(option, form, item)
    key, _, text = item.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(option, "a dotted key such as mpc.Np", item)
    return key, text


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``KEY=VALUE`` overrides (dotted keys, list indices as numbers, YAML values)."""
    out = copy.deepcopy(data)
    for item in overrides:
        key, text = split_assignment(item, "--set", "KEY=VALUE (e.g. mpc.Np=8)")
        value = parse_value(text, key) if text.strip() else None
        set_path(out, key, value)
    check_size(out, "--set")
    return out


def set_path(data: Any, key: str, value: Any) -> None:
    """Set a dotted key (list items by index) in a nested mapping, creating mappings on the way."""
    parts = key.split(".")
    node = data
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        here = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            if not (part.isascii() and part.isdecimal()) or len(part) > 18 or \
                    int(part) >= len(node):
                raise ConfigError(here, f"a list index in 0..{len(node) - 1}", part)
            idx = int(part)
            if last:
                node[idx] = value
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                if node.get(part) is None:
                    node[part] = {}
                node = node[part]
        else:
            raise ConfigError(here, "a mapping or list to descend into", node)


def validate(data: dict) -> Config:
    """Validate a raw mapping into a :class:`Config`."""
    try:
        cfg = RawConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        key = _loc(err.get("loc", ()))
        msg = err.get("msg", "invalid value").removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            raise ConfigError(key, "a known key (unknown key; check its spelling)", None) from None
        if err.get("type") == "missing":
            raise ConfigError(key, "a value (this key is required)", None) from None
        raise ConfigError(key, msg[0].lower() + msg[1:], err.get("input")) from None
    try:
        config = Config(cfg)
    except ConfigError:
        raise
    except (ValueError, TypeError, ArithmeticError, np.linalg.LinAlgError, RecursionError,
            MemoryError) as exc:  # a check this module misses: still one line, never a traceback
        raise ConfigError("<config>", "a configuration mmctl can check",
                          f"{type(exc).__name__}: {exc}") from None
    from mmctl.diagnostics import require_usable_input_matrix  # numpy only

    require_usable_input_matrix(config.B)  # a B without usable left inverse: refused here
    return config


def load(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read, override and validate a configuration file."""
    data = read_yaml(path)
    if overrides:
        data = apply_overrides(data, overrides)
    return validate(data)


_PLAIN_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _loc(loc: tuple) -> str:
    """Dotted key path; a key that is not a plain name is shown quoted (invisible characters
    and spaces become visible)."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            text = str(part)
            if not _PLAIN_KEY.match(text):
                text = ascii(text)
            out += ("." if out else "") + text
    return out or "<root>"


def to_yaml(data: dict) -> str:
    """Render a resolved mapping as YAML (plain types only)."""
    return yaml.safe_dump(_plain(data), sort_keys=False, default_flow_style=None, width=100)


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, np.integer):
        return int(v)
    return v
