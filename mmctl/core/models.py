"""Plant models: the switched linear multi-model (3) and the four-tank example of Section IV."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mmctl.core.checks import input_matrix_problem
from mmctl.core.ism import left_inverse
from mmctl.errors import DesignError


class Dimensions:
    """N, n, m of anything holding the stack A (N, n, n) and B (n, m) of a multi-model."""

    A: np.ndarray
    B: np.ndarray

    @property
    def N(self) -> int:
        """Number of models."""
        return self.A.shape[0]

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[1]

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.B.shape[1]


@dataclass(frozen=True)
class MultiModel(Dimensions):
    """Multi-model x' = A^alpha x + B (u + phi), alpha in {1..N}, eq. (3).

    Attributes
    ----------
    A
        Array of shape (N, n, n): the N dynamics matrices A^1..A^N.
    B
        Array of shape (n, m), common to all models, full column rank (Assumption A3).
    """

    A: np.ndarray
    B: np.ndarray

    def __post_init__(self) -> None:
        A = np.asarray(self.A, dtype=float)
        B = np.asarray(self.B, dtype=float)
        if A.ndim != 3 or A.shape[1] != A.shape[2]:
            raise DesignError(f"A must have shape (N, n, n), got {A.shape}")
        if B.ndim != 2 or B.shape[0] != A.shape[1]:
            raise DesignError(f"B must have shape (n, m) with n = {A.shape[1]}, got {B.shape}")
        problem = input_matrix_problem(B)
        if problem is not None:
            raise DesignError(f"B: expected {problem.expected}, got {problem.got}")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)



@dataclass(frozen=True)
class FourTankParameters:
    """Physical parameters of the quadruple-tank process (Section IV).

    Attributes
    ----------
    S
        Cross section of every tank, m^2.
    a
        Discharge areas a_1..a_4, m^2.
    g
        Gravity, m/s^2.
    gamma_a, gamma_b
        Ratios of the three-way valves of pumps a and b.
    flow_scale
        Factor that converts the input unit to m^3/s: 1/3600 for flows in m^3/h (the
        reading under which the paper's numbers are consistent, see docs/paper-notes.md),
        1 for m^3/s.
    """

    S: float
    a: tuple[float, float, float, float]
    g: float
    gamma_a: float
    gamma_b: float
    flow_scale: float = 1.0 / 3600.0


@dataclass(frozen=True)
class OperatingPoint:
    """One row of Table I: linearisation levels/flows and steady-state levels/flows."""

    h_lin: tuple[float, float]
    q_lin: tuple[float, float]
    h_s: tuple[float, float, float, float]
    q_s: tuple[float, float]


def four_tank_time_constants(p: FourTankParameters, h: Sequence[float]) -> np.ndarray:
    """Time constants tau_i = S / a_i * sqrt(2 h_i / g) of the linearised tanks, seconds."""
    h = np.asarray(h, dtype=float)
    return p.S / np.asarray(p.a) * np.sqrt(2.0 * h / p.g)


def four_tank_A(p: FourTankParameters, h: Sequence[float]) -> np.ndarray:
    """Linearised dynamics matrix of Section IV at steady-state levels ``h`` (4 entries)."""
    tau = four_tank_time_constants(p, h)
    return np.array(
        [
            [-1 / tau[0], 0.0, 1 / tau[2], 0.0],
            [0.0, -1 / tau[1], 0.0, 1 / tau[3]],
            [0.0, 0.0, -1 / tau[2], 0.0],
            [0.0, 0.0, 0.0, -1 / tau[3]],
        ]
    )


def four_tank_B(p: FourTankParameters) -> np.ndarray:
    """Input matrix Gamma * flow_scale / S, with Gamma the valve split of Section IV."""
    ga, gb = p.gamma_a, p.gamma_b
    gamma = np.array([[ga, 0.0], [0.0, gb], [0.0, 1.0 - gb], [1.0 - ga, 0.0]])
    return gamma * p.flow_scale / p.S


def four_tank_multimodel(
    p: FourTankParameters, points: Sequence[OperatingPoint]
) -> MultiModel:
    """Multi-model of the four-tank process, one A^alpha per operating point (Table I).

    The time constants of model alpha use the four steady-state levels h_s1..h_s4 of its row.
    """
    A = np.stack([four_tank_A(p, op.h_s) for op in points])
    return MultiModel(A=A, B=four_tank_B(p))


@dataclass(frozen=True)
class NonlinearFourTank:
    """The physical quadruple-tank process behind the linearisations of Section IV.

    With levels h (m) and pump flows q (in the input unit, m^3/h by default),

        S h_1' = -a_1 sqrt(2 g h_1) + a_3 sqrt(2 g h_3) + gamma_a q_a c
        S h_2' = -a_2 sqrt(2 g h_2) + a_4 sqrt(2 g h_4) + gamma_b q_b c
        S h_3' = -a_3 sqrt(2 g h_3) + (1 - gamma_b) q_b c
        S h_4' = -a_4 sqrt(2 g h_4) + (1 - gamma_a) q_a c

    with c = ``flow_scale`` (1/3600 for m^3/h). Its Jacobian at (h_s, q) is exactly the
    A^alpha, B of :func:`four_tank_A` and :func:`four_tank_B`. The deviation variables the
    controller sees are x = h - h_ref and u = q - q_ref around one reference point.

    Attributes
    ----------
    params
        Physical parameters.
    h_ref, q_ref
        Levels (4,) and flows (2,) the deviations x and u are taken from.
    q_max
        Pump limits (2,), input unit; the flows are saturated to [0, q_max].
    """

    params: FourTankParameters
    h_ref: np.ndarray
    q_ref: np.ndarray
    q_max: np.ndarray

    # tank k drains into tank DRAIN[k] (-1: out of the process); upper tanks have the
    # higher indices, so processing the tanks from the last one down sees every inflow
    DRAIN = (-1, -1, 0, 1)

    @property
    def split(self) -> np.ndarray:
        """Valve matrix Gamma (4, 2): the share of each pump's flow that enters each tank."""
        ga, gb = self.params.gamma_a, self.params.gamma_b
        return np.array([[ga, 0.0], [0.0, gb], [0.0, 1.0 - gb], [1.0 - ga, 0.0]])

    def outflows(self, h: np.ndarray) -> np.ndarray:
        """Torricelli outflows a_i sqrt(2 g h_i), m^3/s (zero for an empty tank)."""
        p = self.params
        return np.asarray(p.a) * np.sqrt(2.0 * p.g * np.maximum(np.asarray(h, float), 0.0))

    def rhs(self, h: np.ndarray, q: np.ndarray) -> np.ndarray:
        """dh/dt (m/s) at levels ``h`` and pump flows ``q`` (input unit), no saturation."""
        out = self.outflows(h)
        inflow = self.split @ np.asarray(q, float) * self.params.flow_scale
        for k, d in enumerate(self.DRAIN):
            if d >= 0:
                inflow[d] += out[k]
        return (inflow - out) / self.params.S

    def drift(self) -> tuple[np.ndarray, np.ndarray]:
        """dh/dt at x = 0, u = 0 split as B (B+ f) + (I - B B+) f: returns the matched part
        B+ f (input unit, what the ISM must reject besides phi) and the unmatched part (m/s,
        what leaves an offset). Both vanish when h_ref is an equilibrium of q_ref."""
        B = four_tank_B(self.params)
        f = self.rhs(self.h_ref, self.q_ref)
        matched = left_inverse(B) @ f
        return matched, f - B @ matched


def four_tank_equilibrium(p: FourTankParameters, q: Sequence[float]) -> np.ndarray:
    """Levels (4,) at which constant pump flows ``q`` hold the nonlinear plant at rest.

    Closed form: the lower tanks 3, 4 balance their pump share, then tanks 1, 2 their pump
    share plus the flow from above (a_i sqrt(2 g h_i) = inflow_i).
    """
    a = np.asarray(p.a)
    c = p.flow_scale
    qa, qb = float(q[0]), float(q[1])
    f3 = (1.0 - p.gamma_b) * qb * c
    f4 = (1.0 - p.gamma_a) * qa * c
    f1 = p.gamma_a * qa * c + f3
    f2 = p.gamma_b * qb * c + f4
    flows = np.array([f1, f2, f3, f4])
    return (flows / a) ** 2 / (2.0 * p.g)
