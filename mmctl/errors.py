"""Exception hierarchy: one root, specific subclasses whose messages say what to do."""

from __future__ import annotations


class MmctlError(Exception):
    """Root of every error mmctl raises on purpose."""


class ConfigError(MmctlError):
    """A configuration value is missing, malformed or inconsistent.

    Parameters
    ----------
    key
        Dotted path of the offending key, e.g. ``mpc.Np``.
    expected
        What a valid value looks like.
    got
        A short rendering of the value that was given.
    """

    def __init__(self, key: str, expected: str, got: object | None = None) -> None:
        self.key = key
        self.expected = expected
        self.got = got
        msg = f"{key}: expected {expected}"
        if got is not None:
            msg += f", got {_short(got)}"
        super().__init__(msg)


class DesignError(MmctlError):
    """The controller cannot be designed for this plant (e.g. no stabilising Riccati solution)."""


class ExpressionError(MmctlError):
    """A disturbance expression is not in the safe expression language."""


class RunError(MmctlError):
    """A run cannot be started or written (e.g. the run directory exists)."""


class Interrupted(Exception):  # noqa: N818 - it is the event, not an error
    """A run was asked to stop (SIGINT/SIGTERM); raised between two samples.

    Not an :class:`MmctlError`: it is no fault of the input, and it maps to exit codes
    130/143, not 2.
    """


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class MissingExtra(MmctlError, ImportError):  # noqa: N818 - named by the extra it asks for
    """An optional dependency is not installed; the message names the extra that brings it.

    Parameters
    ----------
    what
        What needed it, e.g. ``Trace.to_xarray``.
    module
        The missing module, e.g. ``xarray``.
    extra
        The extra of mmctl that installs it.
    """

    def __init__(self, what: str, module: str, extra: str = "analysis") -> None:
        self.what = what
        self.module = module
        self.extra = extra
        super().__init__(f"{what} needs {module}, which is not installed: "
                         f'pip install "mmctl[{extra}]"')
