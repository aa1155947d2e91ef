"""Typed settings: frozen dataclasses whose fields carry their default, allowed range
and documentation.  TOML is read once into them (:func:`from_dict`); after that no
code touches a dict.  The same fields generate ``docs/config.md``
(``arfbl_jax.experiments._docs``).
"""

import dataclasses
import math
import tomllib
import types
import typing
from typing import ClassVar, Literal


class ConfigError(ValueError):
    """A setting is missing, unknown, of the wrong type or out of range."""


def setting(default, doc: str, *, check=None, allowed: str = "", infinite: bool = False):
    """A field of a settings section: its default, what it means, and the predicate
    ``check`` its value must pass (described by ``allowed``)."""
    return dataclasses.field(
        default=default, metadata={"doc": doc, "check": check, "allowed": allowed, "infinite": infinite}
    )


POSITIVE = {"check": lambda v: v > 0, "allowed": "> 0"}
NONNEGATIVE = {"check": lambda v: v >= 0, "allowed": ">= 0"}
# A key for jax.random.key, with room for the offsets added to it (seed + 1, ...).
SEED = {"check": lambda v: 0 <= v < 2**62, "allowed": "in [0, 2^62)"}


def at_least(n):
    return {"check": lambda v: v >= n, "allowed": f">= {n}"}


def half_open(lo, hi):
    return {"check": lambda v: lo <= v < hi, "allowed": f"in [{lo}, {hi})"}


class Section:
    """Base of a frozen settings section: converts and range-checks every field at
    construction, naming the key (``section.key``) in the error."""

    name: ClassVar[str]

    def __post_init__(self):
        for f in dataclasses.fields(self):
            key = f"{self.name}.{f.name}"
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(f.type):
                if not isinstance(value, f.type):
                    raise ConfigError(f"{key}: expected {f.type.__name__}, got {type(value).__name__}")
                continue
            value = convert(key, value, f.type)
            object.__setattr__(self, f.name, value)
            if value is None or "check" not in f.metadata:
                continue
            for v in _leaves(value):
                if isinstance(v, float) and not math.isfinite(v) and not (f.metadata["infinite"] and v == math.inf):
                    raise ConfigError(f"{key}: must be finite, got {_shown(value)}")
            check = f.metadata["check"]
            if check is not None and not all(check(v) for v in _leaves(value)):
                raise ConfigError(f"{key}: must be {f.metadata['allowed']}, got {_shown(value)}")


def _leaves(value):
    if isinstance(value, tuple):
        for v in value:
            yield from _leaves(v)
    else:
        yield value


def convert(key: str, value, tp):
    """``value`` (as TOML or Python gives it) as type ``tp``; ``ConfigError`` if it is not one."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is not type(None):
                try:
                    return convert(key, value, a)
                except ConfigError:
                    pass
        raise ConfigError(f"{key}: expected {describe(tp)}, got {_shown(value)}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: must be one of {', '.join(map(str, args))}, got {_shown(value)}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected {describe(tp)}, got {_shown(value)}")
        if args[0] is float and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            try:  # a grid axis of a million values: one pass, not a call per value
                return tuple(map(float, value))
            except OverflowError:
                pass  # the value's own conversion names it
        return tuple(convert(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
    if tp is float and isinstance(value, int | float) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:
            raise ConfigError(f"{key}: {_shown(value)} is beyond a float") from None
    if tp in (int, str, bool) and isinstance(value, tp) and (tp is bool or not isinstance(value, bool)):
        return value
    raise ConfigError(f"{key}: expected {describe(tp)}, got {_shown(value)}")


def _shown(value) -> str:
    """``repr(value)``, cut short: a message stays one readable line."""
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:12]}... ({len(text)} characters)"


def describe(tp) -> str:
    """A type as the documentation names it."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(describe(a) for a in args if a is not type(None))
    if origin is Literal:
        return " \\| ".join(f'"{a}"' for a in args)
    if origin is tuple:
        return f"list of ({describe(args[0])})"
    return {float: "number", int: "integer", str: "string", bool: "true/false"}[tp]


def from_dict(cls, raw, where: str = ""):
    """An instance of the settings class ``cls`` from a (TOML) table: unknown keys
    refused, nested sections read recursively, every value converted and checked."""
    label = where or cls.__name__
    if not isinstance(raw, dict):
        raise ConfigError(f"[{label}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in fields:
            kind = "section" if all(dataclasses.is_dataclass(f.type) for f in fields.values()) else "key"
            raise ConfigError(f"unknown {kind} {_join(where, key)}; allowed: {', '.join(fields)}")
    values = {}
    # In the order of the fields: a run's [run] (its plugins) is read before the rest.
    for key in (k for k in fields if k in raw):
        tp, value = fields[key].type, raw[key]
        if hasattr(tp, "from_table"):  # a section whose keys come from a registry
            values[key] = tp.from_table(value, _join(where, key))
        elif dataclasses.is_dataclass(tp):
            values[key] = from_dict(tp, value, _join(where, key))
        else:
            values[key] = value
    return cls(**values)


def _join(where, key):
    return f"{where}.{key}" if where else key


def read_toml(path) -> dict:
    """A TOML file as a dict; a missing file or bad TOML raises ``ConfigError`` naming it."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path} is a folder, not a TOML file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason}); TOML must be UTF-8") from None


def to_toml(obj, where: str = "") -> str:
    """Settings as TOML text that :func:`from_dict` reads back to an equal object
    (``None`` values are left out)."""
    lines, tables = [], []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if hasattr(value, "to_table"):
            table = value.to_table()
            tables.append(
                "\n".join([f"[{_join(where, f.name)}]", *(f"{k} = {_toml_value(v)}" for k, v in table.items()), ""])
            )
        elif dataclasses.is_dataclass(value):
            tables.append(to_toml(value, _join(where, f.name)))
        elif value is not None:
            lines.append(f"{f.name} = {_toml_value(value)}")
    head = [f"[{where}]", *lines, ""] if lines or not tables else []
    return "\n".join(head) + "".join(tables)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


def section_markdown(cls, where: str) -> list[str]:
    """The documentation table of one settings section, from its fields."""
    if hasattr(cls, "markdown"):
        return cls.markdown(where)
    lines = [f"### `[{where}]`", "", "| key | type | default | allowed | meaning |", "|---|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        default = "(none)" if f.default is None else _toml_value(f.default)
        allowed = f.metadata.get("allowed", "")
        doc = f.metadata["doc"].replace("|", "\\|")
        lines.append(f"| `{f.name}` | {describe(f.type)} | `{default}` | {allowed} | {doc} |")
    return [*lines, ""]
