"""Command-line interface: ``mmctl run | validate | info | sweep | compare | plot | summarize``.

Heavy modules (scipy, h5py, matplotlib) are imported inside the commands that need them.
Every :class:`~mmctl.errors.MmctlError` ends the command with exit code 2 and one line.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from mmctl._version import __version__
from mmctl.core.controllers import CONTROLLERS
from mmctl.errors import MmctlError

os.environ.setdefault("MPLBACKEND", "Agg")  # the CLI only saves figures, never shows them

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Robust multi-model predictive control via integral sliding modes: runs, figures, "
    "derived values.",
)

SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config key: KEY=VALUE (dotted key, YAML value). "
                 "Repeatable."),
]
ConfigArg = Annotated[Path, typer.Argument(help="YAML configuration file.")]
ByOpt = Annotated[str | None, typer.Option("--by", help="Group an ensemble by these swept keys "
                  "(comma-separated; default: every swept key but seed).")]


def _clean_errors(fn):
    """One line and an exit code for every error: 2 for the input (``mmctl: config error:
    ...``, ``trace error``, ``run error``, ...: the category says what failed), 3 for the system
    (disk full, I/O, permissions); a closed pipe (``mmctl info ... | head -1``) ends quietly
    with 0, as Unix tools do."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except BrokenPipeError:
            _quiet_pipe()
        except MmctlError as exc:
            _fail(f"mmctl: {exc.category}: {exc}", 2)
        except OSError as exc:  # the system, not the input: disk full, permissions, ...
            _fail(f"mmctl: system error: {exc}", 3)

    return wrapper


def _fail(line: str, code: int) -> None:
    try:
        typer.echo(line, err=True)
    except BrokenPipeError:
        pass
    trace = sys.modules.get("mmctl.trace")  # never imported here: it loads h5py
    if trace is not None and getattr(trace, "UNCLEAN", None):
        # an HDF5 file the library could not close after a write error: HDF5 would crash at
        # exit (a segfault), so leave now, with what has been said and written
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)
    raise typer.Exit(code) from None


def _quiet_pipe() -> None:
    """stdout's reader went away: stop quietly (exit 0), and keep Python from complaining
    when it flushes stdout at exit."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    raise typer.Exit(0) from None


def _version(value: bool) -> None:
    if value:
        typer.echo(f"mmctl {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """mmctl: experiment runner for the ISM + min-max multi-model MPC."""


@app.command()
@_clean_errors
def run(
    config: Annotated[Path | None, typer.Argument(help="YAML configuration file.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run directory (must not "
                                             "exist or be empty). Default: a new folder under "
                                             "runs/.")] = None,
    set_: SetOpt = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Skip the figures.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing run "
                         "directory (only one that holds an mmctl run).")] = False,
    from_: Annotated[Path | None, typer.Option("--from", help="Re-run exactly the run recorded "
                     "in this run directory (its resolved config.yaml).")] = None,
    profile: Annotated[bool, typer.Option("--profile", help="Print where the wall time "
                       "went.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Run even when the estimated trace "
                     "exceeds the free disk or the 20 GB cap.")] = False,
) -> None:
    """Simulate the closed loop and write config.yaml, traces.h5, summary.json, fig1-4.png.

    Exit code 0 when the run finished ok, 4 when it finished degraded (failed or fallback MPC
    samples, the input left U, or the sliding mode was lost: see the warnings), 1 when it
    diverged, 2 for a bad configuration or command line, 3 for a system error (disk full,
    permissions), 130/143 when interrupted by SIGINT/SIGTERM (the partial trace is kept as
    traces.h5.partial, marked incomplete).
    """
    from mmctl.api import run as do_run  # the API's run: the CLI is a thin layer over it
    from mmctl.config import load
    from mmctl.errors import ConfigError

    t_cmd = time.perf_counter()
    if from_ is not None:
        if config is not None or set_:
            raise ConfigError("--from", "no CONFIG and no --set (the recorded config is re-run "
                              "as it is)", str(from_))
        config = from_ / "config.yaml"
        if not config.is_file():
            raise ConfigError("--from", "a run directory holding config.yaml", str(from_))
    elif config is None:
        raise ConfigError("CONFIG", "a configuration file (or --from RUN_DIR)", None)
    cfg = load(config, set_ or [])
    if from_ is not None:
        _warn_provenance(from_)

    from mmctl.errors import Interrupted

    try:
        outcome = do_run(cfg, out, plots=not no_plots, overwrite=overwrite, force=force)
    except (KeyboardInterrupt, Interrupted) as exc:
        reason = exc.signal if isinstance(exc, Interrupted) else "SIGINT"
        typer.echo(f"mmctl: stopped by {reason}: {_kept(exc)}", err=True)
        raise typer.Exit(143 if reason == "SIGTERM" else 130) from None
    s = outcome.summary
    counts = ", ".join(f"{k} {v}" for k, v in s["status_counts"].items())
    typer.echo(f"run written to {outcome.out}: {s['status']}")
    from mmctl.runs.metrics import RUN_METRICS

    typer.echo("  " + ", ".join(f"{m.cli} = {_num(s[m.name], m.cli_fmt)}" for m in RUN_METRICS
                                if m.cli is not None))
    typer.echo(f"  samples: {counts}; wall time {s['wall_time']:.1f} s "
               f"({1e9 * s['time_per_fine_step']:.0f} ns per fine step, "
               f"{1e3 * s['time_per_sample']:.2f} ms per sample)")
    if profile:
        _print_profile(s, t_cmd)
    for w in s.get("warnings", []):
        typer.echo(f"warning: {w['code']}: {w['message']}", err=True)
    if s["status"] == "diverged":
        raise typer.Exit(1)
    if s["status"] == "degraded":
        raise typer.Exit(4)


def _kept(exc: BaseException) -> str:
    """What an interrupted run left, as :func:`mmctl.runs.directory.run` recorded it."""
    if getattr(exc, "complete", False):
        return (f"the run is complete ({exc.kept}, summary.json) but its figures are missing; "
                "redraw them with mmctl plot")
    if getattr(exc, "note", ""):
        return exc.note
    kept = getattr(exc, "kept", None)
    if kept is not None:
        return f"the partial trace is kept as {kept}, marked incomplete"
    return "no trace was written"


def _num(v: float | None, spec: str) -> str:
    """A summary number (None when it was not finite) for the run's report."""
    return "n/a" if v is None else format(v, spec)


def _process_age() -> float | None:
    """Seconds since this process started (Linux), to report the interpreter start-up."""
    try:
        ticks = os.sysconf("SC_CLK_TCK")
        start = float(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19]) / ticks
        uptime = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return uptime - start


def _print_profile(s: dict, t_cmd: float) -> None:
    import mmctl

    age = _process_age()
    since_import = time.perf_counter() - mmctl.IMPORTED_AT
    rows = []
    if age is not None:
        rows.append(("interpreter start-up and imports", max(age - since_import, 0.0) +
                     (t_cmd - mmctl.IMPORTED_AT)))
    else:
        rows.append(("imports (mmctl and the CLI)", t_cmd - mmctl.IMPORTED_AT))
    other = s["wall_time"] - s["import_time"] - s["design_time"] - s["jit_time"] - s["controller_time"] - \
        s["fine_time"] - s["write_time"] - s.get("plot_time", 0.0)
    rows += [
        ("imports of the numerical stack (scipy, piqp, h5py)", s["import_time"]),
        ("controller design (CARE, discretisation, condensing)", s["design_time"]),
        (f"fine-step kernel: import and compilation or cache load ({s['kernel']})", s["jit_time"]),
        (f"controller: {s['samples']} samples (mu° + QP)", s["controller_time"]),
        (f"fine steps: {s['fine_steps']} (kernel)", s["fine_time"]),
        ("disturbance, recording, HDF5 streaming and the rest of the loop", other),
        ("closing the trace", s["write_time"]),
        ("figures", s.get("plot_time", 0.0)),
    ]
    total = sum(v for _, v in rows)
    typer.echo("profile (wall time):")
    for label, v in rows:
        typer.echo(f"  {v:8.3f} s  {100 * v / total:5.1f} %  {label}")
    typer.echo(f"  {total:8.3f} s  total")


def _warn_provenance(run_dir: Path) -> None:
    import json

    from mmctl.runs.directory import provenance

    try:
        old = json.loads((run_dir / "summary.json").read_text()).get("provenance") or {}
    except (OSError, ValueError):
        return
    now = provenance(old.get("seed"))
    diffs = [k for k in ("mmctl_version", "python", "packages") if old.get(k) != now.get(k)]
    if diffs:
        typer.echo(f"mmctl: note: {', '.join(diffs)} differ from the recorded run; results may "
                   "differ in the last digits", err=True)


@app.command()
@_clean_errors
def validate(
    config: ConfigArg,
    set_: SetOpt = None,
    strict: Annotated[bool, typer.Option("--strict", help="Exit 2 on any warning too.")] = False,
) -> None:
    """Check a configuration without running it: the schema, the controller design (as run
    does it), B, Proposition 2, the input boxes, x0 against the state boxes.

    One line per finding (warning: KEY: message [code]). Exit code 2 on any error (run would
    refuse the configuration), and with --strict on any warning; 0 otherwise.
    """
    from mmctl.config import load
    from mmctl.diagnostics import diagnose

    cfg = load(config, set_ or [])
    d = diagnose(cfg)
    _print_findings(d)
    if d.errors or (strict and d.warnings):
        raise typer.Exit(2)
    note = f"; {len(d.warnings)} warning{'s' * (len(d.warnings) != 1)}" if d.warnings else ""
    typer.echo(f"{config}: ok ({cfg.name}: n = {cfg.n}, m = {cfg.m}, N = {cfg.N}{note})")


def _print_findings(d) -> None:
    for f in d.warnings:
        typer.echo(f"warning: {f.key}: {f.message} [{f.code}]")
    for f in d.errors:
        typer.echo(f"mmctl: config error: {f.key}: {f.message} [{f.code}]", err=True)


@app.command()
@_clean_errors
def info(config: ConfigArg, set_: SetOpt = None) -> None:
    """Print derived values (dimensions, Proposition 2, U0, x0 feasibility, time constants) and
    the findings of validate. Exit code 2 when run would refuse the configuration."""
    import numpy as np

    from mmctl.config import load
    from mmctl.diagnostics import diagnose, region_text

    cfg = load(config, set_ or [])
    d = diagnose(cfg)
    np.set_printoptions(precision=4, suppress=False, linewidth=100)
    out = typer.echo
    out(f"name: {d.name}")
    out(f"dimensions: n = {d.n}, m = {d.m}, N = {d.N}")
    out(f"extended state: full nN = {d.full_dim}, reduced (n-m)N+m = {d.reduced_dim}")
    out(f"B: singular values {d.B_singular_values}, condition number {d.B_condition:.4g}")
    verdict = "meets" if d.gain >= d.prop2_gain else "does NOT meet"
    paper = "meets" if d.gain >= d.prop2_gain_paper else "does NOT meet"
    out(f"Proposition 2: max||B+ A^alpha|| + gamma = {d.prop2_gain:.4f} (the bound its proof "
        f"uses); ism.gain = {d.gain:g} {verdict} it; the paper's ||B+|| max||A^alpha|| + gamma "
        f"= {d.prop2_gain_paper:.4f} (||B+|| = {d.Bplus_norm:.4g}, max||A^alpha|| = "
        f"{d.max_A_norm:.4g}): ism.gain {paper} it; delta = {d.delta:g}, ism.offset = "
        f"{d.offset:g}, ism.beta_max = {d.beta_max:g}")
    zero = {"holds": "yes", "equality": "yes, with equality (beta(0) = delta: s = 0 is kept "
            "since s(0) = 0, with no reaching margin)", "fails": "NO"}[d.prop2_zero]
    out(f"  with offset and cap, beta(x) = min({d.gain:g} |x| + {d.offset:g}, {d.beta_max:g}): "
        f"{region_text(d.prop2_region, d.prop2_zero, d.prop2_gain, d.delta)}; at x = 0: "
        f"{zero}; at x0: {'yes' if d.prop2_at_x0 else 'NO'} "
        f"(|x0| = {d.norm_x0:.4g}: gain |x0| + offset = {d.beta_x0:.4g}, required "
        f"{d.beta_required_x0:.4g}, cap {d.beta_max:g})")
    if d.sup_phi is not None:
        flag = "within" if d.sup_phi <= d.delta else "EXCEEDS"
        cap = "below" if d.sup_phi < d.beta_max else "NOT below"
        out(f"disturbance: sampled max ||phi(t)||_2 on [0, {d.phi_horizon:g}] s = {d.sup_phi:.4f}, "
            f"{flag} disturbance.delta = {d.delta:g}, {cap} ism.beta_max = {d.beta_max:g}")
    _print_uncertainty(d.uncertainty, out)
    out(f"ISM: enabled = {d.ism_enabled} (in use by {d.controller_kind}: {d.ism_active}), "
        f"beta(x) = min({d.gain:g} |x| + {d.offset:g}, {d.beta_max:g})")
    out(f"U  (mpc.u_bounds): lower {d.u_lower}, upper {d.u_upper}")
    out(f"U0 ({d.u0_source}): lower {d.u0_lower}, upper {d.u0_upper}")
    out(f"U0 + beta_max inside U: {'yes' if d.u0_plus_beta_inside_u else 'no'}")
    for a, bad in enumerate(d.x0_outside):
        state = "inside" if not bad else f"OUTSIDE (components {bad})"
        out(f"x0 in the state box of model {a + 1}: {state}")
    if d.same_dynamics:
        out("prediction models: all equal")
    if d.time_constants is not None:
        for a, tc in enumerate(d.time_constants):
            out(f"time constants of model {a + 1} [s]: {np.array2string(tc, precision=1)}")
    for a, ev in enumerate(d.eigenvalues or []):
        out(f"eigenvalues of A^{a + 1}: {np.array2string(ev, precision=4)}")
    _print_mode_checks(d.mode_checks, out)
    if d.tank is not None:
        tk = d.tank
        out(f"nonlinear plant around operating point {tk.reference} ({tk.reference_levels} "
            f"levels): h_ref = {tk.h_ref} m, q_ref = {tk.q_ref}, q in [0, {tk.q_max}]")
        out(f"  drift at x = 0, u = 0: matched B+ f = {tk.drift_matched} (input units; the ISM "
            f"rejects it with the disturbance), unmatched ||(I - B B+) f|| = "
            f"{tk.drift_unmatched_norm:.3e} m/s (a steady offset)")
    out(f"sampling: Ts = {d.Ts:g} s, fine step = {d.step:g} s ({d.steps_per_sample} per sample), "
        f"{d.total_steps} fine steps, {d.samples} samples")
    out(f"design: {'ok' if d.design_ok else 'FAILS (run refuses this configuration)'}; "
        f"{len(d.errors)} error(s), {len(d.warnings)} warning(s)")
    _print_findings(d)
    if d.errors:
        raise typer.Exit(2)


def _print_mode_checks(checks, out) -> None:
    """The lines of ``info`` about x0 and the unstable modes the loop meets (x0-unrecoverable)."""
    from mmctl.core.modes import format_eigenvalue

    if not checks:
        out("unstable modes the loop meets: none")
        return
    for ck in checks:
        ok = "yes" if ck.recoverable else "NO"
        if ck.active_from is None:
            ok += " (model never active in this run)"
        elif ck.active_from > 0:
            ok += f" (model active from t = {ck.active_from:g} s: it meets x(t) there, not x0)"
        out(f"unstable mode of model {ck.model}, {ck.dynamics}, inputs {ck.inputs}: lambda = "
            f"{format_eigenvalue(ck.eigenvalue)}, |w'x0| = {ck.coordinate:.4g}, stoppable only "
            f"below {ck.radius:.4g} (what the inputs push it back with, {ck.authority:.4g}, / "
            f"Re lambda): x0 recoverable {ok}")


def _print_uncertainty(u, out) -> None:
    """The lines of ``info`` about what the configuration adds to the paper (issue 13)."""
    if u is None:
        return
    if u.state_dependent:
        out(f"disturbance: phi depends on the state (evaluated at every fine step; max ||phi|| "
            f"above at x = 0); sampled state gain max ||phi(t, x) - phi(t, 0)||/||x|| = "
            f"{u.phi_state_gain:.4g}, disturbance.gamma = {u.gamma:g}")
    if u.unmatched:
        kind = "in t and x" if u.unmatched_state_dependent else "in t"
        out(f"unmatched disturbance d ({kind}, state unit per s): x' = A x + B (u + phi) + d; "
            "the ISM rejects only its part B B+ d (if beta covers it), (I - B B+) d acts on "
            "the sliding dynamics")
    nz = u.noise
    if nz is not None:
        if nz.kind == "white":
            what = "white at the fine step"
        elif nz.kind == "band_limited":
            what = f"band-limited, first-order low-pass at {nz.bandwidth:g} Hz"
        else:
            what = f"random steps held {nz.dwell:g} s"
        out(f"noise on phi: {what}, std {list(map(float, u.noise_std))}; clip_to_delta: "
            f"{'yes (phi clipped to gamma |x| + delta)' if nz.clip_to_delta else 'no'}")
    if u.switch_times is not None:
        pairs = ", ".join(f"{m} at {t:.4g} s" for t, m in zip(u.switch_times[:12],
                                                              u.switch_models[:12], strict=True))
        more = f", ... ({len(u.switch_times)} in all)" if len(u.switch_times) > 12 else ""
        out(f"switching.random (drawn from the seed): {pairs}{more}")
    if u.mismatch_relative is not None:
        out(f"model mismatch ({u.mismatch_source}): ||A_true^a - A^a|| / ||A^a|| = "
            f"{[round(float(v), 6) for v in u.mismatch_relative]}; Proposition 2 gain of the "
            f"simulated models {u.prop2_gain_true:.4f}")
    if u.random_elements:
        out(f"seed: {u.seed} ({', '.join(u.random_elements)} drawn from it, one stream each)")


def _csv_list(text: str | None, key: str, allowed: set[str] | None = None) -> list[str]:
    from mmctl.errors import ConfigError

    if not text:
        return []
    items = [t.strip() for t in text.split(",") if t.strip()]
    if allowed is not None:
        for t in items:
            if t not in allowed:
                raise ConfigError(key, f"a comma-separated list of {', '.join(sorted(allowed))}", t)
    return items


@app.command()
@_clean_errors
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
) -> None:
    """Run a parameter study: the grid product of the -p lists (and/or a sweep file), times
    --seeds.

    Exit code 0 when every run is ok, 1 when any is degraded, diverged, failed or not run
    (docs/status.md); 2 for bad input. --seeds on a config without a random element warns
    (its runs are identical).
    """
    from mmctl.config import apply_overrides, read_yaml, validate
    from mmctl.errors import ConfigError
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
    spec = build_sweep(base, grid, random)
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
    from mmctl.errors import Interrupted
    from mmctl.study.sweep import run_sweep

    try:
        res = run_sweep(spec, out, str(config), workers=workers, executor=executor,
                        scheduler=scheduler, resume=resume, fail_fast=fail_fast,
                        retry_failed=retry_failed, plots=not no_plots)
    except Interrupted as exc:
        reason = str(exc)
        typer.echo(f"mmctl: sweep stopped by {reason}: summary.csv in {out} says what is on disk; "
                   "complete it with --resume", err=True)
        raise typer.Exit(143 if reason == "SIGTERM" else 130) from None
    for name, why in res.damaged:
        typer.echo(f"mmctl: note: {name} was damaged ({why}): rerun", err=True)
    bad = [r for r in res.rows if r["status"] != "ok"]
    damaged = f"; {len(res.damaged)} damaged, rerun" if res.damaged else ""
    typer.echo(f"sweep written to {res.out}: {len(res.rows) - len(bad)} ok, {len(bad)} not ok "
               f"({res.ran} run now, {res.skipped} already done{damaged})")
    for r in bad[:10]:
        why = f" ({r['why'].replace(',', ', ')})" if r.get("why") else ""
        typer.echo(f"  {r['name']}: {r['status']}{why}")
    if bad:
        raise typer.Exit(1)


def _warn_without_random_element(base_cfg, grid: dict, random: dict | None, k: int) -> None:
    """--seeds on a config whose runs draw nothing from the seed: one warning line (stderr),
    the K runs of each grid point are identical (docs/status.md). A swept key inside (or
    above) a random element's section (disturbance.noise, switching.random, plant.mismatch)
    may add one, so it counts as one."""
    from mmctl.config import Config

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


@app.command()
@_clean_errors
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
) -> None:
    """Run several controllers on the same plant, disturbance and schedule; write overlay
    figures (compare_x, _u0, _u, _s, _J, and _h, _q for the nonlinear plant) and a metrics
    table (compare.md, compare.csv: ISE, max violation, max |s|, input effort, time per sample).

    Exit code 0 when every controller finished ok, 1 when one was degraded, diverged or failed.
    """
    from mmctl.config import apply_overrides, read_yaml, validate
    from mmctl.study.compare import markdown_table, parse_kinds, run_compare

    kinds = parse_kinds(controllers)
    formats = _csv_list(format_, "--format", {"png", "pdf", "svg"}) or ["png"]
    base = apply_overrides(read_yaml(config), set_ or [])
    cfg = validate(base)
    if out is None:
        from mmctl.runs.directory import fresh_run_dir

        out = fresh_run_dir(f"compare-{cfg.name}")
    res = run_compare(base, kinds, out, str(config), workers=workers, resume=resume,
                      run_figures=run_figures, formats=formats)
    typer.echo(f"comparison written to {res.out}")
    typer.echo(markdown_table(res.rows), nl=False)
    for p in res.figures:
        typer.echo(str(p))
    if any(r["status"] != "ok" for r in res.rows):
        raise typer.Exit(1)


@app.command()
@_clean_errors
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
    from mmctl.errors import ConfigError

    formats = _csv_list(format_, "--format", {"png", "pdf", "svg"}) or ["png"]
    if by is not None and not ensemble:
        raise ConfigError("--by", "--ensemble (it groups the runs of an ensemble)", by)
    if ok_only and not (x or metric):
        raise ConfigError("--ok-only", "--x and --metric (it filters a sweep's metric plot)",
                          "--ok-only")
    if ensemble:
        others = [o for o, v in (("--compare", compare), ("--x", x), ("--metric", metric),
                                 ("--hue", hue), ("--fig", fig)) if v]
        if others:
            raise ConfigError("--ensemble", "sweep folders and none of --compare, --x, "
                              "--metric, --hue, --fig", others[0])
        if len(paths) > 1 and out is None:
            raise ConfigError("--out", "an output folder for the ensemble of several sweep "
                              "folders", None)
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
        from mmctl.plots import compare_plot, save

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
        from mmctl.plots import metric_plot, save
        from mmctl.study.table import load_rows

        if not (x and metric):
            raise ConfigError("--x/--metric", "both --x KEY and --metric NAME", None)
        rows = load_rows(path)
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
    from mmctl.plots import FIGURES, save_figures

    figs = [int(k) for k in _csv_list(fig, "--fig", {str(k) for k in FIGURES})] or list(FIGURES)
    trace = _open_trace(path)
    if fig and 5 in figs and not trace.nonlinear:
        raise ConfigError("--fig", "figures 1-4 (Fig. 5, levels and flows, needs a trace of the "
                          "nonlinear plant)", fig)
    dest = out or (path if path.is_dir() else path.parent)
    for p in save_figures(trace, dest, figs, formats):
        typer.echo(str(p))


def _open_trace(path: Path):
    from mmctl.errors import TraceError

    p = path / "traces.h5" if path.is_dir() else path
    if not p.is_file():
        raise TraceError(f"PATH: {path} is not a traces.h5 file or a run folder that holds one")
    from mmctl.trace import read_trace

    try:
        return read_trace(p, lazy=True)
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        reason = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise TraceError(f"PATH: {p} is not a readable mmctl trace ({reason})") from None


# the columns of summarize's compact table after name, status and why: the metrics a reader
# looks at first (those summary.csv has: the regulation metrics of docs/status.md among them),
# then the swept keys
KEY_METRICS = ("ise", "final_to_initial", "settling_time", "max_state_violation",
               "max_abs_s")


def summary_columns(header: list[str], columns: str | None = None, all_: bool = False) -> list[str]:
    """The columns ``summarize`` prints of a summary.csv with ``header``: ``--all`` every
    column but ``dir``; ``--columns a,b`` those (each checked); by default a compact table:
    ``sweep`` (merged folders), ``name``, ``status``, ``why`` (when summary.csv has it), the
    :data:`KEY_METRICS` it has, the swept keys.

    Raises
    ------
    ConfigError
        On ``--columns`` for a column summary.csv does not have, or with ``--all``.
    """
    from mmctl.errors import ConfigError
    from mmctl.study.stats import SWEEP_KEY, swept_keys

    if columns is not None:
        if all_:
            raise ConfigError("--columns", "either --columns or --all", "--all")
        cols = _csv_list(columns, "--columns")
        for c in cols:
            if c not in header:
                raise ConfigError("--columns", f"columns of summary.csv ({', '.join(header)})", c)
        if not cols:
            raise ConfigError("--columns", "a comma-separated list of columns", columns)
        return list(dict.fromkeys(cols))
    if all_:
        return [c for c in header if c != "dir"]
    keys = swept_keys(header)
    lead = [c for c in (SWEEP_KEY, "name", "status", "why") if c in header]
    metrics = [m for m in KEY_METRICS if m in header]
    return list(dict.fromkeys([*lead, *metrics, *(k for k in keys if k != SWEEP_KEY)]))


@app.command()
@_clean_errors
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
    from rich.console import Console
    from rich.table import Table

    from mmctl.errors import ConfigError

    if by is not None and not stats:
        raise ConfigError("--by", "--stats (it groups the runs of an ensemble)", by)
    if out is not None and not stats:
        raise ConfigError("--out", "--stats (the run table is printed, not written)", str(out))
    if stats:
        bad = [o for o, v in (("--sort", sort), ("--only-changed", only_changed),
                              ("--columns", columns), ("--all", all_)) if v]
        if bad:
            raise ConfigError("--stats", "no --sort, --only-changed, --columns or --all (they "
                              "shape the run table, which --stats does not print)", bad[0])
        from mmctl.api import stats as ensemble_stats

        if len(sweep_dirs) > 1 and out is None:
            raise ConfigError("--out", "an output folder for the statistics of several sweep "
                              "folders", None)
        dest = out or sweep_dirs[0]
        if not len(ensemble_stats(sweep_dirs, by=by, write=True, out=out)):
            typer.echo("no runs")
            return
        typer.echo((dest / "stats.md").read_text(encoding="utf-8"), nl=False)
        typer.echo(str(dest / "stats.csv"))
        typer.echo(str(dest / "stats.md"))
        return
    from mmctl.api import sweep_rows

    rows, _ = sweep_rows(sweep_dirs)
    if not rows:
        typer.echo("no runs")
        return
    header = list(rows[0])
    cols = summary_columns(header, columns, all_)
    if sort:
        if sort not in rows[0]:
            raise ConfigError("--sort", f"a column of summary.csv ({', '.join(header)})", sort)

        def key(r: dict) -> tuple:
            try:
                return (0, float(r[sort]), "")
            except ValueError:
                return (1, 0.0, r[sort])

        rows = sorted(rows, key=key)
    if only_changed:
        cols = [c for c in cols if c in ("name",) or len({r[c] for r in rows}) > 1]
    table = Table(show_lines=False)
    for c in cols:
        table.add_column(c, overflow="fold")
    cells = [[_fmt(r[c]) for c in cols] for r in rows]
    for line in cells:
        table.add_row(*line)
    # a terminal: its width; a pipe or a file: as wide as the columns need (a cell folds
    # beyond 120 characters)
    console = Console()
    if not console.is_terminal:
        need = sum(min(max([len(c), *(len(line[i]) for line in cells)]), 120) + 3
                   for i, c in enumerate(cols))
        console = Console(width=max(80, need + 1))
    console.print(table)


def _fmt(v: str) -> str:
    try:
        f = float(v)
    except ValueError:
        return v
    if f.is_integer() and abs(f) < 1e9 and "." not in v and "e" not in v.lower():
        return v
    return f"{f:.4g}"


def _quiet_h5py_unraisable(hook):
    """An unraisable-exception hook that drops the OSErrors h5py raises while garbage
    collecting the objects of a file whose disk filled (the failure itself is already reported
    in one line and the partial trace marked); everything else goes to ``hook``."""

    def quiet(unraisable) -> None:
        obj, tb = unraisable.object, unraisable.exc_traceback
        where = [str(getattr(obj, "__module__", "")), repr(obj)]
        while tb is not None:
            where.append(tb.tb_frame.f_code.co_filename)
            tb = tb.tb_next
        if isinstance(unraisable.exc_value, (OSError, RuntimeError)) and \
                any("h5py" in w for w in where):
            return
        hook(unraisable)

    return quiet


def main() -> None:
    """Console-script entry point."""
    sys.unraisablehook = _quiet_h5py_unraisable(sys.unraisablehook)
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("mmctl: interrupted", err=True)
        sys.exit(130)
    except BrokenPipeError:
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
