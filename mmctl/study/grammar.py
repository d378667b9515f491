"""The grammar of a sweep: ``-p`` values, ``--seeds``, sweep files, and values as text.

Values follow Hydra's multirun conventions: ``-p mpc.Np=4,6,8`` (comma-separated YAML
values; commas inside brackets or quotes do not split), ``range(start,stop[,step])`` (stop
excluded) and ``linspace(a,b,n)`` (both ends included). Nothing is evaluated as code: the
two functions are recognised by a regular expression and their arguments read as numbers.

A sweep file (``--sweep-file``) may hold a ``grid`` (key -> list of values or one of the
strings above) and/or ``random`` (``samples``, ``seed``, ``params``: key -> one of
``{uniform: [a, b]}``, ``{loguniform: [a, b]}``, ``{randint: [a, b]}`` (b included),
``{choice: [v1, v2, ...]}``). The runs are the product of the grid with the random samples
(:func:`mmctl.study.spec.build_sweep`).

Ensembles: ``--seeds K`` (seeds 0..K-1) or ``--seeds A:B`` (the half-open range A..B-1), or
``seeds:`` in a sweep file (the same forms), sweep the config key ``seed``: it becomes the
last swept key (the fastest varying), crossed with the rest of the grid and the random draws.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mmctl.config import MAX_SEED, check_size, parse_value, read_yaml, split_assignment
from mmctl.config.files import UniqueKeyLoader
from mmctl.errors import ConfigError
from mmctl.study.stats import SEED_KEY

_FUNC = re.compile(r"^\s*(range|linspace)\s*\((.*)\)\s*$", re.S)
MAX_RUNS = 100_000
SEEDS_FORM = (f"a count K in 1..{MAX_RUNS} (seeds 0..K-1) or a half-open range A:B of integers "
              f"(seeds A..B-1; 0 <= A < B <= 2**64, at most {MAX_RUNS} seeds)")
_SEEDS = re.compile(r"(?:([0-9]{1,20})\s*:\s*)?([0-9]{1,20})", re.ASCII)


def parse_seeds(value: Any, key: str = "--seeds") -> list[int]:
    """The seeds of ``--seeds`` (or a sweep file's ``seeds``).

    Parameters
    ----------
    value
        ``K`` (an int or its text: seeds 0..K-1), ``"A:B"`` (the half-open range A..B-1), or a
        ``range`` of step 1 (the Python API).
    key
        The option or key named in an error.

    Returns
    -------
    list of int
        The seeds, increasing; each one numpy's ``default_rng`` accepts (0..2**64 - 1).

    Raises
    ------
    ConfigError
        On ``key`` for any other form, an empty range, or more than :data:`MAX_RUNS` seeds.
    """
    if isinstance(value, range) and value.step == 1:
        start, stop = value.start, value.stop
    elif isinstance(value, int) and not isinstance(value, bool):
        start, stop = 0, value
        if not 1 <= value <= MAX_RUNS:
            raise ConfigError(key, SEEDS_FORM, value)
    elif isinstance(value, str) and (m := _SEEDS.fullmatch(value.strip())):
        start = 0 if m.group(1) is None else int(m.group(1))
        stop = int(m.group(2))
        if m.group(1) is None and not 1 <= stop <= MAX_RUNS:
            raise ConfigError(key, SEEDS_FORM, value)
    else:
        raise ConfigError(key, SEEDS_FORM, value)
    if not 0 <= start < stop or stop - 1 > MAX_SEED or stop - start > MAX_RUNS:
        raise ConfigError(key, SEEDS_FORM, value if not isinstance(value, range) else
                          f"range({start}, {stop})")
    return list(range(start, stop))


def add_seeds(grid: dict[str, list[Any]], seeds: list[int], option: str = "--seeds") -> dict:
    """``grid`` with the key ``seed`` swept over ``seeds``, as its last key.

    Raises
    ------
    ConfigError
        On ``option`` when ``seed`` is swept already (``-p seed=...`` or a sweep file).
    """
    if SEED_KEY in grid:
        raise ConfigError(option, "seeds given once (not also as a swept key seed, by -p or in "
                          "the sweep file)", f"seed={format_value(grid[SEED_KEY])[:40]}")
    return {**grid, SEED_KEY: list(seeds)}


def split_values(text: str) -> list[str]:
    """Split ``a,b,[c,d],'e,f'`` on top-level commas."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "'\"":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
            if depth < 0:
                raise ValueError("unbalanced brackets")
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    if quote or depth:
        raise ValueError("unbalanced brackets or quotes")
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _number(text: str, key: str) -> float:
    try:
        v = yaml.safe_load(text)
    except (yaml.YAMLError, ValueError):  # ValueError: an integer beyond Python's digit limit
        v = None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(key, "numeric arguments", text)
    return v


def _function_values(name: str, args_text: str, key: str) -> list[Any]:
    args = [_number(a, key) for a in split_values(args_text)]
    if name == "range":
        if not 1 <= len(args) <= 3:
            raise ConfigError(key, "range(stop), range(start,stop) or range(start,stop,step)",
                              args_text)
        if len(args) == 1:
            start, stop, step = 0, args[0], 1
        else:
            start, stop, step = args[0], args[1], args[2] if len(args) == 3 else 1
        if step == 0:
            raise ConfigError(key, "a non-zero range step", step)
        span = (stop - start) / step
        if not math.isfinite(span):
            raise ConfigError(key, f"at most {MAX_RUNS} values", args_text)
        count = math.ceil(span - 1e-12)
        if count > MAX_RUNS:
            raise ConfigError(key, f"at most {MAX_RUNS} values", count)
        vals = [start + i * step for i in range(max(count, 0))]
        if all(isinstance(a, int) for a in (start, stop, step)):
            return [int(v) for v in vals]
        return [float(round(v, 12)) for v in vals]
    if len(args) != 3 or not float(args[2]).is_integer() or args[2] < 1:
        raise ConfigError(key, "linspace(a,b,n) with an integer n >= 1", args_text)
    n = int(args[2])
    if n > MAX_RUNS:
        raise ConfigError(key, f"at most {MAX_RUNS} values", n)
    return [float(v) for v in np.linspace(args[0], args[1], n)]


def parse_values(text: str, key: str) -> list[Any]:
    """The values of one swept key.

    Parameters
    ----------
    text
        The right-hand side of ``-p KEY=...``: comma-separated YAML values, ``range(...)`` or
        ``linspace(...)``.
    key
        The key, named in an error.

    Returns
    -------
    list
        The values, in order.

    Raises
    ------
    ConfigError
        On ``key`` for unbalanced brackets or quotes, an empty value, bad function arguments or
        more than :data:`MAX_RUNS` values.
    """
    m = _FUNC.match(text)
    if m:
        return _function_values(m.group(1), m.group(2), key)
    try:
        items = split_values(text)
    except ValueError as exc:
        raise ConfigError(key, f"comma-separated values ({exc})", text) from None
    out = []
    for item in items:
        if item == "":
            raise ConfigError(key, "no empty value between commas", text)
        out.append(parse_value(item, key))
    check_size(out, key)
    return out


def parse_param(item: str) -> tuple[str, list[Any]]:
    """``KEY=V1,V2`` -> (KEY, [V1, V2])."""
    key, text = split_assignment(item, "-p", "KEY=V1,V2,... (e.g. mpc.Np=4,6,8)")
    return key, parse_values(text, key)


def read_sweep_file(data: Any) -> tuple[dict[str, list[Any]], dict | None]:
    """The (grid, random) of a sweep file's mapping; its ``seeds`` (see :func:`parse_seeds`)
    become the grid's last key, ``seed``."""
    grid, random, seeds = sweep_file_sections(data)
    return (grid if seeds is None else add_seeds(grid, seeds, "seeds")), random


def sweep_file_sections(data: Any) -> tuple[dict[str, list[Any]], dict | None, list[int] | None]:
    """(grid, random, seeds) of a sweep file's mapping, each checked (seeds: None when the file
    has none)."""
    check_size(data, "<sweep-file>")
    if not isinstance(data, dict):
        raise ConfigError("<sweep-file>", "a mapping with grid, random and/or seeds",
                          type(data).__name__)
    extra = set(data) - {"grid", "random", "seeds"}
    if extra:
        raise ConfigError(f"<sweep-file>.{sorted(map(str, extra))[0]}", "only grid, random and seeds",
                          None)
    grid: dict[str, list[Any]] = {}
    for key, vals in (data.get("grid") or {}).items():
        k = f"grid.{key}"
        if isinstance(vals, str):
            vals = parse_values(vals, k)
        if not isinstance(vals, list) or not vals:
            raise ConfigError(k, "a non-empty list of values or a range()/linspace() string", vals)
        grid[str(key)] = vals
    random = data.get("random")
    if random is not None:
        random = check_random(random)
    seeds = None
    if data.get("seeds") is not None:
        seeds = parse_seeds(data["seeds"], "seeds")
        add_seeds(grid, seeds, "seeds")  # refuses a grid that sweeps seed too
    if not grid and not random and seeds is None:
        raise ConfigError("<sweep-file>", "a grid or random section with at least one key, or "
                          "seeds", None)
    return grid, random, seeds


def _sweep_loader() -> type:
    """The config loader, but a YAML 1.1 base-60 number (``10:20``, which PyYAML reads as the
    integer 620) stays a string: ``seeds: 10:20`` is the range 10..19, as on the command line."""
    class SweepLoader(UniqueKeyLoader):
        pass

    sexagesimal = re.compile(r"^[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+(?:\.[0-9_]*)?$")
    resolvers = {k: list(v) for k, v in UniqueKeyLoader.yaml_implicit_resolvers.items()}
    for ch in "-+0123456789":
        resolvers.setdefault(ch, []).insert(0, ("tag:yaml.org,2002:str", sexagesimal))
    SweepLoader.yaml_implicit_resolvers = resolvers
    return SweepLoader


def load_sweep_file(path: str | Path, key: str = "--sweep-file") -> Any:
    """A sweep file's YAML document (any problem is a ConfigError on ``key``), read as a
    config file is, except that ``A:B`` is a string (see :func:`_sweep_loader`)."""
    return read_yaml(path, key, mapping=False, loader=_sweep_loader())


_DISTS = ("uniform", "loguniform", "randint", "choice")
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1  # numpy's integers draw 64-bit integers


def check_random(r: Any) -> dict:
    """A sweep file's (or the API's) ``random`` section, checked: ``samples`` (1..MAX_RUNS),
    ``seed`` (>= 0), ``params`` (key -> one distribution with valid bounds); a ConfigError
    naming the key otherwise."""
    check_size(r, "random")
    if not isinstance(r, dict):
        raise ConfigError("random", "a mapping with samples, seed and params", r)
    extra = set(r) - {"samples", "seed", "params"}
    if extra:
        raise ConfigError(f"random.{sorted(map(str, extra))[0]}", "only samples, seed, params", None)
    samples = r.get("samples")
    if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_RUNS:
        raise ConfigError("random.samples", f"an integer in 1..{MAX_RUNS}", samples)
    seed = r.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError("random.seed", "a non-negative integer", seed)
    params = r.get("params")
    if not isinstance(params, dict) or not params:
        raise ConfigError("random.params", "a mapping key -> distribution", params)
    for key, dist in params.items():
        k = f"random.params.{key}"
        if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in _DISTS:
            raise ConfigError(k, "one of {uniform: [a, b]}, {loguniform: [a, b]}, "
                              "{randint: [a, b]}, {choice: [...]}", dist)
        kind, args = next(iter(dist.items()))
        if kind == "choice":
            if not isinstance(args, list) or not args:
                raise ConfigError(f"{k}.choice", "a non-empty list", args)
            continue
        ok = isinstance(args, list) and len(args) == 2 and all(
            isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in args)
        if not ok or args[0] > args[1]:
            raise ConfigError(f"{k}.{kind}", "[low, high] numbers with low <= high", args)
        if kind == "loguniform" and args[0] <= 0:
            raise ConfigError(f"{k}.loguniform", "positive bounds", args)
        if kind == "randint" and not all(float(a).is_integer() for a in args):
            raise ConfigError(f"{k}.randint", "integer bounds", args)
        if kind == "randint" and not all(INT64_MIN <= int(a) <= INT64_MAX - 1 for a in args):
            raise ConfigError(f"{k}.randint", "integer bounds in [-2**63, 2**63 - 2] (a 64-bit "
                              "integer; the upper bound is included)", args)
        if kind == "uniform" and not math.isfinite(float(args[1]) - float(args[0])):
            raise ConfigError(f"{k}.uniform", "bounds whose difference high - low is a finite "
                              "number", args)
    return {"samples": samples, "seed": seed, "params": {str(k): v for k, v in params.items()}}


def format_value(v: Any) -> str:
    """A value as it appears in run names and in summary.csv.

    Parameters
    ----------
    v
        A config value (number, string, list, mapping, numpy scalar).

    Returns
    -------
    str
        Its YAML flow-style text on one line.
    """
    if type(v) is int:  # what YAML writes for an int (a seed of an ensemble: 100,000 of them)
        return str(v)
    text = yaml.safe_dump(to_plain(v), default_flow_style=True, width=10_000).strip()
    return text.removesuffix("...").strip()


def to_plain(v: Any) -> Any:
    """``v`` with plain Python types for YAML and JSON: mappings with string keys, lists for
    tuples, numpy scalars as Python numbers."""
    if isinstance(v, dict):
        return {str(k): to_plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v
