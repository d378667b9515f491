"""``mmctl run``, ``mmctl validate`` and ``mmctl info``: one configuration, run or checked.

The commands parse their arguments and print; the run is :func:`mmctl.api.run`, the checks and
the derived values :func:`mmctl.diagnostics.diagnose`. Those (and the configuration layer) are
imported inside the commands: they load pydantic, yaml, scipy and piqp, which ``mmctl --help``
does not need.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

import mmctl
from mmctl.cli._common import STARTING, ConfigArg, SetOpt, clean_errors, phase
from mmctl.core.modes import format_eigenvalue
from mmctl.errors import ConfigError, Interrupted, signal_exit, signal_name
from mmctl.runs.metrics import RUN_METRICS


@clean_errors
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
    phase(STARTING)  # a signal before the run itself: nothing was written
    # lazy: the API and the configuration layer load pydantic, yaml and the numerics
    from mmctl.api import run as do_run  # the API's run: the CLI is a thin layer over it
    from mmctl.config import load

    t_cmd = time.perf_counter()
    if from_ is not None:
        if config is not None or set_:
            raise ConfigError("--from", "no CONFIG and no --set (the recorded config is re-run "
                              "as it is)", str(from_))
        config = from_ / "config.yaml"
        if not config.is_file():
            raise ConfigError("--from", "a run directory holding config.yaml", str(from_))
        _check_recorded(from_, config)
    elif config is None:
        raise ConfigError("CONFIG", "a configuration file (or --from RUN_DIR)", None)
    cfg = load(config, set_ or [])
    if from_ is not None:
        _warn_provenance(from_)

    try:
        outcome = do_run(cfg, out, plots=not no_plots, overwrite=overwrite, force=force)
    except (KeyboardInterrupt, Interrupted) as exc:
        typer.echo(f"mmctl: stopped by {signal_name(exc)}: {_kept(exc)}", err=True)
        raise typer.Exit(signal_exit(exc)) from None
    s = outcome.summary
    counts = ", ".join(f"{k} {v}" for k, v in s["status_counts"].items())
    typer.echo(f"run written to {outcome.out}: {s['status']}")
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
    """What an interrupted run left, as :func:`mmctl.runs.pipeline.run` recorded it."""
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


def _check_recorded(run_dir: Path, config: Path) -> None:
    """``--from RUN``: RUN/config.yaml must be the config its trace recorded (the trace's
    ``config`` attribute, of traces.h5 or of a kept traces.h5.partial): an edited config.yaml
    is refused, naming the first key that differs. A run without a trace says which file it
    re-runs.

    Raises
    ------
    RunError
        When config.yaml differs from the trace's config.
    ConfigError
        When config.yaml does not read.
    TraceError
        When the trace does not read (it cannot be checked).
    """
    import yaml

    from mmctl.config import read_yaml
    from mmctl.errors import RunError
    from mmctl.trace.guard import open_checked

    trace = next((p for p in (run_dir / "traces.h5", run_dir / "traces.h5.partial")
                  if p.exists()), None)
    if trace is None:
        typer.echo(f"mmctl: note: --from: {run_dir} holds no trace to check config.yaml "
                   f"against; re-running {config} as it is", err=True)
        return
    with open_checked(trace) as (f, _):
        recorded = f.attrs.get("config")
    recorded = recorded.decode("utf-8", "replace") if isinstance(recorded, bytes) else recorded
    on_disk = read_yaml(config, "--from")
    try:
        in_trace = yaml.safe_load(recorded) if isinstance(recorded, str) else None
    except (yaml.YAMLError, RecursionError):
        in_trace = None
    if not isinstance(in_trace, dict):
        raise RunError(f"--from: {trace} records no readable config to check {config} "
                       f"against; run the file itself: mmctl run {config}")
    if on_disk != in_trace:
        key = _first_difference(on_disk, in_trace)
        raise RunError(f"--from: {config} was edited after the run ({key} differs from the "
                       f"config recorded in {trace.name}); --from re-runs the recorded run: "
                       f"restore it, or run the edited file: mmctl run {config}")


def _first_difference(a: object, b: object, prefix: str = "") -> str:
    """The dotted key of the first difference between two parsed configs."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b or a[k] != b[k]:
                return _first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
    return prefix.rstrip(".") or "the whole file"


def _warn_provenance(run_dir: Path) -> None:
    from mmctl.runs.directory import read_summary
    from mmctl.runs.provenance import provenance  # lazy: pydantic (through the config layer)

    summary, _ = read_summary(run_dir)  # a small regular file, or nothing to compare
    if summary is None:
        return
    old = summary.get("provenance") or {}
    if not isinstance(old, dict):
        return
    now = provenance(old.get("seed"))
    diffs = [k for k in ("mmctl_version", "python", "packages") if old.get(k) != now.get(k)]
    if diffs:
        typer.echo(f"mmctl: note: {', '.join(diffs)} differ from the recorded run; results may "
                   "differ in the last digits", err=True)


@clean_errors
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
    # lazy: pydantic, yaml, and the design's scipy and piqp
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


@clean_errors
def info(config: ConfigArg, set_: SetOpt = None,
         as_json: Annotated[bool, typer.Option("--json", help="Print the derived values as "
                            "one JSON object (models with name, x_op, u_op, A, B, residual; n, "
                            "m, N, states, inputs; findings) instead of text.")] = False) -> None:
    """Print derived values (dimensions, Proposition 2, U0, x0 feasibility, time constants) and
    the findings of validate. Exit code 2 when run would refuse the configuration."""
    # lazy: pydantic, yaml, and the design's scipy and piqp
    from mmctl._io import strict as strict_json
    from mmctl.config import load
    from mmctl.diagnostics import diagnose, info_record, region_text

    cfg = load(config, set_ or [])
    d = diagnose(cfg)
    if as_json:
        typer.echo(json.dumps(strict_json(info_record(cfg, d)), allow_nan=False))
        if d.errors:
            raise typer.Exit(2)
        return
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
    if d.sup_phi is not None and not np.isfinite(d.sup_phi):
        out(f"disturbance: sampled max ||phi(t)||_2 on [0, {d.phi_horizon:g}] s = {d.sup_phi:.4f}: "
            "NOT FINITE, no bound holds (disturbance-nonfinite)")
    elif d.sup_phi is not None:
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

