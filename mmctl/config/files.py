"""Reading configuration text safely: a regular file within a size cap, YAML through a safe
loader that refuses duplicate keys, merge keys and over-long integers, and a cap on the number
and nesting of values (YAML aliases). Nothing is executed; nothing here knows the schema."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from mmctl._io import UnsafeFileError, read_bytes, to_plain
from mmctl.errors import ConfigError

MAX_FILE_BYTES = 10 * 1024 * 1024  # a config or sweep file larger than this is refused
MAX_INT_DIGITS = 4300  # Python's limit for int <-> str conversions (sys.get_int_max_str_digits)


def read_text_file(path: str | Path, key: str = "<file>", what: str = "YAML file") -> str:
    """The text of a regular file of at most :data:`MAX_FILE_BYTES`, checked before it is read:
    a directory, a device (``/dev/zero``), a FIFO (which would block) or a larger file is a
    ConfigError on ``key``. The file is opened non-blocking and checked again on the open
    descriptor, so that a file swapped for a FIFO meanwhile cannot hang the reader."""
    path = Path(path)
    limit = f"a regular {what} of at most {MAX_FILE_BYTES // (1024 * 1024)} MB"
    try:
        data = read_bytes(path, MAX_FILE_BYTES)
    except UnsafeFileError as exc:
        if exc.problem == "missing":
            raise ConfigError(key, f"an existing {what}", str(path)) from None
        expected = f"a readable {what}" if exc.problem == "unreadable" else limit
        raise ConfigError(key, expected, str(exc)) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(key, f"a UTF-8 {what}", f"{path} ({exc})") from None


def read_yaml(path: str | Path, key: str = "<file>", mapping: bool = True, *,
              loader: type | None = None) -> Any:
    """Read a YAML file (a mapping unless ``mapping`` is False); any problem is a ConfigError
    on ``key`` (see :func:`read_text_file` for what a readable file is). ``loader``: as in
    :func:`parse_yaml`."""
    text = read_text_file(path, key)
    return parse_yaml(text, str(path), key, mapping, loader=loader)


def parse_value(text: str, key: str) -> Any:
    """One YAML value (of --set or -p), with the loader's safety and the size limits."""
    try:
        value = yaml.load(text, Loader=UniqueKeyLoader)
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None)
        raise ConfigError(key, f"a YAML value ({problem})" if problem else "a YAML value",
                          text[:40]) from None
    except RecursionError:
        raise ConfigError(key, "a YAML value", text[:40]) from None
    check_size(value, key)
    return value


def parse_yaml(text: str, origin: str = "<string>", key: str = "<file>",
               mapping: bool = True, *, loader: type | None = None) -> Any:
    """A YAML document, read by ``loader`` (default: the config files' safe loader that
    refuses duplicate keys; a subclass of it for a variant), size-checked; any problem is a
    ConfigError on ``key`` naming ``origin``."""
    try:
        data = yaml.load(text, Loader=loader or UniqueKeyLoader)
    except yaml.YAMLError as exc:
        where = ""
        mark = getattr(exc, "problem_mark", None)
        if mark is not None:
            where = f" at line {mark.line + 1}, column {mark.column + 1}"
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise ConfigError(key, f"valid YAML ({problem}{where})", origin) from None
    except RecursionError:
        raise ConfigError(key, "YAML nested less deeply", origin) from None
    if mapping and not isinstance(data, dict):
        raise ConfigError(key, "a YAML mapping of keys (name, plant, mpc, ...)",
                          type(data).__name__)
    check_size(data, key)
    return data


MAX_VALUES = 1_000_000
MAX_NESTING = 64


def check_size(data: Any, key: str) -> None:
    """Refuse documents with too many values or too deep a nesting (YAML aliases can make a
    tiny file expand into billions of values); stops counting as soon as a limit is hit."""
    count = 0
    stack = [(data, 0)]
    while stack:
        node, depth = stack.pop()
        count += 1
        if count > MAX_VALUES:
            raise ConfigError(key, f"at most {MAX_VALUES:,} values (check YAML aliases)", None)
        if depth > MAX_NESTING:
            raise ConfigError(key, f"nesting at most {MAX_NESTING} levels deep", None)
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)


class UniqueKeyLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """Safe loader (libyaml's when available) that rejects a key given twice in one mapping."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # <<: *alias
            raise yaml.constructor.ConstructorError(
                None, None, "the YAML merge key << is not supported (write the keys out)",
                key_node.start_mark
            )
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, "a mapping key is not hashable", key_node.start_mark
            ) from None
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping
)


def _construct_int(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> int:
    """YAML's int, but an integer beyond Python's int-string limit (more than
    :data:`MAX_INT_DIGITS` digits) is a YAML error naming the limit, not a ValueError."""
    try:
        return yaml.constructor.SafeConstructor.construct_yaml_int(loader, node)
    except ValueError:
        raise yaml.constructor.ConstructorError(
            None, None, f"integers of at most {MAX_INT_DIGITS} digits (Python's limit)",
            node.start_mark
        ) from None


UniqueKeyLoader.add_constructor("tag:yaml.org,2002:int", _construct_int)


def to_yaml(data: dict) -> str:
    """Render a resolved mapping as YAML (plain types only)."""
    return yaml.safe_dump(to_plain(data), sort_keys=False, default_flow_style=None, width=100)

