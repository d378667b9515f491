"""Plant models: the switched linear multi-model (3) and the four-tank example of Section IV."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mmctl.errors import DesignError


@dataclass(frozen=True)
class MultiModel:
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
        if np.linalg.matrix_rank(B) != B.shape[1]:
            raise DesignError("B must have full column rank (Assumption A3)")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)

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
