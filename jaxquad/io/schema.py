"""The one validation schema of the TOML configs of `jaxquad tune` and `jaxquad montecarlo`.

A config declares its keys as a `Schema`: section -> key -> `Key` (type, default, `Rule`, help,
and the registry of names a key allows); the top-level keys are section "".  `validate` checks a
parsed document against it and fills the defaults.  Every mistake raises `JaxquadError` with one
line naming the key:

    config key draws.train must be in [1, 65536] (got 0)

Use `Key.check` for a key whose values are not one scalar type (a number or a table); the
config's own cross-key rules (one key bounded by another) stay with its loader.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from typing import Any, Callable

from jaxquad.errors import JaxquadError, shown

__all__ = ["Rule", "Key", "Schema", "ANY", "POSITIVE", "NONNEGATIVE", "key_name", "read_toml",
           "check_number", "check_value", "validate"]


@dataclasses.dataclass(frozen=True)
class Rule:
    """A condition on a value of the right type.

    text: what the value must be, as the message completes "config key K must be ..."
      ("> 0", "in [1, 65536]").
    ok: the predicate.
    """

    text: str
    ok: Callable[[Any], bool]


ANY = Rule("", lambda v: True)
POSITIVE = Rule("> 0", lambda v: v > 0)
NONNEGATIVE = Rule(">= 0", lambda v: v >= 0)


@dataclasses.dataclass(frozen=True)
class Key:
    """One config key.

    type: float (a finite int or float, stored as float), int (not a bool), or any other type
      the value must be an instance of (str, bool, list, dict); a tuple of types with `check`.
    default: the value of a key not given (normalised by `check` when there is one).
    rule: the condition a value of the right type must meet.
    help: one line for the docs.
    choices: the names a string key allows (a registry, e.g. `controllers.CONTROLLERS`); empty:
      any string.
    check: `check(dotted name, value) -> normalised value`, raising `JaxquadError`; replaces
      the type, rule and choices checks.
    """

    type: type | tuple[type, ...]
    default: Any
    rule: Rule
    help: str
    choices: tuple[str, ...] = ()
    check: Callable[[str, Any], Any] | None = None


Schema = dict[str, dict[str, Key]]


def key_name(section: str, key: str) -> str:
    """The dotted name a message uses: "draws.train", or "duration" at the top level."""
    return f"{section}.{key}" if section else key


def read_toml(path) -> dict:
    """Parse a TOML file; a missing, unreadable or malformed file is a one-line error."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise JaxquadError(f"config file not found: {shown(path)}")
    except IsADirectoryError:
        raise JaxquadError(f"config path is a folder, not a file: {shown(path)}")
    except tomllib.TOMLDecodeError as e:
        raise JaxquadError(f"cannot parse {shown(path)}: {e}".splitlines()[0])
    except (OSError, ValueError) as e:  # ValueError: bad UTF-8, or a NUL in the name
        raise JaxquadError(f"cannot read config {shown(path)}: {e}".splitlines()[0])


def check_number(name: str, value: Any) -> float:
    """`value` as a float if it is a finite int or float (not a bool); `name` is the dotted key
    the message names."""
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


def check_value(schema: Schema, section: str, key: str, value: Any) -> Any:
    """`value` checked against key `section.key` of `schema` (its type, rule and choices, or
    its own `check`); returns it normalised (an int given for a float key as float)."""
    spec = schema[section][key]
    name = key_name(section, key)
    if spec.check is not None:
        return spec.check(name, value)
    if spec.type is float:
        value = check_number(name, value)
    elif spec.type is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise JaxquadError(f"config key {name} must be an integer (got {value!r})")
    elif not isinstance(value, spec.type):
        raise JaxquadError(f"config key {name} must be a {spec.type.__name__} (got {value!r})")
    if not spec.rule.ok(value):
        raise JaxquadError(f"config key {name} must be {spec.rule.text} (got {value!r})")
    if spec.choices and value not in spec.choices:
        raise JaxquadError(f"config key {name} must be one of {', '.join(spec.choices)} "
                           f"(got {value!r})")
    return value


def validate(data: Any, schema: Schema) -> dict[str, dict[str, Any]]:
    """A parsed document checked against `schema`: {section: {key: value}} with every key of
    the schema present (a key not given has its default).

    Args:
      data: the document (a dict, as `tomllib` or a caller gives it).
      schema: the config's keys.

    Raises:
      JaxquadError: a document that is not a table, an unknown section or key, a section that
        is not a table, or a value its `Key` refuses; one line naming the key.
    """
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
                sections[key][k] = check_value(schema, key, k, v)
        elif key in schema[""]:
            sections[""][key] = check_value(schema, "", key, value)
        else:
            raise JaxquadError(f"unknown config key {key} (known: "
                               f"{', '.join(list(schema['']) + [s for s in schema if s])})")
    for s, keys in schema.items():
        for k, spec in keys.items():
            if k not in sections[s]:
                default = spec.default
                if spec.check is not None and default is not None:
                    default = spec.check(key_name(s, k), default)
                sections[s][k] = default
    return sections


MIN_DURATION_S = 5e-3         # one control step (200 Hz)
MAX_SIM_DURATION_S = 36000.0  # 10 h: the 200 Hz log alone then needs ~2.5 GB


def positive(name: str, value: float | None) -> None:
    """Refuse (one line naming --`name`) a given value that is not a finite number > 0."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise JaxquadError(f"--{name} must be a positive number (got {value})")


def check_duration(value: float | None, most: float = MAX_SIM_DURATION_S) -> None:
    """Refuse a --duration (s) outside [MIN_DURATION_S, `most`]; None (not given) passes.

    Raises:
      JaxquadError: one line naming --duration.
    """
    positive("duration", value)
    if value is not None and not (MIN_DURATION_S <= value <= most):
        raise JaxquadError(f"--duration must be between {MIN_DURATION_S} s (one control step) "
                           f"and {most:g} s (got {value})")
