"""Each setting is defined once: the core dataclasses (MPCSettings, SimulationSettings, ISMLaw,
FourTankParameters, OperatingPoint) say what the core needs, and the config sections map onto
them by name (mmctl.config.CoreSection.to_core). A field of a core dataclass without a config
source, a config key the core does not take without saying so, or a default written twice
and disagreeing, fails here."""


from __future__ import annotations

import ast
import copy
import dataclasses
import inspect
import textwrap
import typing
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import TINY
from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from mmctl.build import build
from mmctl.config import validate
from mmctl.config.schema import (
    CONTROLLER_KINDS,
    ControllerCfg,
    CoreSection,
    DisturbanceCfg,
    ISMCfg,
    MPCCfg,
    PlantCfg,
    RawConfig,
    SimulationCfg,
    SwitchingCfg,
)
from mmctl.core.simulate import SimulationSettings
from mmctl.plants import PLANTS
from mmctl.plants.equations import InputCfg, PointCfg, StateCfg

# sections that configure no core dataclass, on purpose (read by Config or experiment.build)
NOT_CORE = {
    RawConfig: "the root",
    ControllerCfg: "experiment.build: which controller and the nominal model",
    DisturbanceCfg: "core.disturbance.Disturbance(expr, m); gamma, delta: the diagnostics",
    SwitchingCfg: "Config.switch_times, switch_models -> core.simulate.Schedule",
    PlantCfg: "the keys every plant kind has and each kind's own (its section, below)",
    StateCfg: "plant.kind equations: a state's name and unit (ResolvedPlant.state_names)",
    InputCfg: "plant.kind equations: an input's name, unit and limits (EquationsPlant)",
    PointCfg: "plant.kind equations: one operating point (core.equations.Equations.jacobian)",
}


def _models(cls: type[BaseModel], seen: set) -> None:
    """Every pydantic model reachable from ``cls`` through its field annotations."""
    if cls in seen:
        return
    seen.add(cls)
    for info in cls.model_fields.values():
        stack = [info.annotation]
        while stack:
            t = stack.pop()
            if isinstance(t, type) and issubclass(t, BaseModel):
                _models(t, seen)
            stack.extend(typing.get_args(t))


def sections() -> list[type[CoreSection]]:
    seen: set = set()
    _models(RawConfig, seen)
    for kind in PLANTS.values():  # each plant kind's own section (its keys are in PlantCfg)
        _models(kind.section, seen)
    return sorted((c for c in seen if issubclass(c, CoreSection)), key=lambda c: c.__name__)


def mismatches(section: type[CoreSection]) -> list[str]:
    """What breaks 'every core field has a config source, every config key is used or listed'."""
    core = {f.name for f in dataclasses.fields(section.core)}
    keys = set(section.model_fields)
    name, cname = section.__name__, section.core.__name__
    out = [f"{cname}.{k} has no key of its name in {name} and is not listed in derived"
           for k in sorted(core - keys - set(section.derived))]
    out += [f"{name}.derived lists {k}, not a field of {cname}"
            for k in sorted(set(section.derived) - core)]
    out += [f"{name}.{k} is not a field of {cname} and not listed in config_only"
            for k in sorted(keys - core - set(section.config_only))]
    out += [f"{name}.config_only lists {k}, which is not a key of {name}"
            for k in sorted(set(section.config_only) - keys)]
    out += [f"{name}.config_only lists {k}, a field of {cname} (list it in derived)"
            for k in sorted(set(section.config_only) & core)]
    return out


def shared(section: type[CoreSection]) -> list[str]:
    """The fields copied by name from the section into the core dataclass."""
    core = [f.name for f in dataclasses.fields(section.core)]
    return [k for k in core if k in section.model_fields and k not in section.derived]


@dataclass(frozen=True)
class _Core:
    a: float
    b: float = 2.0
    c: int = 0  # a new field: no config key, not derived


class _Section(CoreSection):
    core: typing.ClassVar[type] = _Core
    config_only: typing.ClassVar[dict[str, str]] = {}

    a: float
    b: float = 3.0  # disagrees with the core
    z: int = 1  # a key the core does not take, not listed


def test_every_config_section_is_mapped_or_listed():
    seen: set = set()
    _models(RawConfig, seen)
    for cls in seen:
        assert issubclass(cls, CoreSection) != (cls in NOT_CORE), cls.__name__
    names = {c.__name__ for c in sections()}
    assert {"MPCCfg", "SimulationCfg", "ISMCfg", "FourTankSection", "OperatingPointCfg"} <= names


def test_plant_keys_are_the_kinds_sections():
    """plant: has the keys every kind has and exactly the union of the kinds' own sections,
    each with its kind's declaration."""
    common = {"kind", "simulate", "mismatch", "true_A"}
    own: dict[str, list] = {}
    for kind in PLANTS.values():
        for k, info in kind.section.model_fields.items():
            own.setdefault(k, []).append(info)
    assert set(PlantCfg.model_fields) == common | set(own)
    for key, infos in own.items():
        if len(infos) == 1 or all(i == infos[0] for i in infos):
            assert PlantCfg.model_fields[key].description == infos[0].description, key
        else:  # declared differently by several kinds: each kind's text, its section validates
            for info in infos:
                assert info.description in PlantCfg.model_fields[key].description, key


@pytest.mark.parametrize("section", sections(), ids=lambda c: c.__name__)
def test_every_core_field_has_a_config_source(section):
    assert mismatches(section) == []
    assert section.derived.keys().isdisjoint(section.config_only)


@pytest.mark.parametrize("section", sections(), ids=lambda c: c.__name__)
def test_shared_defaults_agree(section):
    """For every field in both, the defaults agree, or one of them has none (the config's
    None for 'required unless ...' counts as none)."""
    core = {f.name: f for f in dataclasses.fields(section.core)}
    for k in shared(section):
        c_default = core[k].default
        k_default = section.model_fields[k].default
        if c_default is dataclasses.MISSING or k_default in (PydanticUndefined, None):
            continue
        assert k_default == c_default and type(k_default) is type(c_default), \
            f"{section.__name__}.{k} = {k_default!r}, {section.core.__name__}.{k} = {c_default!r}"


@pytest.mark.parametrize("section", sections(), ids=lambda c: c.__name__)
def test_shared_choices_agree(section):
    """A shared field the core types as a Literal allows the same values in the config."""
    hints = typing.get_type_hints(section.core)
    for k in shared(section):
        if typing.get_origin(hints[k]) is typing.Literal:
            assert set(typing.get_args(section.model_fields[k].annotation)) == \
                set(typing.get_args(hints[k])), f"{section.__name__}.{k}"


@pytest.mark.parametrize("section", sections(), ids=lambda c: c.__name__)
def test_defaults_are_written_once_in_the_core(section):
    """A shared field whose core dataclass has a default takes it from there
    (core_defaults): no literal default in the config section's source."""
    core = {f.name: f for f in dataclasses.fields(section.core)}
    body = ast.parse(textwrap.dedent(inspect.getsource(section))).body[0].body
    for node in body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        k = node.target.id
        if k not in shared(section) or core[k].default is dataclasses.MISSING:
            continue
        value = node.value
        if isinstance(value, ast.Call):  # Field(default=..., ...)
            value = next((kw.value for kw in value.keywords if kw.arg == "default"), None)
        assert not isinstance(value, ast.Constant), \
            f"{section.__name__}.{k}: a literal default; take {section.core.__name__}'s"


def test_a_core_field_without_source_or_an_unlisted_key_is_reported():
    assert mismatches(_Section) == [
        "_Core.c has no key of its name in _Section and is not listed in derived",
        "_Section.z is not a field of _Core and not listed in config_only",
    ]
    with pytest.raises(AssertionError, match=r"_Section.b = 3.0, _Core.b = 2.0"):
        test_shared_defaults_agree(_Section)
    with pytest.raises(AssertionError, match=r"_Section.b: a literal default"):
        test_defaults_are_written_once_in_the_core(_Section)


def test_to_core_needs_every_derived_field_and_only_core_fields():
    cfg = validate(copy.deepcopy(TINY))
    with pytest.raises(TypeError, match="derived fields missing"):
        cfg.cfg.simulation.to_core()
    with pytest.raises(TypeError, match="not fields of SimulationSettings"):
        cfg.cfg.simulation.to_core(Ts=0.2, nonsense=1)
    sim = cfg.cfg.simulation.to_core(Ts=0.2)
    assert sim == SimulationSettings(duration=2.0, step=0.01, Ts=0.2)


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_build_maps_every_setting(kind):
    d = copy.deepcopy(TINY)
    d["controller"] = {"kind": kind, "nominal_model": 2}
    d["mpc"].update(slack_penalty=123.0, qp_max_iter=77, terminal="dare", formulation="reduced")
    d["simulation"].update(record_every=2, divergence_bound=50.0)
    cfg = validate(d)
    exp = build(cfg)
    with_ism = kind.startswith("ism_")
    full = kind == "ism_minmax_full" or not with_ism
    assert exp.mpc.formulation == ("full" if full else "reduced")
    assert exp.mpc.dynamics == ("sliding" if with_ism else "plant")
    assert (exp.mpc.slack_penalty, exp.mpc.qp_max_iter, exp.mpc.terminal) == (123.0, 77, "dare")
    for k in shared(MPCCfg):
        if k != "formulation":
            assert getattr(exp.mpc, k) == getattr(cfg.cfg.mpc, k), k
    for k in ("Q", "R", "x_lower", "x_upper", "u0_lower", "u0_upper"):
        assert np.array_equal(getattr(exp.mpc, k), getattr(cfg, k)), k
    assert exp.sim == SimulationSettings(duration=2.0, step=0.01, Ts=0.2, record_every=2,
                                         divergence_bound=50.0)
    assert exp.ism.enabled is with_ism
    assert (exp.ism.gain, exp.ism.offset, exp.ism.beta_max) == (3.0, 0.3, 1.0)
    assert set(shared(ISMCfg)) == {"gain", "offset", "beta_max", "enabled"}
    assert set(shared(SimulationCfg)) == {"duration", "step", "record_every", "divergence_bound"}
    ctrl = exp.controller()
    if kind in ("ism_nominal", "nominal"):
        assert ctrl.design.settings.Q.shape[0] == 1  # the nominal model's subset
