"""The value types of configuration sections, below the config and plant packages that use
them (a plant module declares its own section with them, :mod:`mmctl.plants`).

Scalars: :data:`Int` (no true/false for 1/0), :data:`Finite`, :data:`Positive`,
:data:`NonNeg`. Arrays and boxes (the types plain pydantic does not say): :data:`Matrix`,
:data:`Matrices`, :data:`Weight`, :data:`Box`, :data:`Boxes`, :data:`Amplitudes`: each
``Annotated`` type's validator checks the *form* of a value (numbers in a rectangular nested
list, the keys of a box, a weight's three forms) and owns the error a user sees (``plant.A:
expected numbers in a regular (rectangular) nested list, got ...``). The value itself is kept
as written (lists, mappings), so the resolved ``config.yaml`` and the config hash are those of
the file; what depends on the plant's dimensions (n x n, N boxes, m amplitudes) is checked
when :class:`~mmctl.config.Config` turns the values into arrays (:mod:`mmctl.config.arrays`),
which names the entry (``mpc.Q.per_model[1]``). Sections: :class:`Strict` (unknown keys
refused) and :class:`CoreSection` (a section that configures one core dataclass).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from mmctl.errors import ConfigError


def _no_bool(v: Any) -> Any:
    if isinstance(v, bool):  # pydantic's lax mode would read true as 1
        raise ValueError("an integer (not true/false)")
    return v


Int = Annotated[int, BeforeValidator(_no_bool)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class Strict(BaseModel):
    """A section whose unknown keys are refused and whose defaults are validated."""

    model_config = ConfigDict(extra="forbid", validate_default=True)


def core_defaults(cls: type) -> dict[str, Any]:
    """name -> default of each field of the core dataclass ``cls`` that has one (the defaults
    of the config keys of the same name: written once, in the core)."""
    return {f.name: f.default for f in dataclasses.fields(cls)
            if f.default is not dataclasses.MISSING}


class CoreSection(Strict):
    """A section that configures one core dataclass, ``core``.

    Every field of ``core`` is either a key of this section of the same name (copied as it is,
    a list as a tuple) or one of ``derived`` (name -> where its value comes from, passed to
    :meth:`to_core`); every key of this section is either a field of ``core`` or one of
    ``config_only`` (name -> why the core does not take it).
    """

    core: ClassVar[type]
    derived: ClassVar[dict[str, str]] = {}
    config_only: ClassVar[dict[str, str]] = {}

    def to_core(self, **values: Any) -> Any:
        """``core`` built from the fields shared by name and ``values``: every derived field,
        and any shared one whose value the caller decides instead (e.g. mpc.formulation forced
        to full)."""
        names = [f.name for f in dataclasses.fields(self.core)]
        missing = [k for k in self.derived if k not in values]
        unknown = [k for k in values if k not in names]
        if missing or unknown:
            raise TypeError(f"{type(self).__name__}.to_core: derived fields missing {missing}, "
                            f"not fields of {self.core.__name__} {unknown}")
        shared = {k: _frozen(getattr(self, k)) for k in names if k not in values}
        return self.core(**shared, **values)


def _frozen(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value



_NUMBERS = "numbers in a regular (rectangular) nested list"


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _shape(v: object) -> tuple[int, ...] | None:
    """The shape of a rectangular nested list of numbers, or None when it is not one."""
    if _is_number(v):
        return ()
    if not isinstance(v, list):
        return None
    shapes = {_shape(x) for x in v}
    if len(shapes) > 1 or None in shapes:
        return None
    return (len(v), *shapes.pop()) if shapes else (0,)


def _finite(v: object) -> bool:
    if isinstance(v, list):
        return all(_finite(x) for x in v)
    return isinstance(v, int) or math.isfinite(v)  # type: ignore[arg-type]  (an int of any size)


def _matrix(v: object) -> object:
    """A matrix or a list of matrices: finite numbers in a rectangular nested list."""
    if v is None:
        return v
    shape = _shape(v)
    if shape is None or not shape:
        raise ValueError(_NUMBERS)
    if not _finite(v):
        raise ValueError("finite numbers")
    return v


def _weight(v: object) -> object:
    """One weight (a scalar, a diagonal, a matrix), a list of N matrices or {per_model: [...]}."""
    if isinstance(v, dict):
        if set(v) != {"per_model"}:
            raise ValueError("a weight: a scalar, a diagonal, a matrix, or {per_model: [W1, ..., "
                             "WN]} (a mapping has the one key per_model)")
        items = v["per_model"]
        if not isinstance(items, list) or not items:
            raise ValueError("{per_model: [W1, ..., WN]}: a list of weights")
        for w in items:
            _one_weight(w)
        return v
    return _one_weight(v)


def _one_weight(v: object) -> object:
    shape = _shape(v)
    if shape is None:
        mixed = isinstance(v, list) and any(_is_number(x) for x in v) and \
            any(isinstance(x, list) for x in v)
        raise ValueError("a weight: a scalar, a diagonal (a list of numbers) or a matrix, "
                         "numbers in a regular (rectangular) nested list" +
                         (" (not a list mixing numbers and lists)" if mixed else ""))
    if not _finite(v):
        raise ValueError("finite numbers")
    return v


def _bound(side: str, v: object) -> None:
    if v is None:
        return
    shape = _shape(v)
    if shape is None or len(shape) > 1:
        raise ValueError(f"{side}: a number or a list of numbers")
    values = v if isinstance(v, list) else [v]
    if any(isinstance(x, float) and math.isnan(x) for x in values):
        raise ValueError(f"{side}: numbers (not NaN; .inf is allowed)")


def _box(v: object) -> object:
    """{lower, upper}: numbers or lists of numbers (.inf allowed), either side optional."""
    if v is None:
        return v
    if not isinstance(v, dict):
        raise ValueError("a mapping {lower: [...], upper: [...]}")
    for side in ("lower", "upper"):  # another key is refused by name where N and k are known
        _bound(side, v.get(side))
    return v


def _boxes(v: object) -> object:
    """One box, or a list of boxes (one per model)."""
    if isinstance(v, list):
        if not v:
            raise ValueError("a mapping {lower: [...], upper: [...]} or a list of N of them")
        for b in v:
            _box(b)
        return v
    return _box(v)


def _amplitudes(v: object) -> object:
    """A number or a list (one per input): the form; that each is a positive finite number is
    checked by Config, which names the entry (``disturbance.noise.std[1]``)."""
    if v is None or isinstance(v, list) or _is_number(v):
        return v
    raise ValueError("a positive number, or a list of positive numbers (one per input)")


Matrix = Annotated[object, BeforeValidator(_matrix),
                   Field(json_schema_extra={"doc_type": "n x m matrix"})]
"""A matrix: finite numbers in a rectangular nested list (``plant.B``)."""

Matrices = Annotated[object, BeforeValidator(_matrix),
                     Field(json_schema_extra={"doc_type": "list of N n x n matrices"})]
"""A list of N square matrices (``plant.A``, ``plant.true_A``; one matrix when N = 1)."""

Weight = Annotated[object, BeforeValidator(_weight),
                   Field(json_schema_extra={"doc_type": "weight (see description)"})]
"""A weight of (13): a scalar, a diagonal, a matrix, a list of N matrices or per_model."""

Box = Annotated[object, BeforeValidator(_box), Field(json_schema_extra={"doc_type": "box"})]
"""A box {lower, upper} (``mpc.u_bounds``)."""

Boxes = Annotated[object, BeforeValidator(_boxes),
                  Field(json_schema_extra={"doc_type": "box or list of N boxes"})]
"""One box or one per model (``mpc.x_bounds``, ``mpc.u0_bounds``)."""

Amplitudes = Annotated[object, BeforeValidator(_amplitudes),
                       Field(json_schema_extra={"doc_type": "number > 0 or list of m"})]
"""A positive number or one per input (``disturbance.noise.std``, ``amplitude``)."""


def as_array(value: object, key: str) -> np.ndarray:
    """A validated matrix value (:data:`Matrix`, :data:`Matrices`, or any nested list of
    numbers) as a float array; a ConfigError on ``key`` when it is not rectangular or finite."""
    try:
        arr = np.array(value, dtype=float)
    except (ValueError, TypeError, OverflowError):
        raise ConfigError(key, _NUMBERS, value) from None
    if arr.size and not np.all(np.isfinite(arr)):
        raise ConfigError(key, "finite numbers", value)
    return arr
