"""The validated TOML configs of `jaxquad tune` and `jaxquad montecarlo`: reading, the walk over
sections and keys, and the typed checks, shared by both loaders.

A schema maps section -> key -> (type, default, (rule text, predicate), help); the top-level keys
are section "".  Every mistake raises `JaxquadError` with one line naming the key.
"""

from __future__ import annotations

import math
import tomllib
from typing import Any, Callable

from .errors import JaxquadError

Schema = dict[str, dict[str, tuple]]


def key_name(section: str, key: str) -> str:
    """The dotted name a message uses: "draws.train", or "duration" at the top level."""
    return f"{section}.{key}" if section else key


def read_toml(path) -> dict:
    """Parse a TOML file; a missing, unreadable or malformed file is a one-line error."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise JaxquadError(f"config file not found: {path}")
    except IsADirectoryError:
        raise JaxquadError(f"config path is a folder, not a file: {path}")
    except tomllib.TOMLDecodeError as e:
        raise JaxquadError(f"cannot parse {path}: {e}".splitlines()[0])
    except (OSError, ValueError) as e:  # ValueError: bad UTF-8, or a NUL in the name
        raise JaxquadError(f"cannot read config {path}: {e}".splitlines()[0])


def check_number(name: str, value: Any) -> float:
    """A finite int or float (not a bool), as float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise JaxquadError(f"config key {name} must be a number (got {value!r})")
    try:
        value = float(value)
    except OverflowError:  # TOML integers have no size limit
        raise JaxquadError(f"config key {name} must be finite (got an integer too large for a "
                           f"float)") from None
    if not math.isfinite(value):
        raise JaxquadError(f"config key {name} must be finite (got {value})")
    return value


def check_typed(schema: Schema, choices: dict, section: str, key: str, value: Any) -> Any:
    """The schema's type, its rule, and the allowed choices of one key."""
    typ, _, (rule, ok), _ = schema[section][key]
    name = key_name(section, key)
    if typ is float:
        value = check_number(name, value)
    elif typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise JaxquadError(f"config key {name} must be an integer (got {value!r})")
    elif not isinstance(value, typ):
        raise JaxquadError(f"config key {name} must be a {typ.__name__} (got {value!r})")
    if not ok(value):
        raise JaxquadError(f"config key {name} must be {rule.strip()} (got {value!r})")
    allowed = choices.get((section, key))
    if allowed and value not in allowed:
        raise JaxquadError(f"config key {name} must be one of {', '.join(allowed)} "
                           f"(got {value!r})")
    return value


def split_sections(data: Any, schema: Schema,
                   check: Callable[[str, str, Any], Any]) -> dict[str, dict[str, Any]]:
    """{section: {key: checked value}} of the keys `data` gives (no defaults yet); unknown
    sections and keys, and a section that is not a table, are errors."""
    if not isinstance(data, dict):
        raise JaxquadError("the config must be a TOML table")
    sections: dict[str, dict[str, Any]] = {s: {} for s in schema}
    for key, value in data.items():
        if key in schema and key:
            if not isinstance(value, dict):
                raise JaxquadError(f"config key {key} must be a table [{key}]")
            for k, v in value.items():
                if k not in schema[key]:
                    raise JaxquadError(f"unknown config key {key}.{k} (known: "
                                       f"{', '.join(schema[key])})")
                sections[key][k] = check(key, k, v)
        elif key in schema[""]:
            sections[""][key] = check("", key, value)
        else:
            raise JaxquadError(f"unknown config key {key} (known: "
                               f"{', '.join(list(schema['']) + [s for s in schema if s])})")
    return sections


def fill_defaults(sections: dict[str, dict[str, Any]], schema: Schema) -> dict:
    """The schema's default for every key not given."""
    for s, keys in schema.items():
        for k, (_, default, _, _) in keys.items():
            sections[s].setdefault(k, default)
    return sections
