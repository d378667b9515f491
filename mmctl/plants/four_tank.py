"""``plant.kind: four_tank``: the quadruple-tank process of Section IV, its multi-model built
from the rows of Table I, and (``plant.simulate: nonlinear``) the physical tanks themselves."""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import Field

from mmctl.core.models import (
    FourTankParameters,
    NonlinearFourTank,
    OperatingPoint,
    four_tank_equilibrium,
    four_tank_multimodel,
    four_tank_time_constants,
)
from mmctl.errors import ConfigError
from mmctl.fields import CoreSection, Finite, Int, Positive
from mmctl.plants.base import PlantKind, ResolvedPlant, Signal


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


class FourTankSection(CoreSection):
    """The keys of the four-tank plant; its physical parameters are a
    :class:`~mmctl.core.models.FourTankParameters`."""

    core: ClassVar[type] = FourTankParameters
    derived: ClassVar[dict[str, str]] = {
        "gamma_a": "plant.gamma[0]", "gamma_b": "plant.gamma[1]",
        "flow_scale": "plant.flow_unit (1/3600 for m3/h, 1 for m3/s)",
    }
    config_only: ClassVar[dict[str, str]] = {
        "gamma": "gamma_a, gamma_b", "flow_unit": "flow_scale",
        "operating_points": "OperatingPointCfg, then the multi-model's A, B",
        "reference": "the simulated plant and the schedule",
        "reference_levels": "the simulated plant", "q_max": "the simulated plant",
    }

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
    reference: Int | None = Field(default=None, ge=1, description=(
        "nonlinear: the operating point (1-based row of `plant.operating_points`) around "
        "which x = h - h_ref and u = q - q_s."))
    reference_levels: Literal["table", "equilibrium"] | None = Field(
        default=None, description=(
            "nonlinear: h_ref is the row's printed levels (`table`, also when absent) or the "
            "levels at which q_s holds the tanks at rest (`equilibrium`)."))
    q_max: list[Positive] | None = Field(default=None, min_length=2, max_length=2, description=(
        "nonlinear: the limits of the two pumps (`plant.flow_unit`)."))

    def parameters(self) -> FourTankParameters:
        """The physical parameters (gamma split into gamma_a, gamma_b; the flow unit's scale)."""
        return self.to_core(gamma_a=self.gamma[0], gamma_b=self.gamma[1],
                            flow_scale=1.0 / 3600.0 if self.flow_unit == "m3/h" else 1.0)

    def points(self) -> list[OperatingPoint]:
        """The rows of Table I."""
        return [o.to_core() for o in self.operating_points]


NONLINEAR_KEYS = ("reference", "reference_levels", "q_max")


class FourTank(PlantKind):
    """N linearisations of the quadruple tank (one per row of Table I) with one B; with
    ``plant.simulate: nonlinear`` the closed loop integrates the tank equations."""

    name = "four_tank"
    section = FourTankSection
    simulates = True
    signals: ClassVar[dict[str, Signal]] = {
        "h": (("t", "state"), "m", "tank levels h (absolute, >= 0) of the nonlinear plant"),
        "q": (("t", "input"), "{u}", "pump flows q, saturated to [0, q_max] (absolute)"),
        "q_out": (("t", "state"), "{u}", "tank outflows a_i sqrt(2 g h_i) (absolute)"),
    }

    def resolve(self, section: FourTankSection, *, simulate: str,
                switching: bool) -> ResolvedPlant:
        for key in ("S", "a", "gamma", "operating_points"):
            if getattr(section, key) is None:
                raise ConfigError(f"plant.{key}", "a value (required for four_tank)", None)
        params, points = section.parameters(), section.points()
        mm = four_tank_multimodel(params, points)
        plant = ResolvedPlant(self.name, mm.A, mm.B, state_unit="m",
                              input_unit=str(section.flow_unit),
                              details={"parameters": params, "points": points})
        if simulate == "linear":
            self.refuse_given(section, NONLINEAR_KEYS, "plant.simulate: nonlinear (this key is "
                              "only used by the nonlinear plant)")
            return plant
        if switching:
            raise ConfigError("switching", "no switching signal with plant.simulate: nonlinear "
                              "(one physical plant; its linearisation follows its levels): remove "
                              "the key", "a schedule")
        N = len(points)
        if section.reference is None:
            raise ConfigError("plant.reference", f"the operating point 1..{N} whose levels and "
                              "flows the deviations x, u are taken from (required for plant."
                              "simulate: nonlinear)", None)
        if section.reference > N:
            raise ConfigError("plant.reference", f"an operating point in 1..{N}",
                              section.reference)
        if section.q_max is None:
            raise ConfigError("plant.q_max", "the two pump limits (flows are saturated to "
                              "[0, q_max]; required for plant.simulate: nonlinear)", None)
        op = section.operating_points[section.reference - 1]
        q_ref = np.array(op.q_s, dtype=float)
        q_max = np.array(section.q_max, dtype=float)
        if np.any(q_ref < 0) or np.any(q_ref > q_max):
            raise ConfigError("plant.q_max", f"pump limits above the reference flows q_s = "
                              f"{q_ref.tolist()}", section.q_max)
        if section.reference_levels in (None, "table"):
            h_ref = np.array(op.h_s, dtype=float)
        else:
            h_ref = four_tank_equilibrium(params, q_ref)
        tank = NonlinearFourTank(params, h_ref, q_ref, q_max)
        plant.simulated = tank
        plant.reference = section.reference - 1
        plant.trace_attrs = {"h_ref": h_ref, "q_ref": q_ref, "q_max": q_max,
                             "flow_unit": section.flow_unit, "h_unit": "m"}
        return plant

    def time_constants(self, plant: ResolvedPlant) -> list[np.ndarray]:
        """tau_i = S / a_i sqrt(2 h_i / g) of each row's linearised tanks."""
        p = plant.details["parameters"]
        return [four_tank_time_constants(p, op.h_s) for op in plant.details["points"]]

    def model_key(self, plant: ResolvedPlant, a: int) -> str:
        return f"plant.operating_points[{a}]"

    def operating_points(self, plant: ResolvedPlant) -> list[dict]:
        """Each row of Table I: x_op = h_s (m), u_op = q_s, and the residual of the tank
        equations there (m/s; the printed rows are not exact equilibria)."""
        params = plant.details["parameters"]
        tank = NonlinearFourTank(params, np.zeros(4), np.zeros(2), np.full(2, np.inf))
        out = []
        for a, op in enumerate(plant.details["points"]):
            h, q = np.array(op.h_s, dtype=float), np.array(op.q_s, dtype=float)
            out.append({"name": f"operating point {a + 1}", "x_op": h, "u_op": q,
                        "residual": float(np.linalg.norm(tank.rhs(h, q)))})
        return out

    def check_x0(self, plant: ResolvedPlant, x0: np.ndarray) -> None:
        tank = plant.simulated
        if tank is not None and np.any(tank.h_ref + x0 < 0):
            raise ConfigError("x0", "initial levels h_ref + x0 >= 0 (plant.simulate: nonlinear, "
                              f"h_ref = {np.round(tank.h_ref, 4).tolist()} m)", x0.tolist())

    def check_nominal_inputs(self, plant: ResolvedPlant, lower: np.ndarray, upper: np.ndarray,
                             key: str) -> None:
        tank = plant.simulated
        if tank is None:
            return
        lo_q, hi_q = -tank.q_ref, tank.q_max - tank.q_ref  # the pumps' range
        if np.any(lower < lo_q - 1e-12) or np.any(upper > hi_q + 1e-12):
            raise ConfigError(key, "a U0 box inside the pump range [-q_ref, q_max - q_ref] = "
                              f"[{np.round(lo_q, 4).tolist()}, {np.round(hi_q, 4).tolist()}] "
                              "(plant.q_max)", f"U0 = [{np.round(lower, 4).tolist()}, "
                              f"{np.round(upper, 4).tolist()}]")
