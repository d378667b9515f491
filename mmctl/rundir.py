"""One run on disk: DIR/config.yaml, DIR/traces.h5, DIR/summary.json, DIR/fig1..4.png."""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from mmctl import __version__
from mmctl.config import Config, to_yaml
from mmctl.errors import RunError


@dataclass
class RunOutcome:
    out: Path
    summary: dict


def safe_name(name: str) -> str:
    """A folder-safe rendering of a run name (no separators, no leading dots)."""
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "run"
    return s[:80]


def fresh_run_dir(name: str, root: Path = Path("runs")) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{safe_name(name)}-{stamp}"
    out = base
    k = 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


def prepare_out(out: Path | None, name: str) -> Path:
    """Create the run directory; an existing non-empty directory is never reused."""
    if out is None:
        out = fresh_run_dir(name)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RunError(f"{out} already exists and is not empty: mmctl never overwrites a run; "
                       "choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot create run directory {out}: {exc}") from None
    return out


def run(cfg: Config, out: Path | None = None, plots: bool = True) -> RunOutcome:
    """Simulate ``cfg`` and write the run directory."""
    from mmctl.experiment import build
    from mmctl.trace import TraceWriter

    wall0 = time.perf_counter()
    out = prepare_out(out, cfg.name)
    config_yaml = to_yaml(cfg.raw)
    (out / "config.yaml").write_text(config_yaml, encoding="utf-8")
    exp = build(cfg)
    t_design = time.perf_counter()
    controller = exp.controller()
    design_time = time.perf_counter() - t_design
    writer = TraceWriter(
        out / "traces.h5", n=cfg.n, m=cfg.m, N=cfg.N, Np=exp.mpc.Np, config_yaml=config_yaml,
        attrs={"x_lower": cfg.x_lower, "x_upper": cfg.x_upper, "u_lower": cfg.u_lower,
               "u_upper": cfg.u_upper, "seed": -1 if cfg.cfg.seed is None else cfg.cfg.seed},
    )
    writer.set_attrs(u0_lower=cfg.u0_lower, u0_upper=cfg.u0_upper)
    try:
        result = exp.run(writer, controller)
    except BaseException as exc:
        # an interrupted run is incomplete (a sweep's --resume reruns it); any other
        # exception is a failure of this configuration
        status = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
        writer.close(complete=False, status=f"{status}: {type(exc).__name__}")
        summary = {"name": cfg.name, "status": status, "error": str(exc) or type(exc).__name__,
                   "mmctl_version": __version__}
        _write_json(out / "summary.json", summary)
        raise
    t_write = time.perf_counter()
    writer.close(complete=True)
    write_time = time.perf_counter() - t_write
    summary = {
        "name": cfg.name,
        "status": "ok",
        "mmctl_version": __version__,
        "ise": result.ise,
        "final_norm_x": float(np.linalg.norm(result.x_final)),
        "max_abs_s": result.max_abs_s,
        "max_state_violation": result.max_violation,
        "max_state_violation_all_models": result.max_violation_all,
        "status_counts": result.status_counts,
        "samples": result.samples,
        "fine_steps": result.fine_steps,
        "design_time": design_time,
        "controller_time": result.controller_time,
        "fine_time": result.fine_time,
        "time_per_sample": result.controller_time / max(result.samples, 1),
        "time_per_fine_step": result.fine_time / max(result.fine_steps, 1),
        "write_time": write_time,
        "kernel": result.extra.get("kernel"),
        "jit_time": result.extra.get("jit_time"),
    }
    if plots:
        from mmctl.plots import save_figures
        from mmctl.trace import read_trace

        t_plot = time.perf_counter()
        save_figures(read_trace(out / "traces.h5"), out)
        summary["plot_time"] = time.perf_counter() - t_plot
    summary["wall_time"] = time.perf_counter() - wall0
    _write_json(out / "summary.json", summary)
    return RunOutcome(out, summary)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8")
    tmp.replace(path)


def _json_default(v: object) -> object:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v).__name__)
