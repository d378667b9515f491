"""mmctl: experiment runner for robust multi-model predictive control via integral sliding modes.

Reproduces Galván-Guerra, Incremona, Fridman, Ferrara, "Robust Multi-Model Predictive Control
via Integral Sliding Modes", IEEE Control Systems Letters, 2022.

The Python API (docs/api.md) is importable from here; nothing numerical is imported until a
name is used, so that ``import mmctl`` and ``mmctl --help`` stay light::

    import mmctl
    res = mmctl.simulate(mmctl.load_config("configs/four_tank.yaml"))
    mmctl.plots.fig1(res.trace)
"""

import time as _time

from mmctl._version import __version__

IMPORTED_AT = _time.perf_counter()  # for `mmctl run --profile`

_API = ("load_config", "info", "validate", "simulate", "run", "open_trace", "sweep", "stats",
        "ensemble_bands", "compare", "Result")
_ERRORS = ("MmctlError", "ConfigError", "DesignError", "ExpressionError", "RunError",
           "MissingExtra", "Interrupted")
__all__ = [*_API, *_ERRORS, "Config", "Trace", "plots", "__version__"]


def __getattr__(name: str):
    if name in _API:
        from mmctl import api

        return getattr(api, name)
    if name in _ERRORS:
        from mmctl import errors

        return getattr(errors, name)
    if name == "Config":
        from mmctl.config import Config

        return Config
    if name == "Trace":
        from mmctl.trace import Trace

        return Trace
    if name == "plots":
        import importlib

        return importlib.import_module("mmctl.plots")
    raise AttributeError(f"module 'mmctl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
