"""Generate the parts of docs/ that repeat the code, so that they cannot drift from it.

* docs/configuration.md: every key of the configuration schema (:class:`mmctl.config.RawConfig`,
  pydantic) with its type, constraints, default and description (``Field(description=...)``),
  and the size limits (the ``MAX_*`` constants of :mod:`mmctl.config`).
* docs/findings.md: the findings of ``mmctl validate`` / ``mmctl info``, one row per code of
  :data:`mmctl.diagnostics.CODES`.

Only the text between ``<!-- BEGIN GENERATED: NAME -->`` and ``<!-- END GENERATED: NAME -->``
is generated; the prose around it is written by hand. Usage::

    python scripts/gen_docs.py           # rewrite the generated blocks
    python scripts/gen_docs.py --check   # exit 1, naming the file, when one is out of date

tests/project/test_docs.py runs ``--check``.
"""

from __future__ import annotations

import argparse
import re
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import annotated_types as at
from pydantic import BaseModel
from pydantic.fields import FieldInfo

ROOT = Path(__file__).resolve().parents[1]
REGENERATE = "python scripts/gen_docs.py"

# What each size limit of mmctl/config/ bounds (a new MAX_* constant needs a line here).
LIMITS: dict[str, str] = {
    "MAX_STATES": "states n of a model",
    "MAX_MODELS": "models N",
    "MAX_HORIZON": "`mpc.Np`",
    "MAX_PREDICTION_ROWS": "n · N · `mpc.Np`, the rows of the stacked predictions of all "
                           "models (the design's memory and time: the two limits below)",
    "MAX_SCENARIO_VARIABLES": "the scenario kinds' decision variables m + N m (`mpc.Np` − 1)",
    "MAX_FINE_STEPS": "fine steps of a run (`simulation.duration` / `simulation.step`) and "
                      "per sample (`mpc.Ts` / `simulation.step`)",
    "MAX_SWITCHES": "switches of `switching.random` (duration / the shortest dwell)",
    "MAX_DESIGN_BYTES": "the estimated peak memory of the controller's design, 8 · 8 N nu "
    "(`mpc.Np` n + nu) bytes with nu = m `mpc.Np` (measured; `mmctl.config.budget`), checked "
    "before anything is built: by `validate`, `run`, `info`, a sweep and `mmctl.simulate`",
    "MAX_DESIGN_FLOPS": "the estimated multiply-adds of the design, N `mpc.Np` nu² (2 ne + 6 m) "
    "(ne = (n − m) N + m reduced, n N full): about a minute on one core",
    "MAX_TRACE_BYTES": "the estimated size of traces.h5 (also at most the free space of the "
                       "output folder's filesystem); `--force` runs anyway",
    "MAX_SEED": "`seed` (0..2^64 − 1: what numpy's `default_rng` and the trace take)",
    "MAX_FILE_BYTES": "a config or sweep file (a regular file; a directory, a FIFO or "
                      "`/dev/zero` is refused before it is read)",
    "MAX_INT_DIGITS": "digits of an integer in YAML (Python's limit)",
    "MAX_VALUES": "values of a YAML document once its aliases are expanded",
    "MAX_NESTING": "nesting depth of a YAML document",
}

# The config key each finding names, and what the message adds to the code's description.
# Supplementary: a code of CODES without an entry gets an empty cell.
FINDING_DETAILS: dict[str, tuple[str, str]] = {
    "b-rank": ("`plant.B`", "Assumption A3"),
    "b-condition": ("`plant.B`", "B⁺ = (BᵀB)⁻¹Bᵀ squares it: no usable left inverse"),
    "b-scale": ("`plant.B`", "BᵀB under- or overflows"),
    "care": ("`plant.A[i]` (`plant.operating_points[i]`)",
             "for model i+1: Ā^α = (I − BB⁺)A^α (A^α without ISM) has an unstable or marginal "
             "mode B cannot reach (named, PBH test) or Q does not see"),
    "dare": ("`plant.A[i]`", "the DARE of model i+1's discretised cost"),
    "design": ("`plant.A[i]` or `mpc`", "the message is the design's"),
    "ism-gain": ("`ism.gain`", "the bound the proof uses; ≤ the paper's ‖B⁺‖·max‖A^α‖ + γ, "
                               "which the message also gives"),
    "ism-offset": ("`ism.offset` (`ism.beta_max`)", "δ = `disturbance.delta`: the reaching "
                   "condition fails near x = 0 (equality is no warning: s(0) = 0 is kept)"),
    "ism-beta-max-x0": ("`ism.beta_max`", "the message gives the ‖x‖ range where Proposition 2 "
                                          "holds and whether x0 is in it"),
    "ism-beta-max-phi": ("`ism.beta_max`", "β̄ ≤ max(δ, sampled sup‖φ‖)"),
    "disturbance-delta": ("`disturbance.delta`",
                          "sampled on [0, min(duration, 100 s)]; at x = 0 for a φ in the "
                          "state: Assumption A2 does not hold"),
    "disturbance-gamma": ("`disturbance.gamma`",
                          "the sampled state gain max‖φ(t, x) − φ(t, 0)‖/‖x‖ exceeds γ: A2 does "
                          "not hold at large ‖x‖"),
    "ism-gain-phi-state": ("`ism.gain`", "the sliding mode can be lost"),
    "ism-gain-mismatch": ("`ism.gain`", "`plant.mismatch`, `plant.true_A`"),
    "noise-unbounded": ("`disturbance.noise.clip_to_delta`", "A2 fails at some fine steps"),
    "u0-degenerate": ("`mpc.u0_bounds`, or `mpc.u_bounds` when U0 is derived from U",
                      "the MPC cannot move that input"),
    "u0-outside-u": ("`mpc.u0_bounds`", ""),
    "same-dynamics": ("`plant.A`", "every prediction model (Ā^α, or A^α without ISM)"),
    "x0-outside-box": ("`mpc.x_bounds[i]`", "model i+1's state box"),
    "x0-unrecoverable": ("`x0`", "for the model active at t = 0: |wᵀx0| ≥ what the inputs can "
                         "push the mode back with / Re λ (A^α with U0 without ISM; with it Ā^α "
                         "with U0, and A^α with u0 + u1); `info` shows every model's regions; "
                         "paper-notes.md"),
}


# ---- configuration ------------------------------------------------------------------------

def _number(v: float) -> str:
    return f"{v:,}" if isinstance(v, int) else f"{v:g}"


def _constraints(metadata: list[Any]) -> list[str]:
    out = []
    for m in metadata:
        if isinstance(m, at.Gt):
            out.append(f"> {_number(m.gt)}")
        elif isinstance(m, at.Ge):
            out.append(f"≥ {_number(m.ge)}")
        elif isinstance(m, at.Lt):
            out.append(f"< {_number(m.lt)}")
        elif isinstance(m, at.Le):
            out.append(f"≤ {_number(m.le)}")
        elif isinstance(m, FieldInfo):
            out += _constraints(m.metadata)
    return out


def _lengths(metadata: list[Any]) -> tuple[int | None, int | None]:
    lo = next((m.min_length for m in metadata if isinstance(m, at.MinLen)), None)
    hi = next((m.max_length for m in metadata if isinstance(m, at.MaxLen)), None)
    return lo, hi


def _type(tp: Any, metadata: list[Any] = (), plural: bool = False) -> str:
    """A reader's name of an annotation, with its constraints (``plural``: as list items)."""
    origin = get_origin(tp)
    if origin is typing.Annotated:
        base, *meta = get_args(tp)
        return _type(base, [*metadata, *meta], plural)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return " or ".join(_type(a, metadata, plural) for a in args)
    if origin is Literal:
        return " | ".join(f"`{a}`" for a in get_args(tp))
    if origin is list:
        (item,) = get_args(tp)
        lo, hi = _lengths(metadata)
        inner = _type(item, plural=True)
        if lo is not None and lo == hi:
            return f"list of {lo} {inner}"
        size = ", ".join(s for s in (lo is not None and f"≥ {lo}", hi is not None and f"≤ {hi}")
                         if s)
        return f"list ({size}) of {inner}" if size else f"list of {inner}"
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return "section"
    names = {bool: "true/false", int: "integer", float: "number", str: "string"}
    name = names.get(tp, getattr(tp, "__name__", str(tp))) + ("s" if plural else "")
    lo, hi = _lengths(metadata)
    if tp is str and (lo or hi):
        name += f" of {lo}-{hi} characters" if lo and hi else ""
    cons = _constraints(metadata)
    return f"{name} {', '.join(cons)}" if cons else name


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, BaseModel):
        d = v.model_dump(exclude_defaults=True)
        return "{" + ", ".join(f"{k}: {_value(x)}" for k, x in d.items()) + "}" if d else "{}"
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def _default(f: FieldInfo) -> str:
    if f.is_required():
        return "required"
    v = f.default_factory() if f.default_factory is not None else f.default
    if v is None:
        return "absent"
    if isinstance(v, BaseModel) and not v.model_dump(exclude_defaults=True):
        return "the section's defaults"
    return f"`{_value(v)}`"


def _sections(tp: Any) -> list[tuple[type[BaseModel], bool]]:
    """The model classes inside an annotation, and whether they are list items."""
    origin = get_origin(tp)
    if origin is typing.Annotated:  # a key of several plant kinds names their sections after it
        return [s for a in get_args(tp) for s in _sections(a)]
    if origin in (Union, types.UnionType):
        return [s for a in get_args(tp) for s in _sections(a)]
    if origin is list:
        return [(m, True) for m, _ in _sections(get_args(tp)[0])]
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return [(tp, False)]
    return []


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _anchor(key: str) -> str:
    return re.sub(r"[^a-z0-9_-]", "", key.lower().replace(" ", "-"))


def _walk(model: type[BaseModel], prefix: str, out: list[str]) -> None:
    rows, nested = [], []
    for name, f in model.model_fields.items():
        key = f"{prefix}{name}"
        extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
        tp = extra.get("doc_type") or _type(f.annotation, f.metadata)
        subs = _sections(f.annotation)
        for sub, many in subs:  # several: a key the plant kinds declare differently
            sub_key = f"{key}[i]" if many else key
            tp = f"[{'list of sections' if many else 'section'}](#{_anchor(sub_key)})"
            nested.append((sub, sub_key))
        if not f.description:
            raise SystemExit(f"gen_docs: the config key {key} has no description: add "
                             f"Field(description=...) to it in mmctl/config/schema.py")
        rows.append(f"| `{key}` | {_cell(tp)} | {_cell(_default(f))} | {_cell(f.description)} |")
    out += [f"### {prefix[:-1]}" if prefix else "### Top level", ""]
    out += ["| key | type | default | meaning |", "|---|---|---|---|", *rows, ""]
    for sub, sub_key in nested:
        _walk(sub, f"{sub_key}.", out)


def configuration_block() -> str:
    from mmctl.config import files, resolved, schema
    from mmctl.plants import base as plant_base

    out: list[str] = []
    _walk(schema.RawConfig, "", out)
    limits = {k: v for mod in (schema, files, resolved, plant_base)
              for k, v in vars(mod).items()
              if k.startswith("MAX_")}
    missing = sorted(set(limits) - set(LIMITS))
    if missing:
        raise SystemExit(f"gen_docs: describe {', '.join(missing)} in LIMITS of scripts/gen_docs.py")
    out += ["### Limits", "",
            "Refused with exit 2 and one line naming the key (`mmctl/config/`):", "",
            "| limit | value | bounds |", "|---|---|---|"]
    out += [f"| `{k}` | {limits[k]:,} | {_cell(LIMITS[k])} |" for k in LIMITS if k in limits]
    return "\n".join(out).rstrip() + "\n"


# ---- findings -----------------------------------------------------------------------------

def findings_block() -> str:
    from mmctl.diagnostics import CODES

    stale = sorted(set(FINDING_DETAILS) - set(CODES))
    if stale:
        raise SystemExit(f"gen_docs: FINDING_DETAILS names codes that are not in "
                         f"mmctl.diagnostics.CODES: {', '.join(stale)}")
    out = ["| code | severity | key | meaning | details |", "|---|---|---|---|---|"]
    for code, text in CODES.items():
        severity, _, meaning = text.partition(": ")
        key, details = FINDING_DETAILS.get(code, ("", ""))
        out.append(f"| `{code}` | {severity} | {_cell(key)} | {_cell(meaning)} | "
                   f"{_cell(details)} |")
    return "\n".join(out) + "\n"


# ---- the files ----------------------------------------------------------------------------

BLOCKS = {
    "docs/configuration.md": {"schema": configuration_block},
    "docs/findings.md": {"codes": findings_block},
}


def render(text: str, blocks: dict[str, Any], path: str) -> str:
    """``text`` with each generated block replaced by what its function makes now."""
    for name, make in blocks.items():
        begin, end = f"<!-- BEGIN GENERATED: {name} -->", f"<!-- END GENERATED: {name} -->"
        pattern = re.compile(re.escape(begin) + r"\n.*?" + re.escape(end), re.S)
        if len(pattern.findall(text)) != 1:
            raise SystemExit(f"gen_docs: {path} needs exactly one {begin} ... {end} block")
        note = (f"<!-- generated by {REGENERATE} from the code; edit the code (or the script), "
                f"not this block -->\n")
        block = begin + "\n" + note + "\n" + make() + "\n" + end
        text = pattern.sub(lambda _m, block=block: block, text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="exit 1 when a generated block differs from the committed file")
    args = ap.parse_args(argv)
    stale = []
    for rel, blocks in BLOCKS.items():
        path = ROOT / rel
        old = path.read_text(encoding="utf-8")
        new = render(old, blocks, rel)
        if new == old:
            continue
        if args.check:
            stale.append(rel)
        else:
            path.write_text(new, encoding="utf-8")
            print(f"gen_docs: wrote {rel}")
    if stale:
        print(f"gen_docs: {', '.join(stale)} out of date with the code: run `{REGENERATE}` and "
              f"commit the result", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
