"""Command-line interface: ``mmctl run | validate | info | sweep | compare | plot | summarize``.

One module per group of commands: :mod:`~mmctl.cli.run` (run, validate, info),
:mod:`~mmctl.cli.study` (sweep, compare, summarize), :mod:`~mmctl.cli.plot` (plot);
:mod:`~mmctl.cli._common` holds the typer ``app``, the error handling and the shared options.
The commands only parse arguments and print: the work is done by :mod:`mmctl.api`,
:mod:`mmctl.diagnostics`, :mod:`mmctl.study` and :mod:`mmctl.plots`, imported inside the
commands so that ``mmctl --help`` stays light. Every :class:`~mmctl.errors.MmctlError` ends
the command with exit code 2 and one line.
"""

from __future__ import annotations

from mmctl.cli._common import app, main
from mmctl.cli.plot import plot
from mmctl.cli.run import info, run, validate
from mmctl.cli.study import _warn_without_random_element, compare, summarize, sweep

# registered here, in the order `mmctl --help` lists them
for _command in (run, validate, info, sweep, compare, plot, summarize):
    app.command()(_command)
del _command

__all__ = ["_warn_without_random_element", "app", "main"]
