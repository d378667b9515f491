"""The configuration schema: every key of a config file, its type, its default and its range.

pydantic checks the shapes; the consistency checks that need the dimensions (n, m, N) are in
:mod:`mmctl.config.resolved`. Each setting is defined once: a section that configures a core
object (:class:`MPCCfg`, :class:`SimulationCfg`, :class:`ISMCfg`, a plant kind's section such
as :class:`mmctl.plants.four_tank.FourTankSection`) is a
:class:`~mmctl.fields.CoreSection` that names its core dataclass, takes its
defaults from it (:func:`core_defaults`) and builds it with :meth:`CoreSection.to_core`, which
copies the fields shared by name and requires the few ``derived`` ones (arrays computed by
:class:`~mmctl.config.resolved.Config`, or what :func:`mmctl.build.build` decides from the
controller kind). The section's keys the core does not take are listed as ``config_only``;
tests/config/test_settings.py checks that every field of the core dataclass has a source and
that shared defaults agree. ``plant:`` is :class:`PlantBase` plus the keys every plant kind of
:data:`mmctl.plants.PLANTS` declares in its own section (:data:`PlantCfg`).
"""

from __future__ import annotations

import re
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    Field,
    PlainSerializer,
    SkipValidation,
    create_model,
    model_validator,
)

from mmctl.core.controllers import CONTROLLERS
from mmctl.core.ism import ISMLaw
from mmctl.core.settings import (
    CostDiscretization,
    MPCSettings,
    RegulationSettings,
    SimulationSettings,
    Terminal,
)
from mmctl.core.uncertainty import Mismatch, NoiseKind, NoiseSpec, RandomSwitching
from mmctl.errors import ConfigError
from mmctl.fields import (
    Amplitudes,
    Box,
    Boxes,
    CoreSection,
    Finite,
    Int,
    Matrices,
    NonNeg,
    Positive,
    Strict,
    Weight,
    core_defaults,
)
from mmctl.plants import PLANTS

MAX_HORIZON = 200  # mpc.Np: at 1000 a run needed 2.4 GB and 75 s per sample
MAX_FINE_STEPS = 2_000_000_000
# n * N * Np: the rows of the stacked predictions of all models; with m <= n the condensed
# predictions hold about 8 * N * (Np n) * (Np m) bytes (the design's peak is ~8 times that:
# MAX_DESIGN_BYTES below bounds it)
MAX_PREDICTION_ROWS = 20_000
# the scenario kinds' decision variables m + N m (Np - 1): dense matrices of them (~72 MB each)
MAX_SCENARIO_VARIABLES = 3_000
MAX_TRACE_BYTES = 20 * 10**9  # refused beyond this (or the free disk) unless --force
# the controller's design (mmctl.config.budget.design_estimate): its memory, measured at 8 x
# 8 N nu (Np n + nu) bytes (nu = m Np), and the multiply-adds of condensing every model
MAX_DESIGN_BYTES = 10**9
MAX_DESIGN_FLOPS = 10**11
TRACE_KEYS = "simulation.duration, simulation.step, simulation.record_every"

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
class MismatchCfg(CoreSection):
    """plant.mismatch: the simulated A^a are perturbed by a seeded E^a, ||E^a|| = relative ||A^a||."""

    core: ClassVar[type] = Mismatch

    relative: NonNeg = Field(description=(
        "eps: each simulated model is A^a + E^a with a seeded E^a, ||E^a||_2 = eps ||A^a||_2 "
        "(B unchanged). Needs `seed`."))


class PlantBase(Strict):
    """The keys of ``plant:`` every plant kind has; each kind's own keys are added from the
    registry (:data:`mmctl.plants.PLANTS`) into :data:`PlantCfg`, and a key of another kind is
    refused by :class:`~mmctl.config.Config`."""

    kind: Literal[tuple(PLANTS)] = Field(description=(
        "The plant kind (a plant module of `mmctl/plants/`): `linear`: the multi-model is given by "
        "`plant.A`, `plant.B`; `four_tank`: built from the physical parameters and "
        "`plant.operating_points` (Section IV)."))
    simulate: Literal["linear", "nonlinear"] = Field(default="linear", description=(
        "What the closed loop integrates: `linear` the multi-model itself; `nonlinear` "
        "(four_tank only) the tank equations S h' = -a sqrt(2 g h) + inflow, pumps saturated "
        "to [0, `q_max`], levels >= 0, while the controller keeps the linear models; then "
        "`plant.reference` and `plant.q_max` are required and `switching` is not allowed."))
    # the simulated models differ from the controller's: a seeded perturbation, or given
    mismatch: MismatchCfg | None = Field(default=None, description=(
        "The simulated models differ from the controller's by a seeded perturbation; not with "
        "`plant.simulate: nonlinear`."))
    true_A: Matrices = Field(default=None, description=(
        "The simulated models, given (instead of `plant.mismatch`); the controller keeps "
        "`plant.A`. Not with `plant.simulate: nonlinear`."))


def _as_written(v: Any) -> Any:
    """A key several plant kinds declare is kept as written until its kind validates it."""
    return v


def _plant_model() -> type[PlantBase]:
    """``plant:``: :class:`PlantBase` and the keys of every kind's section. A key that two
    kinds declare differently (``operating_points``: Table I's rows for four_tank, the
    equations' points for equations) is taken here as it is written (absent: None) and
    validated by the section of the configuration's kind (:class:`~mmctl.config.Config`),
    whose errors name it as pydantic's do (``plant.operating_points[0].x``)."""
    fields: dict = {}
    owner: dict[str, list[str]] = {}
    for kind in PLANTS.values():
        for name, info in kind.section.model_fields.items():
            if name in PlantBase.model_fields:
                raise TypeError(f"plant.{name}: declared by plant kind {kind.name} (a key every "
                                "kind has)")
            if name in fields and fields[name][1] != info:
                owner.setdefault(name, []).append(kind.name)
                if info.default is not None or fields[name][1].default is not None:
                    raise TypeError(f"plant.{name}: declared by plant kinds {owner[name]} and "
                                    f"{kind.name} differently, not both with the default None")
                text = f"{fields[name][1].description} / {info.description}"
                kinds = fields[name][2] | info.annotation  # the docs read the sections in it
                fields[name] = (Annotated[kinds, SkipValidation, PlainSerializer(_as_written)],
                                Field(default=None, description=text), kinds)
                continue
            else:
                fields[name] = (info.annotation, info, info.annotation)
            owner.setdefault(name, []).append(kind.name)
    return create_model("PlantCfg", __base__=PlantBase, __module__=__name__,
                        **{k: v[:2] for k, v in fields.items()})


PlantCfg = _plant_model()


_NOISE = core_defaults(NoiseSpec)


class NoiseCfg(CoreSection):
    """disturbance.noise: a :class:`NoiseSpec` (std and amplitude: one number for every
    component or a list of m; which keys a kind takes is checked in :class:`Config`)."""

    core: ClassVar[type] = NoiseSpec

    kind: NoiseKind = Field(description=(
        "`white` (N(0, std^2) per fine step; takes `std`), `band_limited` (a first-order "
        "low-pass of cutoff `bandwidth` Hz with stationary std `std`) or `random_steps` "
        "(uniform in [-amplitude, amplitude], held for `dwell` s). Needs `seed`."))
    std: Amplitudes = Field(default=_NOISE["std"], description=(
        "white, band_limited: standard deviation, input unit."))
    amplitude: Amplitudes = Field(default=_NOISE["amplitude"], description=(
        "random_steps: half-width of the values, input unit."))
    bandwidth: Positive | None = Field(default=_NOISE["bandwidth"], description=(
        "band_limited: cutoff (-3 dB) frequency of the low-pass, Hz."))
    dwell: Positive | None = Field(default=_NOISE["dwell"], description=(
        "random_steps: hold time of each value, s."))
    clip_to_delta: bool = Field(default=_NOISE["clip_to_delta"], description=(
        "Clip the applied phi (expression plus noise) radially to ||phi|| <= gamma ||x|| + "
        "delta (Assumption A2) at every fine step."))


class DisturbanceCfg(Strict):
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


class SwitchingCfg(Strict):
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
    Q: Weight = Field(default=1.0, description=(
        "State weight of (13). One weight for every model: a scalar (times I), a flat list of "
        "n numbers (always the diagonal, whatever N is) or an n x n matrix; one per model: "
        "`{per_model: [W1, ..., WN]}`, each item one of those three forms (e.g. `Q: "
        "{per_model: [1, 10]}`), or a list of N matrices."))
    R: Weight = Field(default=1.0, description="Input weight of (13): the forms of `mpc.Q`, with m for n.")
    x_bounds: Boxes = Field(default=None, description=(
        "State box (25a): `{lower, upper}` (numbers or lists of n; `.inf` allowed) or a list "
        "of N such boxes, one per model. Absent (or a side absent): unbounded."))
    u_bounds: Box = Field(default=None, description=(
        "The box U on the applied input u = u0 + u1: `{lower, upper}` (numbers or lists of "
        "m). Absent: unbounded."))
    u0_bounds: Boxes = Field(default=None, description=(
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


ControllerName = Literal[tuple(CONTROLLERS)]  # the registry's kinds (mmctl.core.controllers)
CONTROLLER_KINDS: tuple[str, ...] = tuple(CONTROLLERS)
# the scenario (robust multi-stage) MPCs: the kinds that read controller.scenario_cost
SCENARIO_KINDS: tuple[str, ...] = tuple(k for k, e in CONTROLLERS.items()
                                        if "scenario_cost" in e.options)


def uses_ism(kind: str) -> bool:
    """Whether controller ``kind`` runs the integral sliding mode (its registry entry)."""
    return CONTROLLERS[kind].uses_ism


class ControllerCfg(Strict):
    """Which controller runs (the paper's is ism_minmax); the others are baselines.

    ``nominal_model`` is read by the nominal kinds only and ``scenario_cost`` (``mean``: the
    equal-weight sum over the scenarios / N, do-mpc's; ``max``: the worst scenario) by the
    scenario kinds (:data:`SCENARIO_KINDS`) only; the other kinds ignore them, so that one
    configuration serves ``mmctl compare`` over any kinds."""

    kind: ControllerName = Field(default="ism_minmax", description=(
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


class RawConfig(Strict):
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


def validation_error(exc: Any, prefix: tuple = ()) -> ConfigError:
    """The :class:`~mmctl.errors.ConfigError` of a pydantic ``ValidationError`` (its first
    error), the key prefixed by ``prefix`` (the section's place in the file)."""
    err = exc.errors(include_url=False)[0]
    key = key_path((*prefix, *err.get("loc", ())))
    msg = err.get("msg", "invalid value").removeprefix("Value error, ")
    if err.get("type") == "extra_forbidden":
        return ConfigError(key, "a known key (unknown key; check its spelling)", None)
    if err.get("type") == "missing":
        return ConfigError(key, "a value (this key is required)", None)
    return ConfigError(key, msg[0].lower() + msg[1:], err.get("input"))


_PLAIN_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def key_path(loc: tuple) -> str:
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
