"""What a plant kind provides (:class:`PlantKind`) and what it resolves to (:class:`ResolvedPlant`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mmctl.errors import ConfigError
from mmctl.fields import Strict

MAX_STATES = 200  # states n of a model
MAX_MODELS = 256  # models N
STATE_UNIT = "state unit"  # what a plant without declared units gets
INPUT_UNIT = "input unit"

# a trace signal: (dims, unit, description); "{x}", "{u}" in a unit are the state, input unit
Signal = tuple[tuple[str, ...], str, str]


@dataclass
class ResolvedPlant:
    """A plant section checked and turned into arrays (no random draw: those are build's).

    Attributes
    ----------
    kind
        The plant kind (a key of :data:`mmctl.plants.PLANTS`).
    A, B
        (N, n, n) and (n, m): the multi-model (3) the controller uses, in deviation variables.
    simulated
        What the closed loop integrates instead of the multi-model (an object
        :func:`mmctl.core.plants.as_plant` accepts, e.g. a
        :class:`~mmctl.core.models.NonlinearFourTank`), or None: the multi-model itself.
    reference
        With ``simulated``, the 0-based model whose operating point the deviations x, u are
        taken around: the schedule is that model for the whole run (one physical plant).
    state_unit, input_unit
        The units of x and u (trace attributes, figure labels).
    state_names, input_names, state_units, input_units
        The declared name and unit of each state and input (None: not declared; then x1..xn,
        u1..um and the one ``state_unit``, ``input_unit``).
    trace_attrs
        The attributes of the trace's group ``plant`` (None: no group).
    details
        What the kind keeps for its own hooks (e.g. the four-tank's parameters and points).
    """

    kind: str
    A: np.ndarray
    B: np.ndarray
    simulated: Any = None
    reference: int | None = None
    state_unit: str = STATE_UNIT
    input_unit: str = INPUT_UNIT
    trace_attrs: dict | None = None
    details: dict = field(default_factory=dict)
    state_names: tuple[str, ...] | None = None
    input_names: tuple[str, ...] | None = None
    state_units: tuple[str, ...] | None = None
    input_units: tuple[str, ...] | None = None

    def states(self) -> list[dict]:
        """``[{name, unit}]`` of the states (declared, else x1..xn in ``state_unit``)."""
        n = self.A.shape[1]
        names = self.state_names or tuple(f"x{i + 1}" for i in range(n))
        units = self.state_units or (self.state_unit,) * n
        return [{"name": a, "unit": b} for a, b in zip(names, units, strict=True)]

    def inputs(self) -> list[dict]:
        """``[{name, unit}]`` of the inputs (declared, else u1..um in ``input_unit``)."""
        m = self.B.shape[1]
        names = self.input_names or tuple(f"u{i + 1}" for i in range(m))
        units = self.input_units or (self.input_unit,) * m
        return [{"name": a, "unit": b} for a, b in zip(names, units, strict=True)]


class PlantKind:
    """A plant kind: its keys of ``plant:``, how they become a :class:`ResolvedPlant`, and the
    signals its simulated plant records. A new kind is one module defining a subclass and one
    line in :data:`mmctl.plants.PLANTS`.

    Class attributes
    ----------------
    name
        ``plant.kind``.
    section
        A :class:`~mmctl.fields.Strict` model of the kind's own keys of ``plant:`` (all
        optional: which are required is the kind's check, so that the message can say for which
        kind); the keys every kind has (kind, simulate, mismatch, true_A) are not in it.
    simulates
        Whether ``plant.simulate: nonlinear`` exists for the kind (it has a physical plant).
    signals
        The datasets of the trace's group ``plant`` its simulated plant records (name ->
        :data:`Signal`), in the order of its ``extras`` (:mod:`mmctl.core.plants`).
    """

    name: ClassVar[str]
    section: ClassVar[type[Strict]]
    simulates: ClassVar[bool] = False
    signals: ClassVar[dict[str, Signal]] = {}

    def resolve(self, section: Any, *, simulate: str, switching: bool) -> ResolvedPlant:
        """Check the kind's keys (raise :class:`~mmctl.errors.ConfigError` naming one) and
        return the plant.

        Parameters
        ----------
        section
            An instance of :attr:`section` with the given keys.
        simulate
            ``plant.simulate``: ``linear`` or (a kind that :attr:`simulates`) ``nonlinear``.
        switching
            Whether the configuration has a ``switching`` section.
        """
        raise NotImplementedError

    @staticmethod
    def refuse_given(section: Any, keys: tuple[str, ...], expected: str) -> None:
        """A ConfigError on the first of ``keys`` the section gives (not None): the key is
        ``plant.KEY``, ``expected`` what would make it meaningful."""
        for key in keys:
            if getattr(section, key, None) is not None:
                raise ConfigError(f"plant.{key}", expected, getattr(section, key))

    def time_constants(self, plant: ResolvedPlant) -> list[np.ndarray] | None:
        """Per model, the time constants [s] ``mmctl info`` prints instead of the eigenvalues
        of A^a, for a kind that has them; None by default (the eigenvalues are printed)."""
        return None

    def model_key(self, plant: ResolvedPlant, a: int) -> str:
        """The config key that defines model ``a`` (0-based, as list items are named in
        messages)."""
        return f"plant.A[{a}]"

    def operating_points(self, plant: ResolvedPlant) -> list[dict]:
        """Per model: ``{name, x_op, u_op, residual}``, the point it linearises the plant at
        (absolute values in the plant's units) and ||f(x_op, u_op)||_2 there (what ``info
        --json`` reports). By default the model itself: x_op = 0, u_op = 0, residual 0 (a
        linear model is at rest at the origin of its deviation variables)."""
        n, m = plant.A.shape[1], plant.B.shape[1]
        return [{"name": f"model {a + 1}", "x_op": np.zeros(n), "u_op": np.zeros(m),
                 "residual": 0.0} for a in range(plant.A.shape[0])]

    def findings(self, plant: ResolvedPlant) -> list[tuple[str, str, str]]:
        """The warnings of ``validate`` about the plant itself: ``(code, key, message)`` each,
        the code one of :data:`mmctl.diagnostics.CODES`; by default none."""
        return []

    def check_x0(self, plant: ResolvedPlant, x0: np.ndarray) -> None:
        """Refuse (:class:`~mmctl.errors.ConfigError` on ``x0``) an initial state the plant
        cannot start from; by default every x0 is accepted."""

    def check_nominal_inputs(self, plant: ResolvedPlant, lower: np.ndarray, upper: np.ndarray,
                             key: str) -> None:
        """Refuse (a ConfigError on ``key``) a box U0 of u0 the plant cannot apply; by default
        every box is accepted."""
