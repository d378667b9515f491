"""The console script ``mmctl`` (and ``python -m mmctl``): SIGTERM is caught from the first
line, before the command-line interface is imported (``import mmctl.cli`` takes a few tenths of
a second, a command's own imports a second or two more), so that a SIGTERM at any moment ends
the command with exit code 143 and a line saying what was interrupted, never silently.

Inside a command (:func:`sigterm_raises`, entered by ``mmctl.cli._common.clean_errors``) SIGTERM
raises :class:`mmctl.errors.Terminated` where the program is, as SIGINT raises
KeyboardInterrupt; before it (the imports, the parsing of the command line, where typer would
turn the exception into a silent exit code) it is only noted, and raised as the command starts.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator

from mmctl.errors import Terminated

BEFORE = "while starting (imports, the command line): nothing was written"
_PENDING: list[str] = []  # a SIGTERM that came before the command started
_RAISING: list[bool] = [False]  # inside a command: SIGTERM raises


def _terminated(signum, frame) -> None:
    if _RAISING[0]:
        raise Terminated()
    _PENDING.append("SIGTERM")


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """SIGTERM raises :class:`~mmctl.errors.Terminated` in the ``with`` block (a SIGTERM noted
    before it raises at once). Outside the console script (no handler installed) nothing
    changes."""
    _RAISING[0] = True
    try:
        if _PENDING:
            _PENDING.clear()
            exc = Terminated()
            exc.note = BEFORE
            raise exc
        yield
    finally:
        _RAISING[0] = False


def _stopped_outside_a_command() -> None:
    if _PENDING:
        with contextlib.suppress(OSError):
            print(f"mmctl: stopped by SIGTERM {BEFORE}", file=sys.stderr)
        sys.exit(143)


def main() -> None:
    """Catch SIGTERM, then run the command-line interface (:func:`mmctl.cli.main`)."""
    signal.signal(signal.SIGTERM, _terminated)
    from mmctl.cli import main as cli_main

    try:
        cli_main()
    finally:
        _stopped_outside_a_command()  # a SIGTERM no command took (--help, a bad option)
