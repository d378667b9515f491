"""The trace format as data: every dataset, its dims, dtype, units and description, the
attributes, the format version (docs/trace-format.md lists them; the writer, the reader and
the :class:`~mmctl.trace.Trace` views all read these tables).

Units are templates: ``{x}`` is the state unit, ``{u}`` the input unit of the run (``"1"``: a
number without unit, ``""``: a text label). Dims name the HDF5 dimension scales.
"""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import yaml

from mmctl._version import __version__
from mmctl.core.controller import ControllerStep
from mmctl.plants import INPUT_UNIT, STATE_UNIT, Signal
from mmctl.plants import PLANTS as PLANT_KINDS

FORMAT_VERSION = 2
STR = h5py.string_dtype("utf-8")

#                name: (dims, units, description)
FINE_SIGNALS: dict[str, Signal] = {
    "t": (("t",), "s", "time of the recorded fine step (one in simulation.record_every)"),
    "x": (("t", "state"), "{x}", "state x(t): deviation from the operating point"),
    "u": (("t", "input"), "{u}", "applied input u = u0 + u1"),
    "u0": (("t", "input"), "{u}", "MPC input u0 (the first move, held over each sample)"),
    "u1": (("t", "input"), "{u}", "ISM input u1 = -beta(x) s/||s|| (6)"),
    "s": (("t", "input"), "({u}) s", "sliding variable s = B+(x - x0) - int u0 dt (5)"),
    "phi": (("t", "input"), "{u}", "matched disturbance phi(t, x) as applied (expression plus "
            "noise, clipped to gamma ||x|| + delta with disturbance.noise.clip_to_delta)"),
    "alpha": (("t",), "1", "active model alpha(t), 1-based (1..N): model alpha is row "
              "alpha - 1 of the per-model arrays (x_lower, mu, J_models, ...)"),
}
# root signals written only by the runs that have them (a reader must not expect them)
OPTIONAL_SIGNALS: dict[str, Signal] = {
    "d": (("t", "state"), "{x}/s", "unmatched disturbance d(t, x) as applied: x' = A x + "
          "B (u + phi) + d (disturbance.unmatched)"),
}
# The signals of a simulated plant, by the plant's name: the datasets of the group ``plant``,
# rows aligned with ``t``, as each plant kind declares them (``signals`` of its entry of
# mmctl.plants.PLANTS; in the order of the ``extras`` of its step, mmctl.core.plants).
PLANTS: dict[str, dict[str, Signal]] = {
    name: dict(kind.signals) for name, kind in PLANT_KINDS.items() if kind.signals}
DEFAULT_PLANT = "four_tank"  # the plant of the traces that do not name theirs (all, so far)
# the mpc group: t, x and one dataset per ControllerStep field (a test checks the table)
MPC_SIGNALS: dict[str, Signal] = {
    "t": (("t",), "s", "sample time t_k"),
    "x": (("t", "state"), "{x}", "state x(t_k) the controller saw"),
    "u0": (("t", "input"), "{u}", "first move u0 applied over [t_k, t_k + Ts), (29)"),
    "U": (("t", "horizon_input"), "{u}", "planned input sequence, Np*m entries "
          "[u_0; u_1; ...; u_{Np-1}], each u_k of m entries: U[k*m + j] = u_{k,j+1}"),
    "mu": (("t", "model"), "1", "optimal model weights mu° of (27) (on the simplex)"),
    "J": (("t",), "1", "cost (24) of the applied plan with the mu° weights: sum mu_a J_a"),
    "J_models": (("t", "model"), "1", "cost J_alpha(U) of each model for the applied plan"),
    "V": (("t",), "1", "value V(mu°) of the dual problem (27)"),
    "gap": (("t",), "1", "duality gap certificate of mu° (relative)"),
    "mu_iterations": (("t",), "1", "iterations of the mu° solver"),
    "mu_converged": (("t",), "1", "1 if mu° met its certificate within its cap, else 0"),
    "status": (("t",), "", "sample status: solved, softened, retried, fallback or failed"),
    "slack": (("t",), "{x}", "largest state-constraint slack"),
    "iterations": (("t",), "1", "QP iterations"),
    "rung": (("t",), "", "rung of the fallback ladder that gave the move: '' (none), "
             "retry, shifted_plan or hold"),
    "qp_status": (("t",), "", "the QP solver's status, or unconstrained (no solver call)"),
    "solve_time": (("t",), "s", "wall time of the whole controller step"),
    "mu_time": (("t",), "s", "wall time of mu° (27)"),
    "qp_time": (("t",), "s", "wall time of the QP"),
}
COORDS: dict[str, tuple[str, str]] = {  # index coordinates at the root: (units, description)
    "state": ("1", "state component i of x_i, 1-based"),
    "input": ("1", "input component j of u_j, 1-based"),
    "model": ("1", "model index alpha, 1-based (as in the alpha dataset)"),
    "horizon_input": ("1", "flat index k*m + j (0-based) of mpc/U: stage k = 0..Np-1, "
                      "input j = 0..m-1"),
}
FINE_FIELDS = tuple(FINE_SIGNALS)
OPTIONAL_FIELDS = tuple(OPTIONAL_SIGNALS)  # root signals of some runs only
MPC_GROUP_ATTRS = ("u0_lower", "u0_upper")  # root attributes repeated on the mpc group
# root attributes that Trace.to_xarray makes variables: name -> (dims, units template, text)
BOX_ATTRS: dict[str, Signal] = {
    "x_lower": (("model", "state"), "{x}", "lower state bound of each model's box"),
    "x_upper": (("model", "state"), "{x}", "upper state bound of each model's box"),
    "u_lower": (("input",), "{u}", "lower bound of the input box U (u = u0 + u1)"),
    "u_upper": (("input",), "{u}", "upper bound of the input box U (u = u0 + u1)"),
    "u0_lower": (("input",), "{u}", "lower bound of the MPC input box U0"),
    "u0_upper": (("input",), "{u}", "upper bound of the MPC input box U0"),
}
# the same for the attributes of the group plant
PLANT_BOX_ATTRS: dict[str, Signal] = {
    "h_ref": (("state",), "m", "reference levels of the nonlinear plant"),
    "q_ref": (("input",), "{u}", "reference pump flows of the nonlinear plant"),
    "q_max": (("input",), "{u}", "pump flow limits of the nonlinear plant"),
}
_TYPES = {"float": np.float64, "int": np.int32, "bool": np.int8, "str": STR,
          "np.ndarray": np.float64}


def fine_dtype(name: str) -> type:
    """The file dtype of a root or plant signal: int16 for ``alpha``, else float64."""
    return np.int16 if name == "alpha" else np.float64


def plant_signals(kind: str | None) -> dict[str, Signal]:
    """The plant group's signals of the plant ``kind`` (:data:`PLANTS`; {} for None).

    Raises
    ------
    KeyError
        When no plant of that name declares its signals.
    """
    if kind is None:
        return {}
    if kind not in PLANTS:
        raise KeyError(f"no plant {kind!r} declares trace signals (known: {list(PLANTS)}); "
                       "add its line to mmctl.trace.schema.PLANTS")
    return PLANTS[kind]


def signal_dims(name: str) -> tuple[str, ...] | None:
    """The dims of a root or plant signal (None: a signal none of the tables declares)."""
    for table in (FINE_SIGNALS, OPTIONAL_SIGNALS, *PLANTS.values()):
        if name in table:
            return table[name][0]
    return None


def step_fields() -> tuple[dataclasses.Field, ...]:
    """The fields of :class:`ControllerStep`, each a dataset of the mpc group."""
    return dataclasses.fields(ControllerStep)


def _type_name(f: dataclasses.Field) -> str:
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


def mpc_schema() -> dict[str, tuple[tuple[str, ...], object, str, str]]:
    """Every dataset of the mpc group, derived from the fields of :class:`ControllerStep`
    (plus ``t`` and ``x``).

    Returns
    -------
    dict
        name -> (dims, file dtype, units template, description).

    Raises
    ------
    KeyError
        When a field of :class:`ControllerStep` has no row in :data:`MPC_SIGNALS`.
    """
    out = {"t": (*MPC_SIGNALS["t"][:1], np.float64, *MPC_SIGNALS["t"][1:]),
           "x": (*MPC_SIGNALS["x"][:1], np.float64, *MPC_SIGNALS["x"][1:])}
    for f in step_fields():
        if f.name not in MPC_SIGNALS:
            raise KeyError(f"ControllerStep.{f.name} has no entry in mmctl.trace.MPC_SIGNALS "
                           "(its dims, units and description)")
        dims, units, desc = MPC_SIGNALS[f.name]
        out[f.name] = (dims, _TYPES.get(_type_name(f), np.float64), units, desc)
    return out


def bool_fields() -> set[str]:
    """The mpc datasets stored as int8 and read back as bool (the bool fields of a step)."""
    return {f.name for f in step_fields() if _type_name(f) == "bool"}


def plant_units(plant: object) -> dict[str, str]:
    """The units of a plant config.

    Parameters
    ----------
    plant
        A :class:`~mmctl.config.schema.PlantCfg` or its mapping.

    Returns
    -------
    dict
        ``state_unit`` and ``input_unit``: the four-tank plant's are m and its ``flow_unit``;
        a linear plant declares none.
    """
    get = plant.get if isinstance(plant, dict) else lambda k, d=None: getattr(plant, k, d)
    if get("kind") == "four_tank":
        return {"state_unit": "m", "input_unit": str(get("flow_unit", "m3/h") or "m3/h")}
    return {"state_unit": STATE_UNIT, "input_unit": INPUT_UNIT}


def config_attrs(cfg) -> dict:
    """The root attributes a run of ``cfg`` (a :class:`mmctl.config.Config`) writes besides
    ``config``/``provenance``: its boxes, seed, controller kind and units."""
    return {"x_lower": cfg.x_lower, "x_upper": cfg.x_upper, "u_lower": cfg.u_lower,
            "u_upper": cfg.u_upper, "u0_lower": cfg.u0_lower, "u0_upper": cfg.u0_upper,
            "seed": -1 if cfg.cfg.seed is None else cfg.cfg.seed,
            "controller_kind": cfg.cfg.controller.kind,
            "state_unit": cfg.plant_spec.state_unit, "input_unit": cfg.plant_spec.input_unit,
            **name_attrs(cfg.plant_spec)}


NAME_ATTRS = ("state_names", "state_units", "input_names", "input_units")


def name_attrs(spec) -> dict:
    """``state_names``, ``state_units``, ``input_names``, ``input_units`` of a plant that
    declares them (:class:`~mmctl.plants.ResolvedPlant`, e.g. ``plant.kind: equations``): root
    attributes (arrays of str) the figures label the components with; {} otherwise."""
    return {k: list(getattr(spec, k)) for k in NAME_ATTRS if getattr(spec, k, None) is not None}


def config_signals(cfg) -> tuple[str, ...]:
    """The optional root signals (:data:`OPTIONAL_SIGNALS`) a run of ``cfg`` records."""
    return ("d",) if getattr(cfg, "unmatched", None) else ()


def config_plant_attrs(cfg) -> dict | None:
    """The ``plant`` group's attributes of a run of ``cfg`` (None: no simulated plant), as its
    plant kind gives them (:attr:`mmctl.plants.ResolvedPlant.trace_attrs`)."""
    return cfg.plant_spec.trace_attrs


def config_plant(config_yaml: str) -> dict:
    """The ``plant`` mapping of a run's resolved YAML ({} when it has none or is unreadable)."""
    try:
        cfg = yaml.safe_load(config_yaml or "") or {}
        return dict(cfg.get("plant") or {})
    except (yaml.YAMLError, AttributeError, TypeError, ValueError):
        return {}


def units_from_config(config_yaml: str) -> dict[str, str]:
    """``state_unit`` and ``input_unit`` of the resolved YAML of a run (a trace of version 1
    has no unit attributes: they are inferred from its ``config``)."""
    return plant_units(config_plant(config_yaml))


def fmt_units(units: str, state_unit: str, input_unit: str) -> str:
    """A units template (``"{x}/s"``) with the run's state and input units filled in."""
    return units.format(x=state_unit, u=input_unit)


def variable_attrs(attrs: dict, *, Np: int | None = None, m: int | None = None,
                   plant: str | None = None, signals: tuple[str, ...] = ()) -> dict[str, dict]:
    """The ``units`` and ``description`` of every dataset of a trace.

    Parameters
    ----------
    attrs
        The trace's root attributes (``state_unit``, ``input_unit``).
    Np, m
        Horizon and input count: with both, ``mpc/U`` also gets ``layout``, ``Np``, ``m``.
    plant
        The plant whose group ``plant`` the trace has (:data:`PLANTS`), or None.
    signals
        The optional root signals (:data:`OPTIONAL_SIGNALS`) the trace has.

    Returns
    -------
    dict
        Path (``"x"``, ``"plant/h"``, ``"mpc/U"``) -> {units, description, ...}.
    """
    xu = attrs.get("state_unit") or STATE_UNIT
    uu = attrs.get("input_unit") or INPUT_UNIT
    out: dict[str, dict] = {}
    for name, (_, units, desc) in FINE_SIGNALS.items():
        out[name] = {"units": fmt_units(units, xu, uu), "description": desc}
    for name in signals:
        _, units, desc = OPTIONAL_SIGNALS[name]
        out[name] = {"units": fmt_units(units, xu, uu), "description": desc}
    for name, (units, desc) in COORDS.items():
        out[name] = {"units": units, "description": desc}
    for name, (_, units, desc) in plant_signals(plant).items():
        out[f"plant/{name}"] = {"units": fmt_units(units, xu, uu), "description": desc}
    for name, (_, _, units, desc) in mpc_schema().items():
        out[f"mpc/{name}"] = {"units": fmt_units(units, xu, uu), "description": desc}
    if Np is not None and m is not None:
        out["mpc/U"].update(layout="[u_0; u_1; ...; u_{Np-1}], u_k of m entries: "
                            "U[k*m + j] = u_{k,j+1}", Np=int(Np), m=int(m))
    return out


def root_attrs(config_yaml: str, attrs: dict | None) -> dict:
    """The root attributes of a new trace: format version, config, mmctl version, not yet
    complete (``status = "running"``), the units of a plant without any, then ``attrs``."""
    out = {"format_version": FORMAT_VERSION, "config": config_yaml,
           "mmctl_version": __version__, "complete": False, "status": "running"}
    out.update(plant_units({}))
    out.update(attrs or {})
    return out


def column(rows: list, dtype: object, file: bool) -> np.ndarray:
    """One mpc dataset from its rows and its file dtype: text as str (object arrays for
    h5py), flags (int8 in the file) as bool in memory."""
    if dtype is STR:
        return np.array(rows, dtype=object) if file else np.array(rows, dtype=str)
    if dtype is np.int8 and not file:
        return np.array(rows, dtype=bool)
    return np.array(rows, dtype=dtype)


def plain_attr(v: object) -> object:
    """An HDF5 attribute as the reader gives it: str (never bytes), bool, int, arrays of str."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.ndarray) and v.dtype.kind == "O":
        return np.array([x.decode() if isinstance(x, bytes) else x for x in v.ravel()],
                        dtype=str).reshape(v.shape)
    if isinstance(v, np.integer):
        return int(v)
    return v
