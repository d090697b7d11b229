"""Serialization and overrides shared by every config dataclass.

Configs are frozen dataclasses; every artifact embeds the resolved config as sorted-key JSON
(``to_json``) and its ``config_hash``. ``override`` is the one way to change defaults: the
CLI's flags and ``--set field=value`` both go through it, and None never overrides.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from crowdlens.errors import CrowdlensError

CONFIG_SCHEMA_VERSION = 1

T = TypeVar("T")

MAX_SEED = 2**63 - 1
"""The largest episode or training seed: seeds are stored as Int64 (episode_seed columns)."""


def check_seeds(first: int, count: int, name: str = "seed") -> None:
    """Refuse seeds ``first`` … ``first + count − 1`` outside 0 … :data:`MAX_SEED`.

    Raises:
        ValueError: a negative seed, or one past :data:`MAX_SEED`.
    """
    if first < 0:
        raise ValueError(f"{name} must be non-negative")
    if first + max(count, 1) - 1 > MAX_SEED:
        raise ValueError(f"{name} {first} with {count} episode(s) or member(s) passes the largest seed 2^63 − 1")


def to_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass (or a mapping of them) as a plain nested dict."""
    if isinstance(cfg, Mapping):
        return {str(key): to_dict(value) if dataclasses.is_dataclass(value) else value for key, value in cfg.items()}
    return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
    """Canonical sorted-key JSON of a config."""
    return json.dumps(to_dict(cfg), sort_keys=True, separators=(",", ":"))


def config_hash(cfg: Any) -> str:
    """sha256 of the canonical JSON, 12 hex characters."""
    return hashlib.sha256(to_json(cfg).encode()).hexdigest()[:12]


def _is_tuple(hint: Any) -> bool:
    return typing.get_origin(hint) is tuple or (isinstance(hint, types.GenericAlias) and hint.__origin__ is tuple)


def from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    """Rebuild a config dataclass from ``to_dict`` output; unknown or missing keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    missing = names - set(data)
    if missing:
        raise ValueError(f"{cls.__name__}: missing keys {sorted(missing)}")
    values: dict[str, Any] = {}
    for name in names:
        value = data[name]
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and isinstance(value, Mapping):
            value = from_dict(hint, value)  # type: ignore[arg-type]
        elif _is_tuple(hint):
            value = tuple(value)
        values[name] = value
    return cls(**values)


def override(cfg: T, changes: Mapping[str, Any]) -> T:
    """A copy of ``cfg`` with ``changes`` applied; None values are skipped.

    Keys are field names; a dotted key (``sim.n_humans``) reaches into a nested config.

    Raises:
        CrowdlensError: an unknown field, or a value the config's own checks refuse.
    """
    own: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    names = {f.name for f in dataclasses.fields(cfg)}  # type: ignore[arg-type]
    for key, value in changes.items():
        if value is None:
            continue
        head, _, rest = key.partition(".")
        if head not in names:
            raise CrowdlensError(f"{type(cfg).__name__} has no field {head!r}; fields: {', '.join(sorted(names))}")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            own[head] = value
    for head, sub in nested.items():
        own[head] = override(own.get(head, getattr(cfg, head)), sub)
    if not own:
        return cfg
    try:
        return dataclasses.replace(cfg, **own)  # type: ignore[type-var]
    except (TypeError, ValueError) as exc:
        raise CrowdlensError(f"{type(cfg).__name__}: {exc}") from None


def field_type(cls: type[Any], dotted: str) -> Any:
    """The type hint of a (dotted) field of a config class.

    Raises:
        CrowdlensError: no such field.
    """
    head, _, rest = dotted.partition(".")
    hints = typing.get_type_hints(cls)
    if head not in hints:
        names = ", ".join(f.name for f in dataclasses.fields(cls))
        raise CrowdlensError(f"{cls.__name__} has no field {head!r}; fields: {names}")
    hint = hints[head]
    if rest:
        if not dataclasses.is_dataclass(hint):
            raise CrowdlensError(f"{cls.__name__}.{head} is not a nested config")
        return field_type(hint, rest)  # type: ignore[arg-type]
    return hint


def parse_value(text: str, hint: Any, name: str) -> Any:
    """``text`` read as a value of the type ``hint`` (bool, int, float, str, Literal, tuple of these).

    Raises:
        CrowdlensError: the text is not a valid value of that type (floats must be finite).
    """
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            lowered = text.lower()
            if lowered in ("true", "1", "yes", "on"):
                return True
            if lowered in ("false", "0", "no", "off"):
                return False
            raise ValueError(text)
        if hint is int:
            return int(text)
        if hint is float:
            value = float(text)
            if not math.isfinite(value):
                raise ValueError(text)
            return value
        if _is_tuple(hint):
            (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
            return tuple(parse_value(part, item, name) for part in text.split(",") if part)
        if origin is typing.Literal:
            allowed = typing.get_args(hint)
            if text not in allowed:
                raise CrowdlensError(f"{name}={text}: choose one of {', '.join(map(str, allowed))}")
            return text
        if hint is str:
            return text
    except ValueError:
        raise CrowdlensError(f"{name}={text}: not a valid {getattr(hint, '__name__', hint)}") from None
    raise CrowdlensError(f"{name}: this field cannot be set from the command line")


def parse_assignments(cls: type[Any], assignments: Sequence[str]) -> dict[str, Any]:
    """``field=value`` strings (``--set``) as typed values for ``override``.

    Raises:
        CrowdlensError: a malformed assignment, an unknown field or a value of the wrong type.
    """
    changes: dict[str, Any] = {}
    for assignment in assignments:
        name, sep, text = assignment.partition("=")
        name = name.strip()
        if not sep or not name:
            raise CrowdlensError(f"--set {assignment!r}: expected field=value")
        changes[name] = parse_value(text.strip(), field_type(cls, name), name)
    return changes


def default(cls: type[Any], dotted: str) -> Any:
    """The default of a (dotted) field, read from the class (for help texts that show it)."""
    head, _, rest = dotted.partition(".")
    for f in dataclasses.fields(cls):
        if f.name == head:
            if f.default is not dataclasses.MISSING:
                value = f.default
            elif f.default_factory is not dataclasses.MISSING:
                value = f.default_factory()
            else:
                raise KeyError(f"{dotted}: {cls.__name__}.{head} has no default")
            for part in rest.split(".") if rest else ():
                value = getattr(value, part)
            return value
    raise KeyError(dotted)
