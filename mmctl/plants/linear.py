"""``plant.kind: linear``: the multi-model (3) given by its matrices."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from mmctl.errors import ConfigError
from mmctl.fields import Matrices, Matrix, Strict, as_array
from mmctl.plants.base import MAX_MODELS, MAX_STATES, PlantKind, ResolvedPlant


class LinearSection(Strict):
    """The keys of a linear plant."""

    A: Matrices = Field(default=None, description=(
        "linear: the models A^1..A^N of the multi-model (3)."))
    B: Matrix = Field(default=None, description=(
        "linear: the input matrix B, of full column rank (Assumption A3; checked by the `b-*` "
        "findings)."))


class Linear(PlantKind):
    """A^1..A^N and one B, as written; the closed loop integrates them exactly."""

    name = "linear"
    section = LinearSection

    def resolve(self, section: LinearSection, *, simulate: str, switching: bool) -> ResolvedPlant:
        if section.A is None:
            raise ConfigError("plant.A", "a list of N n x n matrices", None)
        if section.B is None:
            raise ConfigError("plant.B", "an n x m matrix", None)
        A = as_array(section.A, "plant.A")
        if A.ndim == 2:
            A = A[None]
        if A.ndim != 3 or A.shape[1] != A.shape[2] or A.shape[1] == 0:
            raise ConfigError("plant.A", "a list of N square n x n matrices", f"shape {A.shape}")
        if A.shape[0] > MAX_MODELS or A.shape[1] > MAX_STATES:
            raise ConfigError("plant.A", f"at most {MAX_MODELS} models of at most "
                              f"{MAX_STATES} states", f"shape {A.shape}")
        B = as_array(section.B, "plant.B")
        if B.ndim != 2 or B.shape[0] != A.shape[1]:
            raise ConfigError("plant.B", f"an n x m matrix with n = {A.shape[1]}",
                              f"shape {B.shape}")
        return ResolvedPlant(self.name, A, B,
                             details={"list_of_matrices": np.ndim(section.A) == 3})

    def model_key(self, plant: ResolvedPlant, a: int) -> str:
        one = plant.A.shape[0] == 1 and not plant.details.get("list_of_matrices")
        return "plant.A" if one else f"plant.A[{a}]"
