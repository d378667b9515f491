"""The controller kinds: the one registry that the configuration schema, the builder, the
linter, ``mmctl compare`` and the CLI help read (``controller.kind``).

Adding a controller kind is its module in :mod:`mmctl.core` plus one :class:`ControllerKind`
line in :data:`CONTROLLERS` (and its tests and a docs line): the schema's allowed values, the
ISM switch, the forced formulation and the options it reads all come from that line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

from mmctl.core.models import MultiModel
from mmctl.core.settings import MPCSettings

# Each ``make`` imports its controller module when it is called: they load scipy and the QP
# solvers (piqp, clarabel), which the light commands (validate, info, --help) and the
# configuration schema, which reads this registry, do not need.


@dataclass(frozen=True)
class ControllerOptions:
    """The ``controller.*`` keys besides ``kind``: ``nominal_model`` (1-based, the nominal
    kinds) and ``scenario_cost`` (``mean`` or ``max``, the scenario kinds)."""

    nominal_model: int = 1
    scenario_cost: Literal["mean", "max"] = "mean"


Make = Callable[[MultiModel, MPCSettings, ControllerOptions], object]


@dataclass(frozen=True)
class ControllerKind:
    """One ``controller.kind``.

    Attributes
    ----------
    name
        The value of ``controller.kind``.
    summary
        One line for the CLI help and docs.
    uses_ism
        Whether the integral sliding mode runs (u = u0 + u1, U0 = U shrunk by beta_max (11),
        the MPC predicts with the sliding dynamics Abar^a (7)); else u = u0 on the plant A^a.
    make
        (model, settings, options) -> the controller (designed: CARE, discretisation,
        condensing).
    formulation
        A formulation the kind forces (``full``), or None for ``mpc.formulation``. A kind
        without ISM always predicts with the full formulation (the reduction (15) needs the
        sliding dynamics).
    options
        The ``controller.*`` keys it reads (the others are ignored, so that one configuration
        serves ``mmctl compare`` over any kinds).
    """

    name: str
    summary: str
    uses_ism: bool
    make: Make
    formulation: Literal["reduced", "full"] | None = None
    options: tuple[str, ...] = ()


def _minmax(model: MultiModel, st: MPCSettings, opt: ControllerOptions):
    from mmctl.core.controller import MinMaxMPC, design

    return MinMaxMPC(design(model, st))


def _nominal(model: MultiModel, st: MPCSettings, opt: ControllerOptions):
    """MPC on one model (controller.nominal_model) of the multi-model."""
    from mmctl.core.controller import MinMaxMPC, SubsetController, design

    k = opt.nominal_model - 1
    sub = MultiModel(model.A[k : k + 1], model.B)
    st = replace(st, Q=st.Q[k : k + 1], R=st.R[k : k + 1], x_lower=st.x_lower[k : k + 1],
                 x_upper=st.x_upper[k : k + 1])
    return SubsetController(MinMaxMPC(design(sub, st, labels=(k + 1,))), [k], model.N)


def _exact(model: MultiModel, st: MPCSettings, opt: ControllerOptions):
    from mmctl.core.controller import design
    from mmctl.core.exact import ExactMinMaxMPC

    return ExactMinMaxMPC(design(model, st))


def _multistage(model: MultiModel, st: MPCSettings, opt: ControllerOptions):
    from mmctl.core.controller import design
    from mmctl.core.multistage import MultistageMPC

    return MultistageMPC(design(model, st), opt.scenario_cost)


CONTROLLERS: dict[str, ControllerKind] = {k.name: k for k in (
    ControllerKind("ism_minmax", "the paper's: ISM + min-max MPC on the reduced sliding "
                   "multi-model ((n-m)N+m states)", True, _minmax),
    ControllerKind("ism_minmax_full", "ISM + min-max MPC on the nN extended system (the same "
                   "optimum as ism_minmax)", True, _minmax, formulation="full"),
    ControllerKind("ism_minmax_exact", "ISM + the exact constrained min-max (a Clarabel SOCP "
                   "per sample; its multipliers are mu)", True, _exact),
    ControllerKind("minmax", "min-max MPC on the plant models, no ISM", False, _minmax),
    ControllerKind("ism_nominal", "ISM + MPC on one nominal model", True, _nominal,
                   options=("nominal_model",)),
    ControllerKind("nominal", "MPC on one nominal model, no ISM", False, _nominal,
                   options=("nominal_model",)),
    ControllerKind("multistage", "scenario MPC (robust horizon 1) over the plant models A^a, "
                   "no ISM", False, _multistage, options=("scenario_cost",)),
    ControllerKind("ism_multistage", "ISM + scenario MPC over the sliding dynamics Abar^a",
                   True, _multistage, options=("scenario_cost",)),
)}
