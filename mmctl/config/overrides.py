"""``--set KEY=VALUE`` overrides: dotted keys (list items by index) into a raw mapping."""

from __future__ import annotations

import copy
from typing import Any

from mmctl.config.files import check_size, parse_value
from mmctl.errors import ConfigError


def split_assignment(item: str, option: str, form: str) -> tuple[str, str]:
    """``KEY=TEXT`` of ``--set`` or ``-p`` -> (dotted KEY, TEXT); ``form`` names the syntax."""
    if "=" not in item:
        raise ConfigError(option, form, item)
    key, _, text = item.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(option, "a dotted key such as mpc.Np", item)
    return key, text


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``KEY=VALUE`` overrides (dotted keys, list indices as numbers, YAML values)."""
    out = copy.deepcopy(data)
    for item in overrides:
        key, text = split_assignment(item, "--set", "KEY=VALUE (e.g. mpc.Np=8)")
        value = parse_value(text, key) if text.strip() else None
        set_path(out, key, value)
    check_size(out, "--set")
    return out


def set_path(data: Any, key: str, value: Any) -> None:
    """Set a dotted key (list items by index) in a nested mapping, creating mappings on the way."""
    parts = key.split(".")
    node = data
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        here = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            if not (part.isascii() and part.isdecimal()) or len(part) > 18 or \
                    int(part) >= len(node):
                raise ConfigError(here, f"a list index in 0..{len(node) - 1}", part)
            idx = int(part)
            if last:
                node[idx] = value
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                if node.get(part) is None:
                    node[part] = {}
                node = node[part]
        else:
            raise ConfigError(here, "a mapping or list to descend into", node)


def get_path(data: Any, key: str) -> tuple[bool, Any]:
    """Read a dotted key (list items by index) of a nested mapping, as :func:`set_path` writes
    it: (True, the value) or (False, None) when the path is not there."""
    node = data
    for part in key.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdecimal() and int(part) < len(node):
            node = node[int(part)]
        else:
            return False, None
    return True, node
