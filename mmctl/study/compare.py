"""``mmctl compare``: several controller kinds on the same plant, disturbance and schedule.

A comparison is a sweep over ``controller.kind`` (so it runs in parallel, resumes and keeps
one ordinary run folder per controller), followed by one overlay figure per signal and a
metrics table, ``compare.csv`` and ``compare.md``:

* ISE = int ||x||^2 dt, input effort = int ||u0 + u1||^2 dt and the MPC's share
  int ||u0||^2 dt, over every fine step (the ISM's u1 chatters with amplitude beta, so its
  effort is about beta^2 times the duration);
* max violation of the active model's state box and of every model's box (the intersection);
* max |s_i| (only with an ISM; s is not a sliding variable without one), final ||x||;
* max violation of the input box U by u = u0 + u1 (over every fine step);
* final ||x|| / ||x0|| and the settling time (to simulation.regulation.settle ||x0||);
* status: ``ok``, ``degraded``, ``diverged at t = ...`` or ``failed: ...``, and ``why``: the
  warning codes that made it not ok (docs/status.md: failed or fallback samples, u left U,
  the sliding mode lost, the state left its box, the state not regulated);
* time per sample (the controller's mean wall time per MPC sample) and the sample statuses.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mmctl._io import write_text
from mmctl.config import CONTROLLER_KINDS, set_path, uses_ism, validate
from mmctl.errors import ConfigError
from mmctl.plots import overlay_plot, save
from mmctl.runs.metrics import RUN_METRICS
from mmctl.status import has_results
from mmctl.study.executors import WORKER_TIMEOUT
from mmctl.study.spec import build_sweep
from mmctl.study.sweep import run_sweep
from mmctl.study.table import SAMPLE_STATUSES, write_csv

# (column, header, format) of the metrics table
COLUMNS = (
    ("controller", "controller", "{}"),
    ("status", "status", "{}"),
    ("why", "why", "{}"),
    *((m.name, m.label, m.fmt) for m in RUN_METRICS if m.label is not None),
    ("time_per_sample_ms", "time per sample [ms]", "{:.2f}"),
    ("samples", "samples (solved/softened/retried/fallback/failed)", "{}"),
)
SIGNALS = ("x", "u0", "u", "s", "J")
PLANT_SIGNALS = ("h", "q")


@dataclass
class CompareResult:
    out: Path
    rows: list[dict[str, Any]]
    figures: list[Path]


def parse_kinds(text: str) -> list[str]:
    """``a,b,c`` -> validated list of controller kinds (each once)."""
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    if not kinds:
        raise ConfigError("--controllers", f"a comma-separated list of {', '.join(CONTROLLER_KINDS)}",
                          text)
    for k in kinds:
        if k not in CONTROLLER_KINDS:
            raise ConfigError("--controllers", f"controller kinds among {', '.join(CONTROLLER_KINDS)}",
                              k)
    if len(set(kinds)) != len(kinds):
        raise ConfigError("--controllers", "each controller kind once", text)
    return kinds


def run_compare(base: dict, kinds: list[str], out: Path, config_path: str, *, workers: int = 1,
                resume: bool = False, run_figures: bool = False, formats=("png",),
                stream=None, worker_timeout: float = WORKER_TIMEOUT) -> CompareResult:
    """Run ``kinds`` on ``base`` into ``out`` (a sweep folder), then tabulate and overlay."""
    spec = build_sweep(base, {"controller.kind": list(kinds)}, None)  # validates every variant
    for r in spec.runs:  # every variant must be valid before anything runs: raise its error
        if r.error:
            raw = copy.deepcopy(base)
            set_path(raw, "controller.kind", r.overrides["controller.kind"])
            validate(raw)
    res = run_sweep(spec, out, config_path, workers=workers, resume=resume, plots=run_figures,
                    stream=stream, worker_timeout=worker_timeout)
    rows = [table_row(r) for r in res.rows]
    write_tables(out, rows)
    figures = overlay_figures(out, res.rows, formats)
    return CompareResult(out, rows, figures)


def table_row(sweep_row: dict) -> dict[str, Any]:
    """One row of the metrics table from a sweep row (which carries the run's summary)."""
    kind = sweep_row["controller.kind"]
    row: dict[str, Any] = {"controller": kind, "status": sweep_row["status"],
                           "why": sweep_row.get("why", ""), "dir": sweep_row["dir"]}
    if not has_results(sweep_row["status"]):
        return row
    for m in RUN_METRICS:
        if m.label is not None:
            row[m.name] = sweep_row.get(m.name)
    tps = sweep_row.get("time_per_sample")
    row["time_per_sample_ms"] = None if tps in (None, "") else 1e3 * tps
    row["samples"] = "/".join(str(sweep_row.get(k, 0)) for k in SAMPLE_STATUSES)
    if not uses_ism(kind) or row.get("max_abs_s") in (None, ""):  # no ISM: no sliding variable
        row["max_abs_s"] = "n/a"
    return row


def _cell(row: dict, key: str, fmt: str) -> str:
    v = row.get(key)
    if v is None or v == "":
        return ""
    try:
        return fmt.format(v)
    except (ValueError, TypeError):
        return str(v)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    head = "| " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(_cell(r, k, f) for k, _, f in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body]) + "\n"


def write_tables(out: Path, rows: list[dict[str, Any]]) -> None:
    write_csv(out / "compare.csv", [{k: r.get(k, "") for k, _, _ in COLUMNS} | {"dir": r["dir"]}
                                    for r in rows])
    write_text(out / "compare.md", markdown_table(rows))


def overlay_figures(out: Path, sweep_rows: list[dict], formats=("png",)) -> list[Path]:
    """compare_<signal>.<fmt> for every signal, from the runs that finished (or diverged)."""
    from mmctl.trace import read_trace

    traces, labels = [], []
    for r in sweep_rows:
        p = out / r["dir"] / "traces.h5"
        if p.is_file():
            traces.append(read_trace(p))
            labels.append(r["controller.kind"])
    if not traces:
        return []
    signals = list(SIGNALS)
    if all(t.nonlinear for t in traces):
        signals += PLANT_SIGNALS
    written: list[Path] = []
    for sig in signals:
        written += save(overlay_plot(traces, labels, sig), out / f"compare_{sig}", formats)
    return written
