"""From a validated :class:`~mmctl.config.Config` to the core objects, and one closed-loop run."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmctl.config import Config
from mmctl.core.controller import MPCSettings
from mmctl.core.controllers import CONTROLLERS, ControllerOptions
from mmctl.core.disturbance import Disturbance
from mmctl.core.ism import ISMLaw, left_inverse
from mmctl.core.models import MultiModel
from mmctl.core.simulate import (
    Controller,
    Recorder,
    Schedule,
    SimulationResult,
    SimulationSettings,
    simulate,
)
from mmctl.core.uncertainty import (
    NoiseGenerator,
    NoiseSpec,
    seeded_schedule,
    simulated_models,
    stream,
)


@dataclass
class Experiment:
    """All the pieces of one run, built from a config (no I/O).

    What is random in a run is drawn here, each element from its own stream of ``seed``
    (:func:`mmctl.core.uncertainty.stream`): the schedule of ``switching.random``
    (``switching_random`` True), the simulated models of ``plant.mismatch`` (``A_true``,
    with ``mismatch_relative``: ||A_true^a - A^a||_2 / ||A^a||_2 per model), and the noise
    (:meth:`noise_generator`, a fresh generator per run). ``plant.true_A`` gives ``A_true``
    as declared.
    """

    config: Config
    model: MultiModel
    ism: ISMLaw
    mpc: MPCSettings
    schedule: Schedule
    disturbance: Disturbance
    sim: SimulationSettings
    unmatched: Disturbance | None = None  # d(t, x), n expressions
    noise: NoiseSpec | None = None
    plant_model: MultiModel | None = None  # the simulated models when they differ from model
    bound: tuple[float, float] = (0.0, 0.0)  # (gamma, delta) of Assumption A2
    switching_random: bool = False  # the schedule was drawn (switching.random)
    A_true: np.ndarray | None = None  # (N, n, n) the simulated models when they differ from A
    mismatch_relative: np.ndarray | None = None  # (N,) their relative distance to A

    def noise_generator(self) -> NoiseGenerator | None:
        """A fresh generator of the run's noise (every run draws the same noise)."""
        if self.noise is None:
            return None
        rng = stream(self.config.cfg.seed, "noise")
        return NoiseGenerator(self.noise, self.model.m, self.sim.step, rng)

    def controller(self) -> Controller:
        """Design the controller of ``controller.kind`` (CARE, discretisation, condensing) and
        return it: the kind's entry in :data:`mmctl.core.controllers.CONTROLLERS` makes it."""
        c = self.config.cfg.controller
        options = ControllerOptions(nominal_model=c.nominal_model, scenario_cost=c.scenario_cost)
        return CONTROLLERS[c.kind].make(self.model, self.mpc, options)

    def run(self, recorder: Recorder, controller: Controller | None = None,
            stop=None) -> SimulationResult:
        ctrl = controller or self.controller()
        plant = self.config.simulated_plant if self.config.simulated_plant is not None else self.plant_model
        noise = self.noise
        return simulate(
            self.model, self.ism, ctrl, self.config.x0, self.schedule, self.disturbance,
            self.sim, recorder, self.config.x_lower, self.config.x_upper, stop=stop,
            plant=plant, u_lower=self.config.u_lower, u_upper=self.config.u_upper,
            unmatched=self.unmatched, noise=self.noise_generator(), bound=self.bound,
            clip=bool(noise is not None and noise.clip_to_delta),
        )


def build(cfg: Config) -> Experiment:
    """The core objects of ``cfg``: each settings dataclass from its config section
    (:meth:`~mmctl.config.CoreSection.to_core`), given the derived fields and what the
    controller kind decides (its registry entry): without ISM (minmax, nominal, multistage) the
    ISM law is off, the MPC predicts with the plant dynamics and the full formulation;
    ism_minmax_full forces the full one."""
    c = cfg.cfg
    kind = CONTROLLERS[c.controller.kind]
    with_ism = kind.uses_ism
    model = MultiModel(cfg.A, cfg.B)
    ism = c.ism.to_core(Bplus=left_inverse(cfg.B), enabled=c.ism.enabled and with_ism)
    # without ISM there are no sliding dynamics to reduce (15): the full formulation
    formulation = (kind.formulation or c.mpc.formulation) if with_ism else "full"
    settings = c.mpc.to_core(
        Q=cfg.Q, R=cfg.R, x_lower=cfg.x_lower, x_upper=cfg.x_upper,
        u0_lower=cfg.u0_lower, u0_upper=cfg.u0_upper,
        dynamics="sliding" if with_ism else "plant", formulation=formulation,
    )
    sim = c.simulation.to_core(Ts=c.mpc.Ts)
    if cfg.simulated_plant is not None:  # one physical plant: alpha only labels the reference point
        schedule = Schedule(np.array([0.0]), np.array([c.plant.reference - 1]))
    elif cfg.switching_spec is not None:
        schedule = Schedule(*seeded_schedule(cfg.switching_spec, c.simulation.duration, cfg.N,
                                             c.seed))
    else:
        schedule = Schedule(*cfg.declared_schedule)
    mismatch = c.plant.mismatch
    A_true, relative = simulated_models(cfg.A, c.seed, mismatch and mismatch.relative,
                                        cfg.true_A)
    d = c.disturbance
    return Experiment(
        cfg, model, ism, settings, schedule,
        Disturbance(cfg.expr, cfg.m, cfg.n), sim,
        unmatched=Disturbance(cfg.unmatched, cfg.n, cfg.n) if cfg.unmatched else None,
        noise=cfg.noise,
        plant_model=MultiModel(A_true, cfg.B) if A_true is not None else None,
        bound=(d.gamma, d.delta) if d is not None else (0.0, 0.0),
        switching_random=cfg.switching_spec is not None, A_true=A_true,
        mismatch_relative=relative,
    )


def sup_disturbance_norm(exp: Experiment, horizon: float | None = None, points: int = 200_001,
                         x: np.ndarray | None = None) -> float:
    """max ||phi(t)||_2 sampled on [0, horizon] (default: the simulated duration, capped);
    an expression in the state is taken at the state ``x`` (default 0: the delta part of
    ||phi|| <= gamma ||x|| + delta). The noise is not included (the run records the sup of the
    phi it applied, summary.json max_norm_phi)."""
    T = horizon if horizon is not None else min(exp.sim.duration, 100.0)
    t = np.linspace(0.0, T, points)
    X = None
    if exp.disturbance.uses_state:
        X = np.broadcast_to(np.zeros(exp.model.n) if x is None else np.asarray(x, dtype=float),
                            (points, exp.model.n))
    phi = exp.disturbance(t, X)
    return float(np.sqrt((phi * phi).sum(axis=1)).max()) if phi.size else 0.0
