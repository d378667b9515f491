"""What every command of the CLI shares: the typer app, the one-line error handling and exit
codes, the options several commands take, and the console-script entry point.

Nothing heavy is imported here (``mmctl --help`` stays light: tests/project/test_startup.py): the
command modules import the configuration layer (pydantic, yaml), the numerics (scipy, piqp),
the traces (h5py) and the figures (matplotlib) inside the commands that need them.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from mmctl._version import __version__
from mmctl.errors import ConfigError, MmctlError, quiet_h5py_unraisable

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
FORMATS = {"png", "pdf", "svg"}  # the figure formats of --format

F = TypeVar("F", bound=Callable[..., Any])


def clean_errors(fn: F) -> F:
    """One line and an exit code for every error: 2 for the input (``mmctl: config error:
    ...``, ``trace error``, ``run error``, ...: the category says what failed), 3 for the system
    (disk full, I/O, permissions); a closed pipe (``mmctl info ... | head -1``) ends quietly
    with 0, as Unix tools do.

    Parameters
    ----------
    fn : callable
        A command.

    Returns
    -------
    callable
        The command, with its errors turned into a line on stderr and an exit code.
    """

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

    return wrapper  # type: ignore[return-value]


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


def csv_list(text: str | None, key: str, allowed: set[str] | None = None) -> list[str]:
    """The items of a comma-separated option value.

    Parameters
    ----------
    text : str or None
        The option's value (None or empty: no items).
    key : str
        The option, named in the error.
    allowed : set of str, optional
        The values an item may take.

    Returns
    -------
    list of str
        The stripped, non-empty items, in order.

    Raises
    ------
    ConfigError
        On an item outside ``allowed``.
    """
    if not text:
        return []
    items = [t.strip() for t in text.split(",") if t.strip()]
    if allowed is not None:
        for t in items:
            if t not in allowed:
                raise ConfigError(key, f"a comma-separated list of {', '.join(sorted(allowed))}", t)
    return items


def refuse_with(option: str, expected: str, others: dict[str, object]) -> None:
    """Refuse the first of ``others`` that is given together with ``option``.

    Parameters
    ----------
    option : str
        The option that excludes the others (named in the error).
    expected : str
        What ``option`` expects instead, for the message.
    others : dict
        Option name -> its value (given when truthy).

    Raises
    ------
    ConfigError
        Naming ``option`` and the first other option given.
    """
    given = [name for name, value in others.items() if value]
    if given:
        raise ConfigError(option, expected, given[0])


def require_out_for_several(paths: Sequence[Path], out: Path | None, what: str) -> None:
    """Several sweep folders have no folder of their own to write ``what`` into: ``--out``.

    Raises
    ------
    ConfigError
        On ``--out`` when there are several ``paths`` and no ``out``.
    """
    if len(paths) > 1 and out is None:
        raise ConfigError("--out", f"an output folder for the {what} of several sweep folders",
                          None)


def main() -> None:
    """Console-script entry point (``mmctl``, ``python -m mmctl``)."""
    quiet_h5py_unraisable()  # h5py's errors while collecting a full disk's objects
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("mmctl: interrupted", err=True)
        sys.exit(130)
    except BrokenPipeError:
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
