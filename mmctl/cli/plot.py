"""``mmctl plot``: figures from traces (no simulation), sweep metrics, ensembles, overlays.

The command parses its arguments and prints the files written; the figures are
:mod:`mmctl.plots`, the traces and ensembles are read by :mod:`mmctl.api`. Those are imported
inside the command: they load matplotlib, h5py and pydantic, which ``mmctl --help`` does not
need.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from mmctl.cli._common import FORMATS, ByOpt, clean_errors, refuse_with, require_out_for_several
from mmctl.cli._common import csv_list as _csv_list  # the name the lines of --fig read
from mmctl.errors import ConfigError

if TYPE_CHECKING:
    from mmctl.trace import Trace


@clean_errors
def plot(
    paths: Annotated[list[Path], typer.Argument(help="A traces.h5 or run folder; a sweep folder "
                     "(with --x/--metric); or several runs (with --compare).")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output folder (default: "
                   "beside the input).")] = None,
    format_: Annotated[str, typer.Option("--format", help="png,pdf,svg")] = "png",
    fig: Annotated[str | None, typer.Option("--fig", help="Figures to draw, e.g. 1,2 (default all; "
                   "5 = levels and flows of the nonlinear plant).")] = None,
    x: Annotated[str | None, typer.Option("--x", help="Swept key on the x axis.")] = None,
    metric: Annotated[str | None, typer.Option("--metric", help="summary.csv column.")] = None,
    hue: Annotated[str | None, typer.Option("--hue", help="Swept key for one line per value.")] = None,
    compare: Annotated[bool, typer.Option("--compare", help="Overlay states and inputs of "
                       "several runs.")] = False,
    ensemble: Annotated[bool, typer.Option("--ensemble", help="A sweep folder's ensemble.png: per "
                        "group, the median and 5-95 % band over the runs of ||x||, u0 and "
                        "|s|.")] = False,
    by: ByOpt = None,
    ok_only: Annotated[bool, typer.Option("--ok-only", help="With --x/--metric: draw only the "
                       "runs that are ok (by default every run is drawn, its status marked).")] = False,
) -> None:
    """Redraw figures from traces (no simulation), plot sweep metrics, draw an ensemble (of
    one or several sweep folders, merged), or compare runs."""
    formats = _csv_list(format_, "--format", FORMATS) or ["png"]
    if by is not None and not ensemble:
        raise ConfigError("--by", "--ensemble (it groups the runs of an ensemble)", by)
    if ok_only and not (x or metric):
        raise ConfigError("--ok-only", "--x and --metric (it filters a sweep's metric plot)",
                          "--ok-only")
    if ensemble:
        refuse_with("--ensemble", "sweep folders and none of --compare, --x, --metric, --hue, "
                    "--fig", {"--compare": compare, "--x": x, "--metric": metric, "--hue": hue,
                              "--fig": fig})
        require_out_for_several(paths, out, "ensemble")
        # lazy: the API loads pydantic and yaml, the figures matplotlib
        from mmctl.api import ensemble_bands
        from mmctl.plots import ensemble_plot, save

        ens = ensemble_bands(paths if len(paths) > 1 else paths[0], by=by)
        for name, why in ens.skipped:
            typer.echo(f"mmctl: note: {name} is not drawn ({why})", err=True)
        dest = out or paths[0]
        dest.mkdir(parents=True, exist_ok=True)
        for p in save(ensemble_plot(ens), dest / "ensemble", formats):
            typer.echo(str(p))
        return
    if compare:
        from mmctl.plots import compare_plot, save  # lazy: matplotlib

        traces = [_open_trace(p) for p in paths]
        labels = [p.name if p.is_dir() else p.parent.name for p in paths]
        dest = out or Path.cwd()
        dest.mkdir(parents=True, exist_ok=True)
        for p in save(compare_plot(traces, labels), dest / "compare", formats):
            typer.echo(str(p))
        return
    if len(paths) != 1:
        raise ConfigError("PATHS", "one trace, run or sweep folder (or --compare)", len(paths))
    path = paths[0]
    if x or metric:
        # lazy: the API loads pydantic and yaml, the figures matplotlib
        from mmctl.api import sweep_rows
        from mmctl.plots import metric_plot, save

        if not (x and metric):
            raise ConfigError("--x/--metric", "both --x KEY and --metric NAME", None)
        rows, _ = sweep_rows(path)
        for key, opt in ((x, "--x"), (metric, "--metric"), (hue, "--hue")):
            if key and rows and key not in rows[0]:
                raise ConfigError(opt, f"a column of summary.csv ({', '.join(rows[0])})", key)
        dest = out or path
        dest.mkdir(parents=True, exist_ok=True)
        stem = f"{metric}_vs_{x}" + (f"_by_{hue}" if hue else "")
        for p in save(metric_plot(rows, x, metric, hue, ok_only=ok_only),
                      dest / stem.replace("/", "_"), formats):
            typer.echo(str(p))
        return
    from mmctl.plots import FIGURES, figure_choices, figure_list, figure_name, save_figures

    figs = [figure_name(k) for k in _csv_list(fig, "--fig", set(figure_choices()))] or list(FIGURES)
    trace = _open_trace(path)
    if fig and (no := [FIGURES[k] for k in figs if not FIGURES[k].applies(trace)]):
        drawn = figure_list(k for k, spec in FIGURES.items() if spec.applies(trace))
        raise ConfigError("--fig", f"figures {drawn} ({no[0].title}, needs a trace of "
                          f"{no[0].plants})", fig)
    dest = out or (path if path.is_dir() else path.parent)
    run_dir = path if path.is_dir() else path.parent
    for p in save_figures(trace, dest, figs, formats):
        typer.echo(str(p))
    if dest.resolve() == run_dir.resolve():
        _tidy_run_dir(run_dir, complete=not fig and "png" in formats)


def _tidy_run_dir(run_dir: Path, complete: bool) -> None:
    """After figures were drawn into a run's own folder: remove the figure folders of dead
    processes a killed run left (``.figures.partial-PID``), and, when every figure was drawn as
    the run draws them (``complete``), clear the run's ``plot_error`` (summary.json)."""
    from mmctl.runs.directory import remove_stale_partials  # lazy: pydantic (the config layer)
    from mmctl.runs.pipeline import figures_drawn

    for p in remove_stale_partials(run_dir):
        typer.echo(f"mmctl: note: removed {p}, the figure folder of a killed run", err=True)
    if complete and (run_dir / "traces.h5").is_file() and figures_drawn(run_dir):
        typer.echo(f"mmctl: note: {run_dir / 'summary.json'}: plot_error cleared (every figure "
                   "is drawn)", err=True)


def _open_trace(path: Path) -> Trace:
    """The trace of PATH (a traces.h5 or a run folder), read lazily for the figures."""
    from mmctl.api import open_trace  # lazy: pydantic, yaml and h5py

    return open_trace(path, lazy=True, key="PATH")
