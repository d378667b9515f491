"""Command-line interface: ``mmctl run | validate | info``.

Heavy modules (scipy, h5py, matplotlib) are imported inside the commands that need them.
Every :class:`~mmctl.errors.MmctlError` ends the command with exit code 2 and one line.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Annotated

import typer

from mmctl import __version__
from mmctl.errors import MmctlError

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


def _clean_errors(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except MmctlError as exc:
            kind = "config error" if type(exc).__name__ == "ConfigError" else "error"
            typer.echo(f"mmctl: {kind}: {exc}", err=True)
            raise typer.Exit(2) from None

    return wrapper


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
    config: ConfigArg,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Run directory (must not "
                                             "exist or be empty). Default: a new folder under "
                                             "runs/.")] = None,
    set_: SetOpt = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Skip the figures.")] = False,
) -> None:
    """Simulate the closed loop and write config.yaml, traces.h5, summary.json, fig1-4.png."""
    from mmctl.config import load
    from mmctl.rundir import run as do_run

    cfg = load(config, set_ or [])
    outcome = do_run(cfg, out, plots=not no_plots)
    s = outcome.summary
    counts = ", ".join(f"{k} {v}" for k, v in s["status_counts"].items())
    typer.echo(f"run written to {outcome.out}")
    typer.echo(
        f"  final |x| = {s['final_norm_x']:.3e}, ISE = {s['ise']:.4e}, max |s| = "
        f"{s['max_abs_s']:.2e}, max state violation = {s['max_state_violation']:.2e}"
    )
    typer.echo(f"  samples: {counts}; wall time {s['wall_time']:.1f} s "
               f"({1e6 * s['time_per_fine_step']:.1f} us per fine step, "
               f"{1e3 * s['time_per_sample']:.2f} ms per sample)")


@app.command()
@_clean_errors
def validate(config: ConfigArg, set_: SetOpt = None) -> None:
    """Check a configuration without running it."""
    from mmctl.config import load

    cfg = load(config, set_ or [])
    typer.echo(f"{config}: ok ({cfg.name}: n = {cfg.n}, m = {cfg.m}, N = {cfg.N})")


@app.command()
@_clean_errors
def info(config: ConfigArg, set_: SetOpt = None) -> None:
    """Print derived values: dimensions, the Proposition 2 gain, U0, x0 feasibility, time constants."""
    import numpy as np

    from mmctl.config import load
    from mmctl.core.ism import proposition2_gain
    from mmctl.core.models import MultiModel, four_tank_time_constants
    from mmctl.experiment import build, sup_disturbance_norm

    cfg = load(config, set_ or [])
    c = cfg.cfg
    N, n, m = cfg.N, cfg.n, cfg.m
    np.set_printoptions(precision=4, suppress=False, linewidth=100)
    out = typer.echo
    out(f"name: {cfg.name}")
    out(f"dimensions: n = {n}, m = {m}, N = {N}")
    out(f"extended state: full nN = {n * N}, reduced (n-m)N+m = {(n - m) * N + m}")
    gamma = c.disturbance.gamma if c.disturbance else 0.0
    delta = c.disturbance.delta if c.disturbance else 0.0
    g2 = proposition2_gain(MultiModel(cfg.A, cfg.B), gamma)
    verdict = "meets" if c.ism.gain > g2 else "does NOT meet"
    out(f"Proposition 2: ||B+|| max||A^alpha|| + gamma = {g2:.4f}; ism.gain = {c.ism.gain:g} "
        f"{verdict} it (strictly); delta = {delta:g}, ism.offset = {c.ism.offset:g}")
    exp = build(cfg)
    if c.disturbance and c.disturbance.expr:
        sup = sup_disturbance_norm(exp)
        horizon = min(exp.sim.duration, 100.0)
        flag = "within" if sup <= delta else "EXCEEDS"
        out(f"disturbance: sampled max ||phi(t)||_2 on [0, {horizon:g}] s = {sup:.4f}, {flag} "
            f"disturbance.delta = {delta:g}")
    out(f"ISM: enabled = {c.ism.enabled}, beta(x) = min({c.ism.gain:g} |x| + {c.ism.offset:g}, "
        f"{c.ism.beta_max:g})")
    out(f"U  (mpc.u_bounds): lower {cfg.u_lower}, upper {cfg.u_upper}")
    out(f"U0 ({cfg.u0_source}): lower {cfg.u0_lower}, upper {cfg.u0_upper}")
    bmax = c.ism.beta_max if c.ism.enabled else 0.0
    lo_ok = np.all(cfg.u0_lower - bmax >= cfg.u_lower - 1e-12)
    hi_ok = np.all(cfg.u0_upper + bmax <= cfg.u_upper + 1e-12)
    out(f"U0 + beta_max inside U: {'yes' if lo_ok and hi_ok else 'no'}")
    for a in range(N):
        lo, hi = cfg.x_lower[a], cfg.x_upper[a]
        bad = [i + 1 for i in range(n) if not lo[i] <= cfg.x0[i] <= hi[i]]
        state = "inside" if not bad else f"OUTSIDE (components {bad})"
        out(f"x0 in the state box of model {a + 1}: {state}")
    if c.plant.kind == "four_tank":
        p = cfg.four_tank_parameters()
        for a, op in enumerate(cfg.four_tank_points()):
            out(f"time constants of model {a + 1} [s]: "
                f"{np.array2string(four_tank_time_constants(p, op.h_s), precision=1)}")
    else:
        for a in range(N):
            ev = np.linalg.eigvals(cfg.A[a])
            out(f"eigenvalues of A^{a + 1}: {np.array2string(ev, precision=4)}")
    K = exp.sim.steps_per_sample
    out(f"sampling: Ts = {exp.sim.Ts:g} s, fine step = {exp.sim.step:g} s ({K} per sample), "
        f"{exp.sim.total_steps} fine steps, {-(-exp.sim.total_steps // K)} samples")


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("mmctl: interrupted", err=True)
        sys.exit(130)
