"""Plant kinds, found through :data:`PLANTS` (``plant.kind`` -> :class:`PlantKind`).

A plant kind is one module: its keys of ``plant:`` (a section model), how they become the
multi-model and (optionally) a simulated physical plant (:class:`ResolvedPlant`), its units,
the signals its simulated plant records in the trace's group ``plant``, and its checks of x0
and U0. Config (:mod:`mmctl.config`), the trace schema and ``mmctl info`` read this registry;
adding a kind is its module plus one line here. The numerical step a simulated plant takes
(numba-compiled with the kernel) is in :mod:`mmctl.core.plants`.
"""

from __future__ import annotations

from mmctl.plants.base import (
    INPUT_UNIT,
    MAX_MODELS,
    MAX_STATES,
    STATE_UNIT,
    PlantKind,
    ResolvedPlant,
    Signal,
)
from mmctl.plants.equations import EquationsKind
from mmctl.plants.four_tank import FourTank
from mmctl.plants.linear import Linear

PLANTS: dict[str, PlantKind] = {k.name: k for k in (Linear(), FourTank(), EquationsKind())}

__all__ = ["INPUT_UNIT", "MAX_MODELS", "MAX_STATES", "PLANTS", "STATE_UNIT", "PlantKind",
           "ResolvedPlant", "Signal"]
