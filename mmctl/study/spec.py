"""What a sweep is: its runs (overrides, names, ids, folders), its fingerprint, and how a
recorded sweep grows.

The runs are the product of the grid with the random samples: every grid point is combined
with each of the ``samples`` draws (the same draws for every point, so grid effects are
compared on equal footing). The grid and the random section are read by
:mod:`mmctl.study.grammar`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import yaml

from mmctl._version import __version__
from mmctl.config import MAX_SEED, set_path, validate
from mmctl.errors import ConfigError, MmctlError
from mmctl.runs.directory import safe_name
from mmctl.study.grammar import MAX_RUNS, format_value, to_plain
from mmctl.study.stats import SEED_KEY


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its overrides (key -> value), name, id (config hash), folder."""

    index: int
    overrides: dict[str, Any]
    name: str
    run_id: str
    dirname: str
    error: str | None = None


@dataclass
class SweepSpec:
    """A sweep: the base config, the grid (key -> values), the random section, the runs and the
    fingerprint (the hash of the base and of every run's id and overrides)."""

    base: dict
    grid: dict[str, list[Any]]
    random: dict | None
    runs: list[RunSpec] = field(default_factory=list)
    fingerprint: str = ""
    repeated: int = 0  # random draws that repeated an earlier draw (deduplicated: run once)

    @property
    def keys(self) -> list[str]:
        keys = list(self.grid)
        if self.random:
            keys += [k for k in self.random["params"] if k not in keys]
        return keys

    def to_yaml(self, config_path: str) -> str:
        doc = {
            "mmctl_version": __version__,
            "config": config_path,
            "fingerprint": self.fingerprint,
            "keys": self.keys,
            "grid": self.grid,
            "random": self.random,
            "repeated_draws": self.repeated,
            "runs": [{"id": r.run_id, "name": r.name, "dir": r.dirname,
                      "overrides": r.overrides} for r in self.runs],
            "base": self.base,
        }
        return yaml.safe_dump(to_plain(doc), sort_keys=False, width=100)


def draw_samples(random: dict) -> list[dict[str, Any]]:
    """The draws of a sweep's ``random`` section, seeded by its ``seed``.

    Parameters
    ----------
    random
        The checked section (:func:`mmctl.study.grammar.sweep_file_sections`).

    Returns
    -------
    list of dict
        ``samples`` mappings key -> value, in order (the same for the same section).
    """
    rng = np.random.default_rng(random["seed"])
    out = []
    for _ in range(random["samples"]):
        row = {}
        for key, dist in random["params"].items():
            kind, args = next(iter(dist.items()))
            if kind == "uniform":
                row[key] = float(rng.uniform(args[0], args[1]))
            elif kind == "loguniform":
                row[key] = float(np.exp(rng.uniform(np.log(args[0]), np.log(args[1]))))
            elif kind == "randint":
                row[key] = int(rng.integers(int(args[0]), int(args[1]) + 1))
            else:
                row[key] = args[int(rng.integers(len(args)))]
        out.append(row)
    return out
SHORT_DIGITS = 4  # the fewest significant digits of a float in a run's name


def _short(v: Any, digits: int) -> str:
    """``v`` as :func:`format_value` writes it, but every float with ``digits`` significant
    digits (``%g``): ``6.779554061750642`` -> ``6.78`` at 3 or 4 digits."""
    if isinstance(v, (float, np.floating)) and not isinstance(v, bool):
        return format(float(v), f".{digits}g")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_short(x, digits) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_short(x, digits)}" for k, x in v.items()) + "}"
    return format_value(v)


def short_names(values: list[Any]) -> dict[str, str]:
    """The text of each value of one swept key in run names: :func:`format_value` -> the
    shortest ``%g`` form (at least :data:`SHORT_DIGITS` significant digits, at most 17) that
    keeps the key's distinct values distinct; the full form when none does (``1`` and
    ``1.0``). Values without floats keep their full form."""
    full = list(dict.fromkeys(format_value(v) for v in values))
    by_full = {format_value(v): v for v in values}
    for digits in range(SHORT_DIGITS, 18):
        texts = {f: _short(by_full[f], digits) for f in full}
        if len(set(texts.values())) == len(full):
            return texts
    return {f: f for f in full}


def config_hash(raw: dict) -> str:
    """A run's id: the first 12 hex digits of the SHA-256 of its resolved config as sorted JSON.

    Parameters
    ----------
    raw
        The resolved config (a mapping).

    Returns
    -------
    str
        12 hexadecimal digits.
    """
    blob = json.dumps(to_plain(raw), sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def build_sweep(base: dict, grid: dict[str, list[Any]], random: dict | None,
                source: str = "the grid") -> SweepSpec:
    """The runs of a sweep: the grid crossed with the random samples, each run's config
    validated (an invalid one is a run with an ``error``, not an exception).

    Random draws are made with replacement (``choice``, ``randint``), so two draws may be
    equal: a draw that repeats an earlier one of the same grid point gives the same resolved
    config, and is **deduplicated** (run once, under the first draw's name and folder; the
    run's id is its config's hash, which names one run). ``SweepSpec.repeated`` counts the
    draws so merged (sweep.yaml ``repeated_draws``; ``mmctl sweep`` says so).

    Parameters
    ----------
    base
        The base config (a raw mapping).
    grid
        Key -> values (the last key varies fastest).
    random
        A checked ``random`` section, or None.
    source
        Where the grid came from, named in an error (``-p``, ``--sweep-file``, ``params``).

    Returns
    -------
    SweepSpec
        The sweep with its runs (index, overrides, name, id, folder) and fingerprint.

    Raises
    ------
    ConfigError
        On a key both in the grid and in ``random.params``, more than :data:`MAX_RUNS` runs, or
        two grid points (or two different draws) with the same resolved config.
    """
    if random:
        clash = set(grid) & set(random["params"])
        if clash:
            raise ConfigError(sorted(clash)[0], "a key either in the grid or in random.params, not both",
                              None)
    # the run count is the product of the value counts: checked before anything is built
    total = math.prod(len(v) for v in grid.values()) * (random["samples"] if random else 1)
    if total > MAX_RUNS:
        raise ConfigError(source, f"at most {MAX_RUNS} runs (the run-count cap; the grid is the "
                          "product of the value counts, --seeds included, times "
                          "random.samples)", total)
    points = [dict(zip(grid, combo, strict=True)) for combo in itertools.product(*grid.values())] \
        if grid else [{}]
    draws = draw_samples(random) if random else [{}]
    spec = SweepSpec(base=base, grid=grid, random=random)
    names = {k: short_names(list(v)) for k, v in grid.items()}
    for k in (random["params"] if random else {}):
        names[k] = short_names([d[k] for d in draws])
    seen: dict[str, tuple[int, int, str]] = {}  # run id -> (its index, grid point, name)
    resolve = _Resolver(base)
    for j, (p, d) in enumerate(itertools.product(points, draws)):
        ov = {**p, **d}
        i = len(spec.runs)
        rid, error = resolve(ov)
        name = ",".join(f"{k}={names[k][format_value(v)]}" for k, v in ov.items()) or "base"
        if rid in seen:
            first, point, other = seen[rid]
            same_point = bool(random) and point == j // len(draws)
            earlier = spec.runs[first].overrides
            if same_point and all(format_value(earlier.get(k)) == format_value(v)
                                  for k, v in d.items()):
                spec.repeated += 1  # a draw with replacement repeated: the run is made once
                continue
            key, what = ("random.params", "two different random draws") if same_point else \
                (source, f"two points of {source}")
            raise ConfigError(key, f"runs with different resolved configs ({what} give the "
                              f"same config: {name} and {other})", None)
        seen[rid] = (i, j // len(draws), name)
        dirname = f"{i:04d}-{_safe(name)}-{rid[:8]}"
        spec.runs.append(RunSpec(i, ov, name, rid, dirname, error))
    spec.fingerprint = hashlib.sha256(
        json.dumps(to_plain({"base": base, "runs": [(r.run_id, r.overrides) for r in spec.runs]}),
                   sort_keys=True, default=str).encode()
    ).hexdigest()[:16]
    return spec


class _Resolver:
    """A run's (id, config error) from its overrides: the id is :func:`config_hash` of its
    resolved config (or of its raw mapping when that does not validate), the error
    ``invalid config: ...`` or None.

    An ensemble's runs differ only in the key ``seed``, and no check of a configuration
    depends on the value of a valid seed (0..2**64 - 1): the seed only selects the streams
    its random elements are drawn from (:func:`mmctl.core.uncertainty.stream`), and drawing
    them never fails. So the runs that share every other override are validated once, with
    the first of their seeds; every further seed reuses that outcome, its id hashed from the
    same JSON text with the seed's digits in place (the same bytes :func:`config_hash` would
    hash: tests/study/test_resource_bounds.py checks it run by run). A seed that is not such an
    integer is validated on its own.
    """

    _MARK = "\x00mmctl-seed\x00"  # a text no config holds (YAML gives no NUL in a string)

    def __init__(self, base: dict) -> None:
        self.base = base
        self._templates: dict[str, tuple[str | None, str | None, str | None]] = {}

    def __call__(self, ov: dict[str, Any]) -> tuple[str, str | None]:
        seed = ov.get(SEED_KEY)
        if type(seed) is not int or not 0 <= seed <= MAX_SEED:
            resolved, error = self._validate(ov)
            return config_hash(resolved), error
        rest = {k: v for k, v in ov.items() if k != SEED_KEY}
        key = json.dumps(to_plain(rest), sort_keys=True, default=str)
        if key not in self._templates:
            resolved, error = self._validate(ov)
            plain = to_plain(resolved)
            head = tail = None
            if isinstance(plain, dict) and plain.get(SEED_KEY) == seed:
                text = json.dumps({**plain, SEED_KEY: self._MARK}, sort_keys=True, default=str)
                parts = text.split(json.dumps(self._MARK))
                if len(parts) == 2:
                    head, tail = parts
            self._templates[key] = (head, tail, error)
            return config_hash(resolved), error
        head, tail, error = self._templates[key]
        if head is None:  # the seed is not where the template expects it: validate this run
            resolved, error = self._validate(ov)
            return config_hash(resolved), error
        blob = f"{head}{seed}{tail}".encode()
        return hashlib.sha256(blob).hexdigest()[:12], error

    def _validate(self, ov: dict[str, Any]) -> tuple[dict, str | None]:
        raw = json.loads(json.dumps(self.base))
        try:
            for k, v in ov.items():
                set_path(raw, k, v)
            return validate(raw).raw, None
        except MmctlError as exc:
            return raw, f"invalid config: {exc}"


class SweepChangedError(ValueError):
    """A sweep folder's runs are not all runs of the new definition (:func:`grow`)."""


def grow(spec: SweepSpec, old: dict) -> SweepSpec:
    """``spec`` resuming the sweep recorded in ``old`` (its sweep.yaml) whose definition
    differs: accepted when it only adds runs, i.e. every recorded run (its id, the hash of its
    resolved config) is a run of ``spec`` (``--seeds 41`` on a 40-seed sweep, one more value
    of a grid key, ...). The recorded runs keep their folders (the run index in a folder's
    name may then differ from the run's index); a new run whose folder name is taken by a
    recorded one gets 4 more digits of its id.

    Raises
    ------
    SweepChangedError
        When a recorded run is not in ``spec`` (a value or a seed removed, the base or an
        override changed), or ``old`` does not list its runs as sweep.yaml does.
    """
    runs = old.get("runs")
    if not isinstance(runs, list) or not all(
            isinstance(r, dict) and isinstance(r.get("id"), str) and isinstance(r.get("dir"), str)
            for r in runs):
        raise SweepChangedError("its sweep.yaml does not list its runs (id, dir)")
    ids = {r.run_id for r in spec.runs}
    gone = [r for r in runs if r["id"] not in ids]
    if gone:
        raise SweepChangedError(f"{len(gone)} of its {len(runs)} runs are not runs of the new "
                           f"definition (first: {gone[0].get('name', gone[0]['id'])})")
    dirs = {r["id"]: r["dir"] for r in runs}
    bad = [d for d in dirs.values() if d in ("", ".", "..") or "/" in d or "\\" in d or "\0" in d]
    if bad or len(set(dirs.values())) != len(runs):
        raise SweepChangedError(f"its sweep.yaml lists run folders that are not distinct folder "
                           f"names ({(bad or ['a repeated one'])[0]!r})")
    used = set(dirs.values())
    out = []
    for r in spec.runs:
        if r.run_id in dirs:
            out.append(replace(r, dirname=dirs[r.run_id]))
            continue
        d = r.dirname if r.dirname not in used else f"{r.dirname}-{r.run_id[8:12]}"
        used.add(d)
        out.append(replace(r, dirname=d))
    return SweepSpec(spec.base, spec.grid, spec.random, out, spec.fingerprint, spec.repeated)


def _safe(name: str) -> str:
    return safe_name(name, allowed="A-Za-z0-9_.=,+-", limit=90)
