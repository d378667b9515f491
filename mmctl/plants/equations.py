"""``plant.kind: equations``: a nonlinear plant x' = f(x, u) declared by its equations, its
multi-model the exact Jacobians at the operating points, and (``plant.simulate: nonlinear``)
f itself integrated by the fine-step kernel.

The n expressions of ``plant.f`` are in the safe language of ``disturbance.expr``
(:mod:`mmctl.core.disturbance`) over a declared symbol table: the state names, the input names
and the parameters (folded in as numbers; an operating point may override some). Nothing is
evaluated as Python. Model a is (A^a, B^a) = (df/dx, df/du) at (x_op^a, u_op^a), by symbolic
differentiation of the checked tree (:mod:`mmctl.core.symbolic`), in the deviation variables
x - x_op^a, u - u_op^a. One B for all models is required for now (a B that changes with the
model is issue 21 part 2): different B^a are refused, naming the points.
"""

from __future__ import annotations

import re
from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import Field

from mmctl.core.disturbance import RESERVED
from mmctl.core.equations import Equations
from mmctl.errors import ConfigError, ExpressionError
from mmctl.fields import Finite, Int, NonNeg, Strict
from mmctl.plants.base import (
    INPUT_UNIT,
    MAX_MODELS,
    MAX_STATES,
    STATE_UNIT,
    PlantKind,
    ResolvedPlant,
    Signal,
)

EQUILIBRIUM_TOL = 1e-6  # default plant.equilibrium_tol: ||f(x_op, u_op)||_2, state unit / s
B_RTOL = 1e-9  # B^a equal to B^1 within this, relative to max |B^1| (rounding of f's constants)
MAX_PARAMS = 1000
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,39}$")

Name = Annotated[str, Field(min_length=1, max_length=40)]
Unit = Annotated[str, Field(max_length=40)]


class StateCfg(Strict):
    """One state: its name (a symbol of ``plant.f``) and unit."""

    name: Name = Field(description="equations: the state's name, a symbol of `plant.f`.")
    unit: Unit = Field(default="", description="equations: its unit (labels, trace attributes).")


class InputCfg(Strict):
    """One input: its name, unit and (for the simulated plant) its physical limits."""

    name: Name = Field(description="equations: the input's name, a symbol of `plant.f`.")
    unit: Unit = Field(default="", description="equations: its unit.")
    lower: Finite | None = Field(default=None, description=(
        "equations, nonlinear: the lowest absolute input the plant can apply (the simulated "
        "input is saturated to it); absent: none."))
    upper: Finite | None = Field(default=None, description=(
        "equations, nonlinear: the highest absolute input (saturation); absent: none."))


class PointCfg(Strict):
    """One operating point of an equations plant: one model."""

    name: Name | None = Field(default=None, description=(
        "equations: the point's name (info, messages); absent: `point k`."))
    x: list[Finite] = Field(description="equations: the state at the point (n values, absolute).")
    u: list[Finite] = Field(description="equations: the input at the point (m values, absolute).")
    params: dict[str, Finite] | None = Field(default=None, description=(
        "equations: values of some of `plant.params` at this point (the others as declared)."))
    solve: Literal["none", "x"] = Field(default="none", description=(
        "equations: `x`: the point's state is the equilibrium f(x, u) = 0 for its u, found "
        "from the given x (scipy's MINPACK hybr with the exact Jacobian); `none`: x as given "
        "(its residual ||f(x, u)|| is checked by `validate`, finding `plant-equilibrium`)."))


class EquationsSection(Strict):
    """The keys of an equations plant."""

    states: list[StateCfg] | None = Field(default=None, min_length=1, max_length=MAX_STATES,
                                          description=(
        "equations: the states, in order: `{name, unit}` each."))
    inputs: list[InputCfg] | None = Field(default=None, min_length=1, max_length=MAX_STATES,
                                          description=(
        "equations: the inputs, in order: `{name, unit, lower, upper}` each."))
    params: dict[str, Finite] | None = Field(default=None, description=(
        "equations: named parameters of `plant.f` (numbers)."))
    f: list[str] | None = Field(default=None, description=(
        "equations: the n right-hand sides of x' = f(x, u), one per state, in the state names, "
        "input names and parameters: numbers, `pi`, `e`, `+ - * / **` (constant exponents), "
        "`sin cos tan exp log sqrt abs tanh`; parsed, never evaluated as Python; no t."))
    operating_points: list[PointCfg] | None = Field(default=None, min_length=1,
                                                    max_length=MAX_MODELS, description=(
        "equations: the operating points `{name, x, u, params, solve}`, one model each: A^a, "
        "B^a the exact Jacobians of f at the point."))
    equilibrium_tol: NonNeg = Field(default=EQUILIBRIUM_TOL, description=(
        "equations: an operating point whose residual ||f(x_op, u_op)||_2 (state unit per s) "
        "exceeds this is reported by `validate` (warning `plant-equilibrium`)."))
    reference: Int | None = Field(default=None, ge=1, description=(
        "equations, nonlinear: the operating point (1-based) the deviations x = x_abs - x_ref, "
        "u = u_abs - u_ref of the simulated plant are taken from."))
    reference_state: Literal["point", "equilibrium"] | None = Field(default=None, description=(
        "equations, nonlinear: x_ref is the reference point's x (`point`, also when absent) "
        "or the equilibrium of f for its u, solved from it (`equilibrium`)."))


NONLINEAR_KEYS = ("reference", "reference_state")


def _point_name(section: EquationsSection, a: int) -> str:
    name = section.operating_points[a].name
    return name if name is not None else f"point {a + 1}"


def _common_unit(units: list[str]) -> str | None:
    return units[0] if units and all(u == units[0] for u in units) and units[0] else None


class EquationsKind(PlantKind):
    """A nonlinear plant from its equations; models by exact linearisation at the points."""

    name = "equations"
    section = EquationsSection
    simulates = True
    signals: ClassVar[dict[str, Signal]] = {
        "x_abs": (("t", "state"), "{x}", "absolute state x_ref + x of the nonlinear plant"),
        "u_abs": (("t", "input"), "{u}", "absolute input u_ref + u + phi applied to it, "
                  "saturated to plant.inputs' lower and upper"),
    }

    # ---- the keys ------------------------------------------------------------------------
    def _names(self, s: EquationsSection) -> None:
        seen: dict[str, str] = {}
        entries = [(f"plant.states[{i}].name", v.name) for i, v in enumerate(s.states)]
        entries += [(f"plant.inputs[{i}].name", v.name) for i, v in enumerate(s.inputs)]
        entries += [(f"plant.params.{k}", k) for k in (s.params or {})]
        if len(s.params or {}) > MAX_PARAMS:
            raise ConfigError("plant.params", f"at most {MAX_PARAMS} parameters",
                              len(s.params))
        for key, name in entries:
            if not _NAME.match(name) or name in RESERVED:
                raise ConfigError(key, "an identifier (letters, digits, _; not t, x, pi, e, or "
                                  "a function name)", name)
            if name in seen:
                raise ConfigError(key, f"a name not already used (by {seen[name]})", name)
            seen[name] = key

    def resolve(self, section: EquationsSection, *, simulate: str,
                switching: bool) -> ResolvedPlant:
        s = section
        for key in ("states", "inputs", "f", "operating_points"):
            if getattr(s, key) is None:
                raise ConfigError(f"plant.{key}", "a value (required for equations)", None)
        self._names(s)
        n, m = len(s.states), len(s.inputs)
        if m > n:
            raise ConfigError("plant.inputs", f"at most n = {n} inputs (B of full column rank)",
                              f"{m} inputs")
        if len(s.f) != n:
            raise ConfigError("plant.f", f"a list of n = {n} expressions (one per state)",
                              f"{len(s.f)} expressions")
        states = [v.name for v in s.states]
        inputs = [v.name for v in s.inputs]
        base = dict(s.params or {})
        cache: dict[tuple, Equations] = {}

        def equations(over: dict[str, float]) -> Equations:
            params = {**base, **over}
            key = tuple(sorted(params.items()))
            if key not in cache:
                try:
                    cache[key] = Equations.parse(s.f, states, inputs, params)
                except ExpressionError as exc:
                    text = str(exc)
                    i = int(text[2:text.index("]")])
                    raise ConfigError(f"plant.f[{i}]", "a safe expression in the states, inputs "
                                      f"and params ({text.split(': ', 1)[1]})", s.f[i]) from None
            return cache[key]

        points, models, eqs = [], [], []
        for a, op in enumerate(s.operating_points):
            key = f"plant.operating_points[{a}]"
            for k, size, what in (("x", n, "n states"), ("u", m, "m inputs")):
                if len(getattr(op, k)) != size:
                    raise ConfigError(f"{key}.{k}", f"a list of {size} numbers (the {what})",
                                      f"{len(getattr(op, k))} numbers")
            for p in (op.params or {}):
                if p not in base:
                    raise ConfigError(f"{key}.params.{p}", "a parameter declared in plant.params "
                                      f"({', '.join(sorted(base)) or 'none declared'})", p)
            eq = equations(dict(op.params or {}))
            x, u = np.array(op.x, dtype=float), np.array(op.u, dtype=float)
            if op.solve == "x":
                x, ok, msg = eq.equilibrium(u, x)
                if not ok:
                    raise ConfigError(f"{key}.solve", "an equilibrium f(x, u) = 0 for the point's "
                                      "u found from its x (give an x nearer to one, or solve: "
                                      "none)", f"no root: {msg}")
            fx = eq.f(x, u)
            if not np.all(np.isfinite(fx)):
                r = int(np.flatnonzero(~np.isfinite(fx))[0])
                raise ConfigError(f"{key}.x", f"a point where f is finite (f[{r}] = {fx[r]} at "
                                  f"the point: sqrt or log of an invalid argument?)", op.x)
            A, B = eq.jacobian(x, u)
            J = np.hstack([A, B])
            if not np.all(np.isfinite(J)):
                r, c = (int(v) for v in np.argwhere(~np.isfinite(J))[0])
                var = (states + inputs)[c]
                raise ConfigError(key, f"a point where the Jacobian of f is finite (the "
                                  f"linearisation is the model): d f[{r}] / d {var} = {J[r, c]} "
                                  f"at {var} = {np.concatenate([x, u])[c]:g} (e.g. sqrt at 0)",
                                  _point_name(s, a))
            points.append({"name": _point_name(s, a), "x_op": x, "u_op": u,
                           "residual": float(np.linalg.norm(fx))})
            models.append((A, B))
            eqs.append(eq)
        B0 = models[0][1]
        scale = max(float(np.max(np.abs(B0))), 1e-300)
        for a, (_, Ba) in enumerate(models[1:], start=1):
            diff = np.abs(Ba - B0)
            if diff.max() > B_RTOL * scale:
                r, c = (int(v) for v in np.unravel_index(int(np.argmax(diff)), diff.shape))
                raise ConfigError("plant.operating_points", "one input matrix B = df/du for every "
                                  "operating point (a B that changes with the model is not "
                                  "supported yet)", f"B at {points[a]['name']} differs from B at "
                                  f"{points[0]['name']} by up to {diff.max():.4g} (entry "
                                  f"[{r + 1}, {c + 1}], d f[{r}] / d {inputs[c]})")
        s_units = [v.unit for v in s.states]
        i_units = [v.unit for v in s.inputs]
        plant = ResolvedPlant(
            self.name, np.stack([A for A, _ in models]), B0.copy(),
            state_unit=_common_unit(s_units) or STATE_UNIT,
            input_unit=_common_unit(i_units) or INPUT_UNIT,
            state_names=tuple(states), input_names=tuple(inputs),
            state_units=tuple(s_units), input_units=tuple(i_units),
            details={"points": points, "equations": eqs,
                     "equilibrium_tol": float(s.equilibrium_tol)})
        if simulate == "linear":
            self.refuse_given(s, NONLINEAR_KEYS, "plant.simulate: nonlinear (this key is "
                              "only used by the nonlinear plant)")
            return plant
        return self._simulated(s, plant, switching)

    def _simulated(self, s: EquationsSection, plant: ResolvedPlant,
                   switching: bool) -> ResolvedPlant:
        N = len(s.operating_points)
        if switching:
            raise ConfigError("switching", "no switching signal with plant.simulate: nonlinear "
                              "(one physical plant; its linearisation follows its state): remove "
                              "the key", "a schedule")
        if s.reference is None:
            raise ConfigError("plant.reference", f"the operating point 1..{N} the deviations x, "
                              "u are taken from (required for plant.simulate: nonlinear)", None)
        if s.reference > N:
            raise ConfigError("plant.reference", f"an operating point in 1..{N}", s.reference)
        a = s.reference - 1
        point, eq = plant.details["points"][a], plant.details["equations"][a]
        lower = np.array([-np.inf if v.lower is None else v.lower for v in s.inputs])
        upper = np.array([np.inf if v.upper is None else v.upper for v in s.inputs])
        for i, v in enumerate(s.inputs):
            if lower[i] > upper[i]:
                raise ConfigError(f"plant.inputs[{i}].upper", f"at least lower = {lower[i]:g}",
                                  v.upper)
        u_ref = point["u_op"]
        if np.any(u_ref < lower) or np.any(u_ref > upper):
            raise ConfigError(f"plant.operating_points[{a}].u", "a reference input within the "
                              "inputs' lower and upper limits", u_ref.tolist())
        x_ref = point["x_op"]
        if s.reference_state == "equilibrium":
            x_ref, ok, msg = eq.equilibrium(u_ref, x_ref)
            if not ok:
                raise ConfigError("plant.reference_state", "an equilibrium f(x, u_ref) = 0 found "
                                  "from the reference point's x", f"no root: {msg}")
        # lazy: mmctl.core.plants loads scipy (the ZOH of the linear plant), which validating
        # a configuration must not import
        from mmctl.core.plants import EquationsPlant

        plant.simulated = EquationsPlant(eq, x_ref, u_ref, lower, upper)
        plant.reference = a
        plant.trace_attrs = {"x_ref": x_ref, "u_ref": u_ref, "u_lower": lower, "u_upper": upper,
                             "reference": point["name"]}
        return plant

    # ---- the hooks -----------------------------------------------------------------------
    def model_key(self, plant: ResolvedPlant, a: int) -> str:
        return f"plant.operating_points[{a}]"

    def operating_points(self, plant: ResolvedPlant) -> list[dict]:
        return [dict(p) for p in plant.details["points"]]

    def findings(self, plant: ResolvedPlant) -> list[tuple[str, str, str]]:
        tol = plant.details["equilibrium_tol"]
        out = []
        for a, p in enumerate(plant.details["points"]):
            if p["residual"] > tol:
                out.append(("plant-equilibrium", f"plant.operating_points[{a}]",
                            f"{p['name']} is not an equilibrium: ||f(x_op, u_op)||_2 = "
                            f"{p['residual']:.3g} > plant.equilibrium_tol = {tol:g} (the model "
                            "drops this drift; solve: x makes x_op the equilibrium for u_op)"))
        return out

    def check_x0(self, plant: ResolvedPlant, x0: np.ndarray) -> None:
        sim = plant.simulated
        if sim is None:
            return
        fx = sim.equations.f(sim.x_ref + x0, sim.u_ref)
        if not np.all(np.isfinite(fx)):
            raise ConfigError("x0", "an initial state x_ref + x0 at which f is finite (sqrt or "
                              f"log of an invalid argument; x_ref = {sim.x_ref.tolist()})",
                              x0.tolist())

    def check_nominal_inputs(self, plant: ResolvedPlant, lower: np.ndarray, upper: np.ndarray,
                             key: str) -> None:
        sim = plant.simulated
        if sim is None:
            return
        lo, hi = sim.u_lower - sim.u_ref, sim.u_upper - sim.u_ref
        if np.any(lower < lo - 1e-12) or np.any(upper > hi + 1e-12):
            raise ConfigError(key, "a U0 box inside the inputs' limits [lower - u_ref, upper - "
                              f"u_ref] = [{np.round(lo, 6).tolist()}, {np.round(hi, 6).tolist()}] "
                              "(plant.inputs)", f"U0 = [{np.round(lower, 6).tolist()}, "
                              f"{np.round(upper, 6).tolist()}]")
