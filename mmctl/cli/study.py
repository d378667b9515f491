"""``mmctl sweep``, ``mmctl compare`` and ``mmctl summarize``: studies of many runs.

The commands parse their arguments and print; the studies are :mod:`mmctl.study` (the sweep
grammar, the executors, compare, the run table) and :mod:`mmctl.api` (the statistics, the rows
of summary.csv). Those are imported inside the commands: they load pydantic and yaml, which
``mmctl --help`` does not need.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Annotated, NoReturn

import typer

from mmctl.cli._common import (
    FORMATS,
    ByOpt,
    ConfigArg,
    SetOpt,
    clean_errors,
    csv_list,
    phase,
    refuse_with,
    require_out_for_several,
)
from mmctl.core.controllers import CONTROLLERS
from mmctl.errors import ConfigError, Interrupted, signal_exit, signal_name

WorkerTimeoutOpt = Annotated[float, typer.Option(
    "--worker-timeout", min=1.0, help="Seconds without a heartbeat from a busy local worker "
    "(stopped by SIGSTOP, or hung) after which it is killed and its run fails as 'worker timed "
    "out'; the other runs go on.")]
WORKER_TIMEOUT = 120.0  # the default of --worker-timeout (mmctl.study.executors.WORKER_TIMEOUT)


@clean_errors
def sweep(
    config: ConfigArg,
    param: Annotated[list[str] | None, typer.Option("--param", "-p", help="KEY=V1,V2,... "
                     "(also range(a,b,step), linspace(a,b,n)). Repeatable: the grid product.")] = None,
    sweep_file: Annotated[Path | None, typer.Option("--sweep-file", help="YAML with grid "
                          "and/or random sections.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Sweep folder.")] = None,
    set_: SetOpt = None,
    workers: Annotated[int, typer.Option("--workers", "-w", min=1, help="Parallel runs.")] = 1,
    executor: Annotated[str, typer.Option("--executor", help="local (process pool) or dask.")] = "local",
    scheduler: Annotated[str | None, typer.Option("--scheduler", help="Address of an existing "
                         "Dask scheduler (with --executor dask).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Complete an interrupted sweep: run "
                      "only what is missing or incomplete.")] = False,
    fail_fast: Annotated[bool, typer.Option("--fail-fast", help="Stop at the first failed run.")] = False,
    retry_failed: Annotated[bool, typer.Option("--retry-failed", help="With --resume, also "
                            "rerun failed runs.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="List the runs and exit.")] = False,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Skip per-run figures.")] = False,
    seeds: Annotated[str | None, typer.Option("--seeds", help="An ensemble: K runs (seeds "
                     "0..K-1) or A:B (seeds A..B-1) of the config key seed, crossed with the "
                     "-p grid.")] = None,
    worker_timeout: WorkerTimeoutOpt = WORKER_TIMEOUT,
) -> None:
    """Run a parameter study: the grid product of the -p lists (and/or a sweep file), times
    --seeds.

    Exit code 0 when every run is ok, 1 when any is degraded, diverged, failed or not run
    (docs/status.md); 2 for bad input. --seeds on a config without a random element warns
    (its runs are identical).
    """
    phase(BUILDING)  # a signal from here to the first run: nothing was written
    # lazy: the configuration layer and the sweep grammar load pydantic and yaml
    from mmctl.config import apply_overrides, read_yaml, validate
    from mmctl.study.grammar import (
        add_seeds,
        load_sweep_file,
        parse_param,
        parse_seeds,
        sweep_file_sections,
    )
    from mmctl.study.spec import build_sweep

    if executor not in ("local", "dask"):
        raise ConfigError("--executor", "local or dask", executor)
    if scheduler and executor != "dask":
        raise ConfigError("--scheduler", "--executor dask", executor)
    from mmctl.study.executors import check_workers  # lazy: multiprocessing

    check_workers(workers, "--workers", scheduler)
    seed_list = parse_seeds(seeds) if seeds is not None else None  # before any file is read
    base = apply_overrides(read_yaml(config), set_ or [])
    base_cfg = validate(base)  # the base itself must be a valid config
    grid: dict = {}
    random = None
    if sweep_file is not None:
        grid, random, file_seeds = sweep_file_sections(load_sweep_file(sweep_file))
        if file_seeds is not None:
            if seed_list is not None:
                raise ConfigError("--seeds", "seeds given once (on the command line or in the "
                                  "sweep file)", seeds)
            seed_list = file_seeds
    for item in param or []:
        key, values = parse_param(item)
        if key in grid:
            raise ConfigError(key, "each swept key given once (-p or sweep file)", item)
        grid[key] = values
    if seed_list is not None:  # the seed is the last swept key (the fastest varying)
        grid = add_seeds(grid, seed_list)
    if not grid and random is None:
        raise ConfigError("-p", "at least one -p KEY=V1,V2, --seeds or a --sweep-file", None)
    source = " and ".join(w for w, given in (("-p", param), ("--sweep-file", sweep_file))
                          if given) or "--seeds"
    spec = build_sweep(base, grid, random, source)
    if spec.repeated:
        typer.echo(f"mmctl: note: {spec.repeated} random draw(s) repeat an earlier draw of the "
                   "same grid point (choice/randint sample with replacement): each distinct "
                   "config runs once (sweep.yaml repeated_draws)", err=True)
    if dry_run:
        for r in spec.runs:
            note = f"  [{r.error}]" if r.error else ""
            typer.echo(f"{r.index:4d}  {r.run_id}  {r.name}{note}")
        typer.echo(f"{len(spec.runs)} runs, fingerprint {spec.fingerprint}")
        return
    if seed_list is not None:  # (after the checks of the sweep, before any run)
        _warn_without_random_element(base_cfg, grid, random, len(seed_list))
    if out is None:
        from mmctl.runs.directory import fresh_run_dir

        out = fresh_run_dir(f"sweep-{base_cfg.name}")
    from mmctl.study.sweep import run_sweep

    try:
        res = run_sweep(spec, out, str(config), workers=workers, executor=executor,
                        scheduler=scheduler, resume=resume, fail_fast=fail_fast,
                        retry_failed=retry_failed, plots=not no_plots,
                        worker_timeout=worker_timeout)
    except (Interrupted, KeyboardInterrupt) as exc:
        _stopped(exc, out)
    for name, why in res.damaged:
        typer.echo(f"mmctl: note: {name} was damaged ({why}): rerun", err=True)
    bad = [r for r in res.rows if r["status"] != "ok"]
    damaged = f"; {len(res.damaged)} damaged, rerun" if res.damaged else ""
    damaged += f"; figures completed for {res.redrawn}" if res.redrawn else ""
    typer.echo(f"sweep written to {res.out}: {len(res.rows) - len(bad)} ok, {len(bad)} not ok "
               f"({res.ran} run now, {res.skipped} already done{damaged})")
    for r in bad[:10]:
        why = f" ({r['why'].replace(',', ', ')})" if r.get("why") else ""
        typer.echo(f"  {r['name']}: {r['status']}{why}")
    system = [r for r in bad if "StorageError:" in r["status"]]
    if system:  # a full disk, permissions: the system's fault, exit 3 (as run)
        typer.echo(f"mmctl: system error: {len(system)} run(s) stopped on a storage error of "
                   f"the system (a full disk, permissions; the first: {system[0]['name']}, as "
                   "said above): --resume reruns them once it is solved", err=True)
        raise typer.Exit(3)
    if bad:
        raise typer.Exit(1)


BUILDING = ("while the sweep was built (imports, the configuration, every run's resolved config): "
            "nothing was written")


def _stopped(exc: BaseException, out: Path) -> NoReturn:
    """The line of a sweep (or a comparison) that SIGINT or SIGTERM stopped, and its exit code:
    between runs (:class:`~mmctl.errors.Interrupted`: summary.csv says what is on disk), or
    while the sweep was set up (its folder checked, its workers started)."""
    if isinstance(exc, Interrupted):
        what = f": summary.csv in {out} says what is on disk; complete it with --resume"
    elif (out / "sweep.yaml").is_file():
        what = (f" while the sweep was set up: sweep.yaml in {out} records it; complete it with "
                "--resume")
    else:
        what = " while the sweep was set up (its folder checked, its workers started): nothing was written"
    typer.echo(f"mmctl: sweep stopped by {signal_name(exc)}{what}", err=True)
    raise typer.Exit(signal_exit(exc)) from None


def _warn_without_random_element(base_cfg, grid: dict, random: dict | None, k: int) -> None:
    """--seeds on a config whose runs draw nothing from the seed: one warning line (stderr),
    the K runs of each grid point are identical (docs/status.md). A swept key inside (or
    above) a random element's section (disturbance.noise, switching.random, plant.mismatch)
    may add one, so it counts as one."""
    from mmctl.config import Config  # lazy: pydantic

    if base_cfg.random_elements():
        return
    keys = [*grid, *((random or {}).get("params") or {})]
    for key in keys:
        for rk in Config.RANDOM_KEYS:
            if key == rk or key.startswith(rk + ".") or rk.startswith(key + "."):
                return
    typer.echo(f"mmctl: warning: --seeds: {base_cfg.name} has no random element "
               "(disturbance.noise, switching.random or plant.mismatch) drawn from the seed: "
               f"the {k} runs of each grid point are identical", err=True)


@clean_errors
def compare(
    config: ConfigArg,
    controllers: Annotated[str, typer.Option("--controllers", "-c", help="Comma-separated "
                           f"controller kinds: {', '.join(CONTROLLERS)}.")]
                           = "ism_minmax,minmax,ism_nominal,nominal",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Comparison folder (default: "
                   "a new folder under runs/).")] = None,
    set_: SetOpt = None,
    workers: Annotated[int, typer.Option("--workers", "-w", min=1, help="Parallel runs.")] = 1,
    resume: Annotated[bool, typer.Option("--resume", help="Complete an interrupted comparison.")] = False,
    run_figures: Annotated[bool, typer.Option("--run-figures", help="Also draw Fig. 1-4 of "
                           "every run.")] = False,
    format_: Annotated[str, typer.Option("--format", help="png,pdf,svg")] = "png",
    worker_timeout: WorkerTimeoutOpt = WORKER_TIMEOUT,
) -> None:
    """Run several controllers on the same plant, disturbance and schedule; write overlay
    figures (compare_x, _u0, _u, _s, _J, and _h, _q for the nonlinear plant) and a metrics
    table (compare.md, compare.csv: ISE, max violation, max |s|, input effort, time per sample).

    Exit code 0 when every controller finished ok, 1 when one was degraded, diverged or failed.
    """
    phase(BUILDING.replace("sweep", "comparison", 1))
    # lazy: the configuration layer and the studies load pydantic and yaml
    from mmctl.config import apply_overrides, read_yaml, validate
    from mmctl.study.compare import markdown_table, parse_kinds, run_compare
    from mmctl.study.executors import check_workers

    kinds = parse_kinds(controllers)
    check_workers(workers, "--workers")
    formats = csv_list(format_, "--format", FORMATS) or ["png"]
    base = apply_overrides(read_yaml(config), set_ or [])
    cfg = validate(base)
    if out is None:
        from mmctl.runs.directory import fresh_run_dir

        out = fresh_run_dir(f"compare-{cfg.name}")
    try:
        res = run_compare(base, kinds, out, str(config), workers=workers, resume=resume,
                          run_figures=run_figures, formats=formats,
                          worker_timeout=worker_timeout)
    except (Interrupted, KeyboardInterrupt) as exc:
        _stopped(exc, out)
    typer.echo(f"comparison written to {res.out}")
    typer.echo(markdown_table(res.rows), nl=False)
    for p in res.figures:
        typer.echo(str(p))
    if any(r["status"] != "ok" for r in res.rows):
        raise typer.Exit(1)


@clean_errors
def summarize(
    sweep_dirs: Annotated[list[Path], typer.Argument(help="Sweep folder(s): several are merged "
                          "into one table (a column sweep names each run's folder).")],
    sort: Annotated[str | None, typer.Option("--sort", help="Sort by this column.")] = None,
    only_changed: Annotated[bool, typer.Option("--only-changed", help="Hide columns that are "
                            "the same in every row.")] = False,
    columns: Annotated[str | None, typer.Option("--columns", help="The columns to print "
                       "(comma-separated summary.csv columns; default: name, status, why, the "
                       "key metrics and the swept keys).")] = None,
    all_: Annotated[bool, typer.Option("--all", help="Print every column of summary.csv.")] = False,
    stats: Annotated[bool, typer.Option("--stats", help="Write stats.csv and stats.md in the "
                     "sweep folder: per group (see --by) and metric count, mean, std, min, max, "
                     "5/50/95 % quantiles, and the fractions of runs per status.")] = False,
    by: ByOpt = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="With --stats: the folder of "
                   "stats.csv and stats.md (default: the sweep folder; needed for several).")] = None,
) -> None:
    """Print a sweep's summary.csv as a table (compact by default: --columns, --all), or
    (--stats) the statistics of an ensemble. Several sweep folders are merged."""
    # lazy: the API loads pydantic and yaml
    from mmctl.api import stats_tables, sweep_rows
    from mmctl.study.disk import stale_cells
    from mmctl.study.run_table import (
        changed_at,
        column_widths,
        sort_cells,
        summary_columns,
        table_lines,
    )
    from mmctl.study.table import load_columns

    if by is not None and not stats:
        raise ConfigError("--by", "--stats (it groups the runs of an ensemble)", by)
    if out is not None and not stats:
        raise ConfigError("--out", "--stats (the run table is printed, not written)", str(out))
    if stats:
        refuse_with("--stats", "no --sort, --only-changed, --columns or --all (they shape the "
                    "run table, which --stats does not print)",
                    {"--sort": sort, "--only-changed": only_changed, "--columns": columns,
                     "--all": all_})
        require_out_for_several(sweep_dirs, out, "statistics")
        dest = out or sweep_dirs[0]
        notes: list[tuple[str, str]] = []
        rows, markdown = stats_tables(sweep_dirs, by=by, write=True, out=out, notes=notes)
        _stale_notes(notes)
        if not rows:
            typer.echo("no runs")
            return
        typer.echo(markdown, nl=False)
        typer.echo(str(dest / "stats.csv"))
        typer.echo(str(dest / "stats.md"))
        return
    asked = None
    if columns is not None:
        if all_:
            raise ConfigError("--columns", "either --columns or --all", "--all")
        asked = csv_list(columns, "--columns")
        if not asked:
            raise ConfigError("--columns", "a comma-separated list of columns", columns)

    printed: list[int] = []  # how many of the columns read are printed (not --sort's own)

    def choose(header: list[str]) -> list[str]:
        """The printed columns, then the --sort column and those the disk check reads (name,
        dir, status) when they are not printed."""
        cols = summary_columns(header, asked, all_)
        if sort and sort not in header:
            raise ConfigError("--sort", f"a column of summary.csv ({', '.join(header)})", sort)
        printed.append(len(cols))
        extra = [c for c in (sort, "name", "dir", "status") if c and c in header]
        return cols + [c for c in dict.fromkeys(extra) if c not in cols]

    notes: list[tuple[str, str]] = []
    # one folder: only the read columns' cells are kept, row by row (100,000 runs)
    if len(sweep_dirs) == 1:
        cols, rows = load_columns(sweep_dirs[0], choose)
        rows = stale_cells(rows, cols, sweep_dirs[0], notes)
    else:
        merged, _ = sweep_rows(sweep_dirs, notes=notes)
        cols = choose(list(merged[0])) if merged else []
        rows = [tuple(r[c] for c in cols) for r in merged]
        del merged
    _stale_notes(notes)
    if not rows:
        typer.echo("no runs")
        return
    if sort:
        rows = sort_cells(rows, cols.index(sort))
    shown = list(range(printed[0]))
    if only_changed:
        shown = changed_at(rows, cols[:printed[0]])
    header = [cols[i] for i in shown]
    cells = rows  # formatted in place, row by row (the text of a row is read once)
    for k, r in enumerate(rows):
        cells[k] = [_fmt(r[i]) for i in shown]
    # a terminal: its width; a pipe or a file: as wide as the columns need (a cell folds
    # beyond 120 characters)
    width = shutil.get_terminal_size().columns if sys.stdout.isatty() else None
    widths = column_widths(header, cells, width)
    out_ = sys.stdout
    for line in table_lines(header, cells, widths):
        out_.write(line + "\n")
    out_.flush()


def _stale_notes(notes: list[tuple[str, str]], shown: int = 5) -> None:
    """One line on stderr per run summary.csv reports with results its folder no longer
    holds (at most ``shown``, then how many more)."""
    for name, why in notes[:shown]:
        typer.echo(f"mmctl: note: stale run {name}: {why}: counted as failed (sweep --resume "
                   "reruns it)", err=True)
    if len(notes) > shown:
        typer.echo(f"mmctl: note: {len(notes) - shown} more stale runs", err=True)


def _fmt(v: str) -> str:
    try:
        f = float(v)
    except ValueError:
        return v
    if f.is_integer() and abs(f) < 1e9 and "." not in v and "e" not in v.lower():
        return v
    return f"{f:.4g}"
