"""The Python API: what a notebook needs to load a configuration, simulate, write runs, read
traces and run studies, over the same code as the command line.

    import mmctl
    cfg = mmctl.load_config("configs/four_tank.yaml", {"mpc.Np": 8})
    res = mmctl.simulate(cfg)            # in memory, writes nothing
    res.summary["ise"], res.status       # the same summary as summary.json
    mmctl.plots.fig1(res.trace)          # a matplotlib Figure (nothing saved)
    res.trace.to_xarray()                # coordinates, units, descriptions

Every function raises :class:`mmctl.ConfigError` (a bad key, naming it) or another
:class:`mmctl.MmctlError`; none prints.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mmctl._io import strict, write_text
from mmctl.config import (
    Config,
    apply_overrides,
    check_size,
    parse_yaml,
    read_yaml,
    set_path,
)
from mmctl.config import validate as validate_mapping
from mmctl.errors import ConfigError, TraceError
from mmctl.runs.directory import check_trace_memory
from mmctl.runs.pipeline import blas_threads, execute
from mmctl.runs.pipeline import run as write_run
from mmctl.runs.provenance import provenance
from mmctl.study.compare import parse_kinds, run_compare
from mmctl.study.disk import check_rows
from mmctl.study.ensemble import read_ensemble
from mmctl.study.executors import check_workers
from mmctl.study.grammar import add_seeds, check_random, parse_seeds
from mmctl.study.spec import build_sweep
from mmctl.study.stats import SWEEP_KEY, default_by, ensemble_stats, stats_markdown, swept_keys
from mmctl.study.sweep import run_sweep
from mmctl.study.table import load_rows, load_sweeps, read_table, write_csv

if TYPE_CHECKING:  # pragma: no cover
    import pandas

    from mmctl.diagnostics import Finding
    from mmctl.study.ensemble import Ensemble
    from mmctl.trace import Trace

ConfigSource = Config | str | Path | dict


def _arg(value: Any, key: str, types: type | tuple[type, ...], expected: str) -> Any:
    """``value`` when it is of ``types`` (a bool is no int); else a :class:`ConfigError` on the
    argument ``key``. Every public function checks its arguments before any work, so that a
    wrong type is one line, never a TypeError from deep inside (the API's error contract)."""
    allowed = types if isinstance(types, tuple) else (types,)
    if (isinstance(value, bool) and bool not in allowed) or not isinstance(value, allowed):
        raise ConfigError(key, expected, _shown(value))
    return value


def _shown(value: Any) -> Any:
    """A value as an error shows it: numbers, text and short lists as they are, anything else
    by its type's name."""
    if isinstance(value, (str, int, float, bool, type(None))):
        return value
    return type(value).__name__


def _path_arg(value: Any, key: str) -> Path:
    """A path argument (str or Path, not empty, no NUL byte) as a Path."""
    _arg(value, key, (str, Path), "a path (str or pathlib.Path)")
    text = str(value)
    if not text or "\0" in text:
        raise ConfigError(key, "a non-empty path without NUL bytes", text[:80])
    return Path(value)


def _paths_arg(value: Any, key: str) -> Path | list[Path]:
    """A sweep folder, or a non-empty list (or tuple) of them."""
    if isinstance(value, (list, tuple)):
        if not value:
            raise ConfigError(key, "a sweep folder or a non-empty list of them", "[]")
        return [_path_arg(v, f"{key}[{i}]") for i, v in enumerate(value)]
    return _path_arg(value, key)


def _by_arg(by: Any) -> list[str] | str | None:
    """``by``: None, comma-separated text, or a list (or tuple) of str."""
    if by is None or isinstance(by, str):
        return by
    if isinstance(by, (list, tuple)) and all(isinstance(b, str) for b in by):
        return list(by)
    raise ConfigError("by", "None, swept keys as a list of str, or comma-separated text",
                      _shown(by))


def _workers_arg(workers: Any) -> int:
    """``workers``: a whole number >= 1 (0 or -1 would run nothing)."""
    _arg(workers, "workers", int, "a whole number of worker processes >= 1")
    if workers < 1:
        raise ConfigError("workers", "a whole number of worker processes >= 1", workers)
    return workers


def _flags(**flags: Any) -> None:
    """Each keyword argument must be True or False."""
    for key, flag in flags.items():
        _arg(flag, key, bool, "True or False")


def load_config(source: ConfigSource, overrides: dict[str, Any] | list[str] | None = None) -> Config:
    """A validated configuration from a path, a YAML string, a mapping or a Config.

    Parameters
    ----------
    source
        A path to a YAML file (``str`` or ``Path`` naming an existing file), a YAML document
        as a string, a mapping in the YAML layout, or a :class:`Config` (returned as it is
        unless ``overrides`` are given).
    overrides
        ``{"mpc.Np": 8, "mpc.x_bounds.2.upper": 0.05}`` (dotted keys, list items by index,
        Python values), or ``--set`` style strings ``["mpc.Np=8"]`` (YAML values).

    Raises
    ------
    ConfigError
        Naming the key, what was expected and what was given.
    """
    if overrides is not None and not isinstance(overrides, (dict, list, tuple)):
        raise ConfigError("overrides", "a mapping of dotted keys to values, or a list of "
                          "KEY=VALUE strings", _shown(overrides))
    if isinstance(overrides, (list, tuple)) and not all(isinstance(o, str) for o in overrides):
        raise ConfigError("overrides", "a list of KEY=VALUE strings",
                          next(_shown(o) for o in overrides if not isinstance(o, str)))
    if isinstance(overrides, dict):
        check_size(overrides, "overrides")  # before any copy: a deep or huge value is one line
    if isinstance(source, Config):
        if not overrides:
            return source
        data = copy.deepcopy(source.raw)
    elif isinstance(source, dict):
        check_size(source, "<config>")
        data = copy.deepcopy(source)
    elif isinstance(source, Path) or (isinstance(source, str) and _looks_like_path(source)):
        data = read_yaml(source)
    elif isinstance(source, str):
        data = parse_yaml(source)
    else:
        raise ConfigError("<config>", "a path, a YAML string, a mapping or a Config",
                          type(source).__name__)
    if isinstance(overrides, dict):
        for key, value in overrides.items():
            set_path(data, str(key), copy.deepcopy(value))
    elif overrides:
        data = apply_overrides(data, list(overrides))
    return validate_mapping(data)


def validate(config: ConfigSource) -> list[Finding]:
    """The findings of ``mmctl validate``: the controller design, B, Proposition 2, the input
    boxes, x0, the plant's operating points (docs/findings.md).

    Parameters
    ----------
    config
        Anything :func:`load_config` takes.

    Returns
    -------
    list of Finding
        Each with ``code``, ``key``, ``message`` and ``severity`` (``error``: ``run`` would
        refuse the configuration; ``warning``: it runs, an assumption does not hold); empty
        when there is nothing to say.

    Raises
    ------
    ConfigError
        When the configuration itself is invalid (what ``validate`` prints as a config error
        before any finding).
    """
    from mmctl.diagnostics import diagnose  # lazy: the design (scipy, piqp)

    return list(diagnose(load_config(config)).findings)


def info(config: ConfigSource) -> dict:
    """The derived values of ``mmctl info --json``, as plain Python values.

    Parameters
    ----------
    config
        Anything :func:`load_config` takes.

    Returns
    -------
    dict
        ``n``, ``m``, ``N``, ``plant_kind``; ``states``, ``inputs`` (``[{name, unit}]``);
        ``models`` (``[{name, x_op, u_op, A, B, residual}]``: the point each model linearises
        the plant at, and A, B in the deviation variables, in the plant's own units);
        ``prop2_gain``, ``design_ok``, ``findings`` (:func:`mmctl.diagnostics.info_record`).
    """
    from mmctl.diagnostics import diagnose, info_record  # lazy: the design (scipy, piqp)

    cfg = load_config(config)
    return strict(info_record(cfg, diagnose(cfg)))


def _looks_like_path(text: str) -> bool:
    """A one-line string that names an existing file or ends like a YAML file name (a YAML
    document of one line, e.g. ``"{name: x, ...}"``, is neither)."""
    if "\n" in text or len(text) > 4096:
        return False
    p = Path(text)
    return p.suffix in (".yaml", ".yml") or p.is_file()


@dataclass
class Result:
    """The outcome of :func:`simulate` or :func:`run`.

    Attributes
    ----------
    config
        The validated configuration that ran.
    summary
        The same mapping as summary.json (status, warnings, metrics, timings, provenance).
    out
        The run directory (:func:`run`), or None (:func:`simulate`).
    """

    config: Config
    summary: dict
    out: Path | None = None
    _trace: Trace | None = field(default=None, repr=False)

    @property
    def status(self) -> str:
        """``ok``, ``degraded``, ``diverged`` (or ``interrupted``/``failed`` for a run that
        stopped)."""
        return str(self.summary["status"])

    @property
    def warnings(self) -> list[dict]:
        """The summary's warnings, each ``{"code", "message"}``."""
        return list(self.summary.get("warnings", []))

    @property
    def trace(self) -> Trace:
        """The closed loop's signals as a :class:`~mmctl.trace.Trace` (the same type that
        :func:`open_trace` returns for a traces.h5 file)."""
        if self._trace is None and self.out is not None:
            from mmctl.trace import read_trace

            self._trace = read_trace(self.out / "traces.h5")
        return self._trace


def simulate(config: ConfigSource, *, force: bool = False) -> Result:
    """Design the controller and simulate the closed loop in memory (nothing is written).

    Returns a :class:`Result` whose ``summary`` is what summary.json would hold and whose
    ``trace`` holds every recorded signal. Raises a :class:`ConfigError` naming the keys
    that set the trace's size when the estimated trace exceeds MAX_TRACE_BYTES or the
    memory available (``force``: simulate anyway), as :func:`run` does for the disk.
    """
    from mmctl.core.simulate import MemoryRecorder  # scipy: loaded when a run is made

    cfg = load_config(config)
    check_trace_memory(cfg, force)
    prov = provenance(cfg.cfg.seed)
    t0 = time.perf_counter()
    with blas_threads():
        rec = MemoryRecorder()
        ex = execute(cfg, rec, prov=prov)
    summary = ex.record.summary
    summary["wall_time"] = time.perf_counter() - t0
    trace = _memory_trace(cfg, ex.exp, rec, ex.result, prov)
    return Result(cfg, strict(summary), None, trace)


def _memory_trace(cfg: Config, exp, rec, result, prov: dict) -> Trace:
    """The in-memory run as a :class:`~mmctl.trace.Trace`, with the attributes a trace file
    of the same run would have."""
    import json

    from mmctl.trace import Trace

    return Trace.from_memory(rec, {"provenance": json.dumps(prov)}, config=cfg,
                             status=result.status, complete=True, Np=exp.mpc.Np)


def run(config: ConfigSource, out: str | Path | None = None, plots: bool = True,
        overwrite: bool = False, force: bool = False) -> Result:
    """Simulate and write a run directory exactly as ``mmctl run`` does (config.yaml,
    traces.h5, summary.json, figures); ``out`` as ``--out`` (default: a new folder under
    runs/). Raises :class:`mmctl.RunError` when ``out`` is taken, a :class:`ConfigError`
    when the estimated trace exceeds the free disk or MAX_TRACE_BYTES (``force``: run
    anyway)."""
    if out is not None:
        out = _path_arg(out, "out")
    _flags(plots=plots, overwrite=overwrite, force=force)
    cfg = load_config(config)
    outcome = write_run(cfg, None if out is None else Path(out), plots=plots, overwrite=overwrite,
                        force=force)
    return Result(cfg, outcome.summary, outcome.out)


def open_trace(path: str | Path, *, lazy: bool = False, key: str = "path") -> Trace:
    """Read a traces.h5 file (or the one in a run directory) as a :class:`~mmctl.trace.Trace`.

    Parameters
    ----------
    path : str or Path
        A trace file (``traces.h5``, or a ``.partial`` one) or a run folder that holds one.
    lazy : bool
        Read the fine-step signals on their first access (the figures do: a trace of any
        length plots in bounded memory); see :func:`mmctl.trace.read_trace`.
    key : str
        The name the error message gives ``path`` (the CLI's ``PATH``).

    Returns
    -------
    Trace
        The trace.

    Raises
    ------
    TraceError
        When ``path`` is neither a trace file nor a folder that holds one, or the file is not
        a readable mmctl trace (the reason in one line).
    """
    from mmctl.trace import read_trace  # lazy: h5py

    _arg(key, "key", str, "the name of the path in messages (a str)")
    path = _path_arg(path, key)
    _flags(lazy=lazy)
    p = path / "traces.h5" if path.is_dir() else path
    if not p.is_file():
        raise TraceError(f"{key}: {path} is not a traces.h5 file or a run folder that holds one")
    try:
        return read_trace(p, lazy=lazy)
    except TraceError as exc:  # it names the file and what does not fit the format
        raise TraceError(f"{key}: {exc}") from None


def sweep(config: ConfigSource, params: dict[str, list] | None, out: str | Path, *,
          workers: int = 1, executor: str = "local", scheduler: str | None = None,
          resume: bool = False, plots: bool = False, random: dict | None = None,
          seeds: int | str | range | None = None) -> pandas.DataFrame:
    """A parameter study, as ``mmctl sweep``: the grid product of ``params``
    (``{"mpc.Np": [4, 6, 8], "ism.enabled": [True, False]}``), optionally times seeded
    ``random`` draws (the sweep file's ``random`` section) and times ``seeds`` (an ensemble
    over the config key ``seed``: ``10`` for seeds 0..9, ``"10:20"`` or ``range(10, 20)`` for
    10..19, as ``--seeds``). Writes ``out`` (sweep.yaml, one run directory per run,
    summary.csv) and returns summary.csv's table (one row per run)."""

    out = _path_arg(out, "out")
    workers = _workers_arg(workers)
    if executor not in ("local", "dask"):
        raise ConfigError("executor", '"local" or "dask"', _shown(executor))
    if scheduler is not None:
        _arg(scheduler, "scheduler", str, "None or a Dask scheduler address (str)")
        if executor != "dask":
            raise ConfigError("scheduler", 'executor="dask"', executor)
    check_workers(workers, "workers", scheduler if executor == "dask" else None)  # the cap
    _flags(resume=resume, plots=plots)
    grid = _grid_arg(params)
    if random is not None:
        random = check_random(random)
    if seeds is not None:
        grid = add_seeds(grid, parse_seeds(seeds, "seeds"), "seeds")
    if not grid and random is None:
        raise ConfigError("params", "at least one swept key (in params, random or seeds)",
                          _shown(params))
    spec = build_sweep(_base(config), grid, random, "params")
    res = run_sweep(spec, out, "<python>", workers=workers, executor=executor,
                    scheduler=scheduler, resume=resume, plots=plots)
    return _csv(res.out / "summary.csv")


def _grid_arg(params: Any) -> dict[str, list]:
    """``params`` of :func:`sweep`: None, or a mapping dotted key (str) -> a non-empty list (or
    tuple) of values."""
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise ConfigError("params", "a mapping of dotted keys to lists of values, or None",
                          _shown(params))
    check_size(params, "params")
    grid = {}
    for k, v in params.items():
        if not isinstance(k, str) or not k:
            raise ConfigError("params", "dotted keys as non-empty str", _shown(k))
        if isinstance(v, tuple):
            v = list(v)
        if not isinstance(v, list) or not v:
            raise ConfigError(f"params.{k}", "a non-empty list of values",
                              v if isinstance(v, list) else _shown(v))
        grid[k] = v
    return grid


def stats(sweep_dir: str | Path | list[str | Path], by: list[str] | str | None = None,
          write: bool = True, out: str | Path | None = None, *,
          notes: list[tuple[str, str]] | None = None) -> pandas.DataFrame | list[dict]:
    """The statistics of an ensemble, as ``mmctl summarize SWEEP --stats``: summary.csv's runs
    grouped by ``by`` (swept keys; default: every swept key but ``seed``), per group and
    metric ``count, mean, std`` (ddof = 1), ``min, q05, q50, q95`` (numpy's linear
    quantiles), ``max``, and the fractions of the group's runs per status (see
    :mod:`mmctl.study.stats`).

    Parameters
    ----------
    sweep_dir
        A sweep folder (with summary.csv), or a list of them: merged as by
        :func:`sweep_rows` (a column ``sweep`` names each run's folder).
    by
        Grouping keys (a list, or comma-separated text).
    write
        Also write ``stats.csv`` and ``stats.md`` in the sweep folder (as the command does),
        or in ``out``.
    out
        Where to write them (needed for several folders).
    notes
        When given, (name, why) is appended for each run summary.csv reports with results
        that its folder no longer holds (counted as ``stale``, a failed run: see
        :func:`sweep_rows`).

    Returns
    -------
    pandas.DataFrame or list of dict
        One row per group and metric: a DataFrame when pandas is installed, else the rows.

    Raises
    ------
    ConfigError
        A folder without a readable summary.csv, or a ``by`` key that is not swept.
    """
    rows, _ = stats_tables(sweep_dir, by, write, out, notes=notes)
    try:
        import pandas as pd
    except ImportError:
        return rows
    return pd.DataFrame(rows)


def stats_tables(sweep_dir: str | Path | list[str | Path], by: list[str] | str | None = None,
                 write: bool = True, out: str | Path | None = None,
                 notes: list[tuple[str, str]] | None = None) -> tuple[list[dict], str]:
    """:func:`stats` as (the rows of stats.csv, the text of stats.md): what ``mmctl summarize
    --stats`` writes and prints (the text is not read back from the file); ``notes`` as for
    :func:`sweep_rows` (the stale runs)."""

    sweep_dir = _paths_arg(sweep_dir, "sweep_dir")
    by = _by_arg(by)
    _flags(write=write)
    if out is not None:
        out = _path_arg(out, "out")
    several = isinstance(sweep_dir, (list, tuple)) and len(sweep_dir) > 1
    table, by = sweep_rows(sweep_dir, by, notes=notes)
    rows = ensemble_stats(table, by)
    dest = Path(out) if out is not None else Path(
        sweep_dir[0] if isinstance(sweep_dir, (list, tuple)) else sweep_dir)
    what = ", ".join(Path(d).resolve().name for d in sweep_dir) if several else \
        dest.resolve().name
    markdown = stats_markdown(rows, f"Ensemble statistics of {what}")
    if write:
        if several and out is None:

            raise ConfigError("--out", "an output folder for the statistics of several sweep "
                              "folders", None)
        dest.mkdir(parents=True, exist_ok=True)
        if rows:
            write_csv(dest / "stats.csv", rows)
        write_text(dest / "stats.md", markdown)
    return rows, markdown


def ensemble_bands(sweep_dir: str | Path | list[str | Path], by: list[str] | str | None = None,
                   points: int = 1500) -> Ensemble:
    """The bands of ``mmctl plot SWEEP --ensemble`` (a :class:`mmctl.study.ensemble.Ensemble`):
    per group of runs (``by``, as in :func:`stats`), the 5/50/95 % quantiles over the runs
    of ||x||, u0 and max |s_i| on a common grid of ``points`` times, read from the traces in
    blocks; ``mmctl.plots.ensemble_plot(ens)`` draws them (see :mod:`mmctl.study.ensemble` for the
    resampling). A list of sweep folders is one ensemble (see :func:`sweep_rows`)."""

    _arg(points, "points", int, "a whole number of grid times in 2..10**7")
    if not 2 <= points <= 10**7:
        raise ConfigError("points", "a whole number of grid times in 2..10**7", points)
    stale: list[tuple[str, str]] = []
    rows, by = sweep_rows(sweep_dir, by, notes=stale)
    several = isinstance(sweep_dir, (list, tuple)) and len(sweep_dir) > 1
    first = Path(sweep_dir[0] if isinstance(sweep_dir, (list, tuple)) else sweep_dir)
    roots = [Path(d) for d in sweep_dir] if several else None  # merged: dir cells absolute
    ens = read_ensemble(first, rows, by=by, points=points, roots=roots)
    ens.skipped[:0] = [(name, f"stale: {why}") for name, why in stale]
    return ens


def sweep_rows(sweep_dir: str | Path | list[str | Path],
               by: list[str] | str | None = None, *, notes: list[tuple[str, str]] | None = None
               ) -> tuple[list[dict], list[str] | str | None]:
    """(summary.csv's rows, the grouping keys) of a sweep folder, or of several merged
    (:func:`mmctl.study.table.load_sweeps`: a column ``sweep`` names each run's folder). The
    folders of one ensemble (the same base config, sweep.yaml ``base``) are grouped as one
    sweep; folders of different base configs are grouped by folder too (``by`` None: the
    swept keys but ``seed``, and ``sweep``).

    The rows are checked against the disk (:func:`mmctl.study.disk.check_rows`): a run with
    results whose folder no longer holds them (its summary.json deleted, damaged or of
    another status, its traces.h5 gone) is ``stale: <why>`` with empty metrics; one line per
    such run, (its name, why), is appended to ``notes`` (when given)."""

    sweep_dir = _paths_arg(sweep_dir, "sweep_dir")
    by = _by_arg(by)
    if not isinstance(sweep_dir, (list, tuple)) or len(sweep_dir) == 1:
        one = Path(sweep_dir[0] if isinstance(sweep_dir, (list, tuple)) else sweep_dir)
        rows = load_rows(one)
        found = check_rows(rows, one)
        if notes is not None:
            notes += found
        return rows, by
    rows, same = load_sweeps([Path(d) for d in sweep_dir])
    found = check_rows(rows, Path.cwd())  # merged rows: dir is each run folder's absolute path
    if notes is not None:
        notes += found
    if by is None and not same and rows:
        by = [SWEEP_KEY, *default_by(swept_keys(list(rows[0])))]
    return rows, by


def compare(config: ConfigSource, controllers: list[str], out: str | Path, *, workers: int = 1,
            resume: bool = False) -> pandas.DataFrame:
    """``mmctl compare``: the controller kinds on the same problem; writes ``out`` (runs,
    compare.md/csv, overlay figures) and returns the metrics table (one row per controller)."""

    if isinstance(controllers, str):
        controllers = [controllers]
    if not isinstance(controllers, (list, tuple)) or not controllers or not all(
            isinstance(c, str) for c in controllers):
        raise ConfigError("controllers", "a non-empty list of controller kinds (str)",
                          _shown(controllers))
    out = _path_arg(out, "out")
    workers = _workers_arg(workers)
    check_workers(workers, "workers")
    _flags(resume=resume)
    kinds = parse_kinds(",".join(controllers))
    res = run_compare(_base(config), kinds, out, "<python>", workers=workers,
                      resume=resume)
    return _csv(res.out / "compare.csv")


def _base(config: ConfigSource) -> dict:
    return copy.deepcopy(load_config(config).raw)


def _csv(path: Path) -> pandas.DataFrame:
    """The table the command writes (summary.csv, compare.csv), read back with its types."""
    import csv
    import io

    from mmctl.trace import require_extra

    pd = require_extra("pandas", "a study's table as a pandas DataFrame")
    # read as mmctl reads its tables (a regular file within a cap, cells unescaped), then
    # typed by pandas
    header, body = read_table(path, str(path), f"a {path.name} written by mmctl", None)
    buf = io.StringIO(newline="")
    csv.writer(buf).writerows([header, *body])
    buf.seek(0)
    return pd.read_csv(buf)
