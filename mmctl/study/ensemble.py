"""Ensemble bands of a sweep: per group of runs, the median and the 5-95 % band over the runs of
||x(t)||, of each u0 component and of max_i |s_i(t)|, on one common time grid
(``mmctl plot SWEEP --ensemble``).

The common grid: ``points`` equally spaced times from the earliest first recorded time to the
latest last one over the runs drawn (runs may have other record strides and durations). Each
run is resampled onto it from its traces.h5, read in blocks of ``block_rows`` rows:

* ||x|| (the 2-norm of the state) and u0 by zero-order hold: the value at a grid time is that
  of the last recorded step at or before it (exact for u0, which is held over each sample);
* |s| = max_i |s_i| by the maximum over the recorded steps of the grid interval
  (t_{g-1}, t_g] that ends at the grid time (the sliding variable chatters at the fine step:
  a single sample of it would be an arbitrary one); an interval without a recorded step (a
  record stride coarser than the grid) takes the held value;
* a grid time before a run's first or after its last recorded step (a shorter or a diverged
  run) is not covered by it: the quantiles at that time are over the runs that cover it
  (``Bands.covered`` counts them).

Memory: O(rows in a block) per trace read, whatever its length, plus O(runs x points) for the
resampled runs of a group; the quantiles are numpy's default (linear) method over the runs.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmctl.errors import ConfigError, TraceError
from mmctl.status import has_results
from mmctl.study.stats import QUANTILES, check_by, group_rows, swept_keys

GRID_POINTS = 1500  # points of the common time grid (about one per pixel of the figure)
BLOCK_ROWS = 1 << 16  # rows of a trace read at once
KEYS = ("t", "x", "u0", "s")  # the fine-step signals an ensemble reads


@dataclass
class RunOnGrid:
    """One run resampled onto the common grid (NaN where the run does not cover it).

    Attributes
    ----------
    norm_x
        (G,) ||x|| held at the grid times.
    u0
        (G, m) u0 held at the grid times.
    s
        (G,) max_i |s_i| over each grid interval (held where an interval holds no step).
    """

    norm_x: np.ndarray
    u0: np.ndarray
    s: np.ndarray


class _Hold:
    """Zero-order hold of a signal sampled at increasing times, onto ``grid``, block by block:
    the value at a grid time is that of the last sample at or before it (NaN before the first
    sample and after the last)."""

    def __init__(self, grid: np.ndarray, width: int) -> None:
        self.grid = grid
        self.out = np.full((len(grid), width), np.nan)
        self._t: np.ndarray | None = None  # the last sample of the previous block
        self._y: np.ndarray | None = None

    def add(self, t: np.ndarray, y: np.ndarray) -> None:
        if not len(t):
            return
        y = np.asarray(y, dtype=float).reshape(len(t), -1)
        if self._t is not None:  # the grid times between two blocks take the previous sample
            t = np.concatenate([self._t, t])
            y = np.concatenate([self._y, y])
        lo = int(np.searchsorted(self.grid, t[0], "left"))
        hi = int(np.searchsorted(self.grid, t[-1], "right"))
        if hi > lo:
            self.out[lo:hi] = y[np.searchsorted(t, self.grid[lo:hi], "right") - 1]
        self._t, self._y = t[-1:].copy(), y[-1:].copy()


class _IntervalMax:
    """The maximum of a signal over each grid interval (t_{g-1}, t_g] (the first one: t <=
    t_0), block by block; NaN for an interval without a sample."""

    def __init__(self, grid: np.ndarray) -> None:
        self.grid = grid
        self.out = np.full(len(grid), np.nan)

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        if not len(t):
            return
        b = np.minimum(np.searchsorted(self.grid, t, "left"), len(self.grid) - 1)
        starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
        cols = b[starts]
        self.out[cols] = np.fmax(self.out[cols], np.maximum.reduceat(np.asarray(v, float), starts))


def resample(blocks: Iterable[dict[str, np.ndarray]], grid: np.ndarray) -> RunOnGrid:
    """A run's blocks (``t``, ``x``, ``u0``, ``s``, in time order) resampled onto ``grid``
    (see the module's docstring); memory O(one block + grid)."""
    hold_x = hold_u0 = hold_s = None
    peak = _IntervalMax(grid)
    for b in blocks:
        t = np.asarray(b["t"], dtype=float)
        x = np.asarray(b["x"], dtype=float).reshape(len(t), -1)
        u0 = np.asarray(b["u0"], dtype=float).reshape(len(t), -1)
        s = np.abs(np.asarray(b["s"], dtype=float).reshape(len(t), -1)).max(axis=1, initial=0.0)
        if hold_x is None:
            hold_x, hold_u0, hold_s = _Hold(grid, 1), _Hold(grid, u0.shape[1]), _Hold(grid, 1)
        hold_x.add(t, np.sqrt((x * x).sum(axis=1)))
        hold_u0.add(t, u0)
        hold_s.add(t, s)
        peak.add(t, s)
    if hold_x is None:
        nan = np.full(len(grid), np.nan)
        return RunOnGrid(nan, nan[:, None].copy(), nan.copy())
    held = hold_s.out[:, 0]
    s = np.where(np.isnan(held), np.nan, np.where(np.isnan(peak.out), held, peak.out))
    return RunOnGrid(hold_x.out[:, 0], hold_u0.out, s)


def run_folder(sweep_dir: Path, cell: str, roots: Sequence[Path] | None = None) -> Path | None:
    """The run folder summary.csv's ``dir`` cell names, if it is one inside the sweep folder:
    a relative path without ``..`` that resolves (symbolic links followed) to a folder
    strictly inside ``sweep_dir``. With ``roots`` (merged sweep folders, whose cells
    :func:`mmctl.study.table.load_sweeps` made absolute) an absolute path without ``..``
    inside one of them. None for any other cell: its run is not read (a hostile summary.csv
    cannot make mmctl read files elsewhere)."""
    p = Path(cell)
    if not cell or ".." in p.parts or (p.is_absolute() and roots is None):
        return None
    path = sweep_dir / p
    real = path.resolve()
    for root in roots if roots is not None else [sweep_dir]:
        r = Path(root).resolve()
        if real != r and real.is_relative_to(r):
            return path
    return None


def iter_blocks(path: str | Path, keys: Sequence[str] = KEYS,
                rows: int = BLOCK_ROWS) -> Iterator[dict[str, np.ndarray]]:
    """The fine-step signals ``keys`` of a trace file in aligned blocks of at most ``rows``
    rows, in time order (nothing but one block is in memory); the file is opened through the
    format's checks of the file and of those signals (:func:`mmctl.trace.guard.open_checked`:
    a TraceError otherwise)."""
    from mmctl.trace.guard import open_checked

    with open_checked(path, signals=tuple(keys)) as (f, layout):
        sets = {k: f[layout.where.get(k, k)] for k in keys}
        n = layout.rows
        for i in range(0, n, rows):
            yield {k: ds[i:min(i + rows, n)] for k, ds in sets.items()}


def trace_info(path: str | Path, rows: int = BLOCK_ROWS) -> dict:
    """``span`` (first, last recorded time, or None when empty), ``m`` (inputs), and the root
    attributes an ensemble figure shows (``u0_lower``, ``u0_upper``, ``state_unit``,
    ``input_unit``); ``t`` is read in blocks and must be a run's time axis.

    Raises
    ------
    TraceError
        When the file does not fit the format (:func:`mmctl.trace.guard.open_checked`), or
        its ``t`` is not finite, not increasing, or leaves [0, simulation.duration] of the
        config it carries (a trace whose times were altered would stretch the common grid).
    """
    from mmctl.trace.guard import open_checked
    from mmctl.trace.schema import plain_attr

    with open_checked(path, signals=KEYS) as (f, layout):
        t = f["t"]
        n = layout.rows
        span = (float(t[0]), float(t[n - 1])) if n else None
        _check_times(Path(path), t, n, _duration(f.attrs.get("config", "")), rows)
        attrs = {k: plain_attr(f.attrs[k]) for k in ("u0_lower", "u0_upper", "state_unit",
                                                      "input_unit") if k in f.attrs}
    return {"span": span, "m": layout.m, **attrs}


def _duration(config: object) -> float | None:
    """simulation.duration of a trace's config attribute (None when it does not say)."""
    import yaml

    try:
        cfg = yaml.safe_load(config.decode() if isinstance(config, bytes) else str(config))
        d = float(cfg["simulation"]["duration"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError, IndexError):
        return None
    return d if np.isfinite(d) and d > 0 else None


def _check_times(path: Path, t, n: int, duration: float | None, rows: int) -> None:
    """``t`` finite, strictly increasing and (when the config says) within [0, duration]."""
    last = None
    for i in range(0, n, rows):
        block = np.asarray(t[i:min(i + rows, n)], dtype=float)
        bad = np.flatnonzero(~np.isfinite(block))
        if len(bad):
            raise TraceError(f"{path}: t is {block[bad[0]]} at row {i + int(bad[0])} (expected "
                             "finite recorded times)")
        seq = block if last is None else np.r_[last, block]
        down = np.flatnonzero(np.diff(seq) <= 0)
        if len(down):
            row = i + int(down[0]) + (0 if last is None else -1) + 1
            raise TraceError(f"{path}: t does not increase at row {row} ({seq[down[0]]:g} then "
                             f"{seq[down[0] + 1]:g}; expected increasing recorded times)")
        if duration is not None and (block[0] < -1e-9 * duration
                                     or block[-1] > duration * (1 + 1e-9) + 1e-9):
            out = block[(block < 0) | (block > duration)][:1]
            raise TraceError(f"{path}: t reaches {out[0] if len(out) else block[-1]:g} (expected "
                             f"recorded times within [0, {duration:g}] s, simulation.duration "
                             "of its config)")
        last = block[-1]


def common_grid(spans: Iterable[tuple[float, float]], points: int = GRID_POINTS) -> np.ndarray:
    """``points`` equally spaced times from the earliest start to the latest end of ``spans``."""
    spans = list(spans)
    t0 = min(s[0] for s in spans)
    t1 = max(s[1] for s in spans)
    return np.linspace(t0, t1, points) if t1 > t0 else np.full(1, t0)


def quantile_bands(stack: np.ndarray) -> np.ndarray:
    """(3, ...) the 5, 50 and 95 % quantiles over axis 0 (the runs), NaN ignored (numpy's
    default linear method); NaN where no run has a value."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN point: NaN, as meant
        return np.nanquantile(stack, QUANTILES, axis=0)


@dataclass
class Bands:
    """One group's bands on the common grid.

    Attributes
    ----------
    label
        The group (``key=value,...``, ``all runs``).
    runs
        The runs drawn.
    covered
        (G,) how many of them cover each grid time.
    norm_x, s
        (3, G) the 5, 50, 95 % quantiles over the runs of ||x|| and of max_i |s_i|.
    u0
        (3, G, m) the same of each u0 component.
    u0_lower, u0_upper
        (m,) the group's own box U0 of the MPC input (that of its first run; None when its
        trace does not record it): with the ISM off, U0 is U, with it on, U shrunk by
        beta_max.
    """

    label: str
    runs: int
    covered: np.ndarray
    norm_x: np.ndarray
    u0: np.ndarray
    s: np.ndarray
    u0_lower: np.ndarray | None = None
    u0_upper: np.ndarray | None = None


@dataclass
class Ensemble:
    """The bands of every group of a sweep on one time grid ``t``, and what the figure shows
    besides (the U0 box of the first run, each group's in :class:`Bands`, the units);
    ``skipped``: (run, why) of the runs with results that could not be drawn (a missing or
    unreadable trace)."""

    t: np.ndarray
    groups: list[Bands]
    by: list[str]
    m: int
    u0_lower: np.ndarray | None = None
    u0_upper: np.ndarray | None = None
    state_unit: str = ""
    input_unit: str = ""
    skipped: list[tuple[str, str]] = field(default_factory=list)

    @property
    def runs(self) -> int:
        return sum(g.runs for g in self.groups)


def read_ensemble(sweep_dir: str | Path, rows: Sequence[dict], by: Sequence[str] | str | None = None,
                  points: int = GRID_POINTS, block_rows: int = BLOCK_ROWS,
                  roots: Sequence[Path] | None = None) -> Ensemble:
    """The ensemble of a sweep folder from its summary.csv ``rows``.

    Parameters
    ----------
    sweep_dir
        The sweep folder (the run folders are ``sweep_dir / row["dir"]``).
    rows
        summary.csv's rows (:func:`mmctl.study.table.load_rows`); the runs with results are drawn.
    by
        The grouping keys (default: every swept key but ``seed``).
    points
        Points of the common time grid (at least 2).
    block_rows
        Rows of a trace read at once (memory per trace).
    roots
        The sweep folders of merged ``rows`` (their ``dir`` cells absolute); None: ``rows``
        are ``sweep_dir``'s own. A run whose ``dir`` is not a folder inside them
        (:func:`run_folder`) is skipped, not read.

    Raises
    ------
    ConfigError
        A ``by`` key that is not swept, or ``points`` below 2.
    TraceError
        When no run has a readable trace.
    """
    if isinstance(points, bool) or not isinstance(points, int) or not 2 <= points <= 100_000:
        raise ConfigError("points", "an integer in 2..100000", points)
    if isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
        raise ConfigError("block_rows", "a positive integer", block_rows)
    sweep_dir = Path(sweep_dir)
    keys = check_by(by, swept_keys(list(rows[0]) if rows else []))
    skipped: list[tuple[str, str]] = []
    info: dict[str, dict] = {}  # run dir -> trace_info
    folders: dict[str, Path] = {}  # run dir -> its folder (checked: run_folder)
    for r in rows:
        if not has_results(r.get("status", "")):
            continue
        folder = run_folder(sweep_dir, r.get("dir", ""), roots)
        if folder is None:
            skipped.append((r.get("name", ""), f"its dir {r.get('dir', '')!r} is not a folder "
                            "inside the sweep folder: not read"))
            continue
        path = folder / "traces.h5"
        try:
            i = trace_info(path, block_rows)
        except TraceError as exc:  # it names the file: the note names the run
            why = str(exc).removeprefix(f"{path}").removeprefix(":").strip()
            why = why.removeprefix("is not a readable mmctl trace").strip()
            if why.startswith("(") and why.endswith(")"):
                why = why[1:-1]
            skipped.append((r.get("name", r.get("dir", "")), why[:200] or "unreadable"))
            continue
        if i["span"] is None:
            skipped.append((r.get("name", ""), "an empty trace"))
            continue
        info[r["dir"]] = i
        folders[r["dir"]] = folder
    if not info:
        raise TraceError(f"SWEEP: no run of {sweep_dir} has a readable trace to draw"
                         + (f" ({skipped[0][0]}: {skipped[0][1]})" if skipped else ""))
    first = next(iter(info.values()))
    m = int(first["m"])
    for d, i in list(info.items()):
        if int(i["m"]) != m:
            skipped.append((d, f"{i['m']} inputs, not {m} as the first run"))
            del info[d]
    grid = common_grid((i["span"] for i in info.values()), points)

    def vector(i: dict, name: str) -> np.ndarray | None:
        v = i.get(name)
        return None if v is None else np.asarray(v, dtype=float).ravel()

    groups = []
    for g in group_rows([r for r in rows if r.get("dir") in info], keys):
        runs = [resample(iter_blocks(folders[r["dir"]] / "traces.h5", KEYS, block_rows), grid)
                for r in g.rows]
        nx = np.stack([r.norm_x for r in runs])
        own = info[g.rows[0]["dir"]]
        groups.append(Bands(g.label, len(runs), np.isfinite(nx).sum(axis=0), quantile_bands(nx),
                            quantile_bands(np.stack([r.u0 for r in runs])),
                            quantile_bands(np.stack([r.s for r in runs])),
                            vector(own, "u0_lower"), vector(own, "u0_upper")))

    return Ensemble(grid, groups, keys, m, vector(first, "u0_lower"), vector(first, "u0_upper"),
                    str(first.get("state_unit", "")), str(first.get("input_unit", "")), skipped)
