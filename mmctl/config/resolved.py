"""A validated configuration and the arrays derived from it (:class:`Config`)."""

from __future__ import annotations

import math
import warnings

import numpy as np
from pydantic import ValidationError

from mmctl.config.arrays import as_array, as_boxes, as_vector, as_weights
from mmctl.config.files import to_yaml
from mmctl.config.schema import (
    MAX_FINE_STEPS,
    MAX_PREDICTION_ROWS,
    MAX_SCENARIO_VARIABLES,
    SCENARIO_KINDS,
    NoiseCfg,
    RandomSwitchingCfg,
    RawConfig,
    uses_ism,
    validation_error,
)
from mmctl.core.checks import input_matrix_problem
from mmctl.core.disturbance import parse_expression
from mmctl.core.ism import nominal_input_box
from mmctl.core.models import Dimensions
from mmctl.core.uncertainty import (
    MAX_SWITCHES,
    NoiseSpec,
    seeded_schedule,
    simulated_models,
)
from mmctl.errors import ConfigError, ExpressionError
from mmctl.plants import PLANTS


class Config(Dimensions):
    """A validated configuration: the raw mapping, the schema object and derived arrays.

    Attributes
    ----------
    raw
        The resolved mapping (defaults filled in), as written to ``config.yaml``.
    A, B
        (N, n, n) and (n, m) multi-model.
    plant_kind, plant_spec
        The plant kind (:data:`mmctl.plants.PLANTS`) and what it resolved the ``plant:``
        section to (:class:`~mmctl.plants.ResolvedPlant`).
    simulated_plant
        What the closed loop integrates instead of the multi-model (the nonlinear four-tank of
        ``plant.simulate: nonlinear``), or None.
    x0
        (n,) initial state.
    Q, R
        (N, n, n), (N, m, m).
    x_lower, x_upper
        (N, n) per-model state boxes.
    u_lower, u_upper, u0_lower, u0_upper
        (m,) boxes of u and of u0.
    declared_schedule
        (times, models 0-based) of alpha(t) as declared (model 0 from t = 0 without
        ``switching``); None with ``switching.random``, whose validated spec is
        ``switching_spec``: that schedule is drawn by :func:`mmctl.build.build`, not here.
        ``switch_times``, ``switch_models``, ``switching_random``, ``A_true`` and
        ``mismatch_relative`` remain as deprecated names of what build draws.
    true_A
        (N, n, n) the simulated models given by plant.true_A, else None (plant.mismatch is
        drawn by :func:`mmctl.build.build`, not here).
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
        self.x0 = as_vector(c.x0, n, "x0")
        self.plant_kind.check_x0(self.plant_spec, self.x0)
        self._disturbance()
        self._switching(N)
        self._mismatch()
        if c.controller.nominal_model > N:
            raise ConfigError("controller.nominal_model", f"a model index in 1..{N}",
                              c.controller.nominal_model)
        self._ism()
        mp = c.mpc
        self.Q = as_weights(mp.Q, N, n, "mpc.Q", definite=False)
        self.R = as_weights(mp.R, N, m, "mpc.R", definite=True)
        self.x_lower, self.x_upper = as_boxes(mp.x_bounds, N, n, "mpc.x_bounds")
        ul, uu = as_boxes(mp.u_bounds, 1, m, "mpc.u_bounds", per_model=False)
        self.u_lower, self.u_upper = ul[0], uu[0]
        if mp.u0_bounds is None:
            with_ism = c.ism.enabled and uses_ism(c.controller.kind)
            shrink = c.ism.beta_max if with_ism else 0.0
            self.u0_lower, self.u0_upper = nominal_input_box(self.u_lower, self.u_upper, shrink)
            self.u0_source = "derived from mpc.u_bounds by (11)"
            key = "mpc.u_bounds"
            if shrink > 0 and np.any(self.u0_lower >= self.u0_upper):  # a point: u0 cannot move
                raise ConfigError(key, f"a box U wider than 2 ism.beta_max = {2 * shrink:g} in "
                                  "every component (U0 = U shrunk by beta_max, (11), must not be "
                                  "empty or a point); or give mpc.u0_bounds",
                                  f"lower {self.u0_lower.tolist()} upper {self.u0_upper.tolist()}")
        else:
            lo, hi = as_boxes(mp.u0_bounds, N, m, "mpc.u0_bounds")
            self.u0_lower, self.u0_upper = lo.max(axis=0), hi.min(axis=0)
            self.u0_source = "mpc.u0_bounds (intersection over the boxes given)"
            key = "mpc.u0_bounds"
        if np.any(self.u0_lower > self.u0_upper):
            raise ConfigError(key, "a non-empty U0 box (lower <= upper after (11) or after "
                              "intersecting per-model boxes)",
                              f"lower {self.u0_lower.tolist()} upper {self.u0_upper.tolist()}")
        # e.g. the MPC must not plan flows the pumps cannot deliver
        self.plant_kind.check_nominal_inputs(self.plant_spec, self.u0_lower, self.u0_upper, key)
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

    # ---- the draws, under their former names (deprecated: build draws them) ---------------
    def _drawn(self, name: str) -> tuple:
        """What :func:`mmctl.build.build` draws, drawn the same way (the same streams of
        ``seed``), for the deprecated names below."""
        warnings.warn(f"Config.{name} is deprecated: the random elements are drawn by "
                      f"mmctl.build.build(cfg) (Experiment.schedule, A_true, mismatch_relative, "
                      "switching_random)", DeprecationWarning, stacklevel=3)
        c = self.cfg
        times, models = self.declared_schedule or seeded_schedule(
            self.switching_spec, c.simulation.duration, self.N, c.seed)
        mismatch = c.plant.mismatch
        return (times, models,
                *simulated_models(self.A, c.seed, mismatch and mismatch.relative, self.true_A))

    @property
    def switch_times(self) -> np.ndarray:
        """The schedule's switching times: declared (``switching.times``; [0] without
        ``switching``); with ``switching.random`` drawn, deprecated (``build(cfg).schedule``)."""
        declared = self.declared_schedule
        return declared[0] if declared is not None else self._drawn("switch_times")[0]

    @property
    def switch_models(self) -> np.ndarray:
        """The schedule's models, 0-based (as :attr:`switch_times`)."""
        declared = self.declared_schedule
        return declared[1] if declared is not None else self._drawn("switch_models")[1]

    @property
    def switching_random(self) -> bool:
        """Deprecated: ``build(cfg).switching_random``."""
        warnings.warn("Config.switching_random is deprecated: build(cfg).switching_random",
                      DeprecationWarning, stacklevel=2)
        return self.switching_spec is not None

    @property
    def A_true(self) -> np.ndarray | None:
        """Deprecated: ``build(cfg).A_true`` (the simulated models)."""
        return self._drawn("A_true")[2]

    @property
    def mismatch_relative(self) -> np.ndarray | None:
        """Deprecated: ``build(cfg).mismatch_relative``."""
        return self._drawn("mismatch_relative")[3]

    def trace_bytes(self) -> int:
        """The estimated size of traces.h5: 8 bytes a value (alpha 2) of each recorded fine
        step (t, x, u, u0, u1, s, phi, alpha, d of an unmatched disturbance, and h, q, q_out
        of the nonlinear plant) plus
        the mpc rows (t, x, u0, U, mu, J_models and 14 scalar fields, text ones counted 16
        bytes). Within a factor 1.5 of the file (tests/trace/test_size_limits.py)."""
        sim, mp = self.cfg.simulation, self.cfg.mpc
        n, m, N = self.n, self.m, self.N
        steps = round(sim.duration / sim.step)
        fine_row = 8 * (1 + n + 5 * m) + 2
        if self.simulated_plant is not None:  # the plant group: its signals of n or m columns
            fine_row += 8 * sum(n if dims[-1] == "state" else m
                                for dims, _, _ in self.plant_kind.signals.values())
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
        """plant.mismatch or plant.true_A: checked (the controller keeps A; build draws the
        mismatch)."""
        p = self.cfg.plant
        self.true_A = None
        if p.mismatch is not None and p.true_A is not None:
            raise ConfigError("plant.true_A", "either plant.mismatch or plant.true_A, not both",
                              "both")
        key = "plant.mismatch" if p.mismatch is not None else "plant.true_A"
        if (p.mismatch is not None or p.true_A is not None) and self.simulated_plant is not None:
            raise ConfigError(key, "no model mismatch with plant.simulate: nonlinear (the "
                              "physical plant is simulated, not the models: its mismatch is its "
                              "nonlinearity); use plant.simulate: linear", "a mismatch")
        if p.mismatch is not None:
            self._seed()  # drawn from it by build
        elif p.true_A is not None:
            A = as_array(p.true_A, "plant.true_A")
            if A.ndim == 2 and self.N == 1:
                A = A[None]
            if A.shape != self.A.shape:
                raise ConfigError("plant.true_A", f"a list of N = {self.N} matrices of "
                                  f"{self.n} x {self.n} (the simulated models)", f"shape {A.shape}")
            self.true_A = A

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
        """The plant kind's section, checked and resolved by its registry entry
        (:data:`mmctl.plants.PLANTS`): the multi-model and the simulated plant, if any."""
        p = self.cfg.plant
        kind = PLANTS[p.kind]
        own = kind.section.model_fields
        for other in PLANTS.values():
            for key, info in other.section.model_fields.items():
                if key not in own and getattr(p, key) != info.default:
                    raise ConfigError(f"plant.{key}", f"no {key} with plant.kind: {p.kind} (a "
                                      f"key of plant.kind: {other.name})", getattr(p, key))
        if p.simulate != "linear" and not kind.simulates:
            able = ", ".join(k for k, v in PLANTS.items() if v.simulates)
            raise ConfigError("plant.simulate", f"linear (a nonlinear plant exists only for "
                              f"plant.kind: {able})", p.simulate)
        try:  # the keys two kinds declare differently are validated here (schema.PlantCfg)
            section = kind.section.model_validate({k: getattr(p, k) for k in own})
        except ValidationError as exc:
            raise validation_error(exc, ("plant",)) from None
        dumped = section.model_dump(mode="python")
        for key in own:  # the keys PlantCfg kept as written: resolved as every other key is
            if isinstance(getattr(p, key), (list, dict)):
                self.raw["plant"][key] = dumped[key]
        plant = kind.resolve(section, simulate=p.simulate,
                             switching=self.cfg.switching is not None)
        if plant.B.shape[1] == 0:
            raise ConfigError("plant.B", "at least one input column (m >= 1)",
                              f"shape {plant.B.shape}")
        require_usable_input_matrix(plant.B)  # rank (Assumption A3), conditioning, scale
        self.plant_kind, self.plant_spec = kind, plant
        self.A, self.B = plant.A, plant.B
        self.simulated_plant = plant.simulated

    def _switching(self, N: int) -> None:
        sw = self.cfg.switching
        self.switching_spec = None
        if sw is None:
            self.declared_schedule = (np.array([0.0]), np.array([0]))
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
        self.declared_schedule = (np.array(sw.times, dtype=float), np.array(sw.models, dtype=int) - 1)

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
        self._seed()  # drawn from it by build
        self.switching_spec = rs.to_core()
        self.declared_schedule = None


def require_usable_input_matrix(B: np.ndarray) -> None:
    """Raise :class:`~mmctl.errors.ConfigError` on ``plant.B`` when B has no usable left
    inverse (:func:`mmctl.core.checks.input_matrix_problem`: rank, conditioning, scale)."""
    p = input_matrix_problem(B)
    if p is not None:
        raise ConfigError("plant.B", f"{p.expected} [{p.code}]", p.got)
