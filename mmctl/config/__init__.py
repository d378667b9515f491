"""Configuration: YAML loading, ``--set`` overrides, schema and consistency checks.

Loading never executes anything: YAML is read with ``yaml.safe_load`` and disturbance
expressions go through :mod:`mmctl.core.disturbance`'s whitelist. Every problem is reported
as a :class:`~mmctl.errors.ConfigError` naming the dotted key. This package imports the core
(numpy, the settings dataclasses it maps onto) but neither h5py nor matplotlib.

Modules: :mod:`~mmctl.config.files` (reading text and YAML safely),
:mod:`~mmctl.config.overrides` (``--set``), :mod:`~mmctl.config.schema` (the keys, their types
and defaults), :mod:`~mmctl.config.arrays` (values to checked arrays) and
:mod:`~mmctl.config.resolved` (:class:`Config`: the validated configuration).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import ValidationError

from mmctl.config.budget import check_design_budget, design_estimate
from mmctl.config.files import (
    check_size,
    parse_value,
    parse_yaml,
    read_text_file,
    read_yaml,
    to_yaml,
)
from mmctl.config.overrides import apply_overrides, get_path, set_path, split_assignment
from mmctl.config.resolved import Config, require_usable_input_matrix
from mmctl.config.schema import (
    CONTROLLER_KINDS,
    MAX_DESIGN_BYTES,
    MAX_DESIGN_FLOPS,
    MAX_HORIZON,
    MAX_SCENARIO_VARIABLES,
    MAX_SEED,
    MAX_TRACE_BYTES,
    SCENARIO_KINDS,
    TRACE_KEYS,
    RawConfig,
    uses_ism,
    validation_error,
)
from mmctl.errors import ConfigError

__all__ = [
    "CONTROLLER_KINDS", "MAX_DESIGN_BYTES", "MAX_DESIGN_FLOPS", "MAX_HORIZON",
    "MAX_SCENARIO_VARIABLES", "MAX_SEED", "MAX_TRACE_BYTES",
    "SCENARIO_KINDS", "TRACE_KEYS", "Config", "apply_overrides", "check_design_budget",
    "check_size", "design_estimate", "get_path", "load",
    "parse_value", "parse_yaml", "read_text_file", "read_yaml", "require_usable_input_matrix",
    "set_path", "split_assignment", "to_yaml", "uses_ism", "validate",
]


def validate(data: dict) -> Config:
    """Validate a raw mapping into a :class:`Config`."""
    try:
        cfg = RawConfig.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc) from None
    try:
        config = Config(cfg)
    except ConfigError:
        raise
    except (ValueError, TypeError, ArithmeticError, np.linalg.LinAlgError, RecursionError,
            MemoryError) as exc:  # a check this module misses: still one line, never a traceback
        raise ConfigError("<config>", "a configuration mmctl can check",
                          f"{type(exc).__name__}: {exc}") from None
    check_design_budget(config)  # before anything builds the design (issue 20, item 11)
    return config


def load(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Read, override and validate a configuration file."""
    data = read_yaml(path)
    if overrides:
        data = apply_overrides(data, overrides)
    return validate(data)
