"""``--set field=value`` overrides onto frozen config dataclasses (the CLI restates no default)."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

from crowdlens.errors import CrowdlensError

T = TypeVar("T")


def _coerce(text: str, hint: Any, name: str) -> Any:
    origin = typing.get_origin(hint)
    try:
        if hint is bool:
            if text.lower() in ("true", "1", "yes", "on"):
                return True
            if text.lower() in ("false", "0", "no", "off"):
                return False
            raise ValueError(text)
        if hint is int:
            return int(text)
        if hint is float:
            return float(text)
        if origin is tuple:
            (item,) = {a for a in typing.get_args(hint) if a is not Ellipsis}
            return tuple(_coerce(part, item, name) for part in text.split(",") if part)
        if hint is str or origin is typing.Literal:
            return text
    except ValueError:
        raise CrowdlensError(f"--set {name}={text}: not a valid {getattr(hint, '__name__', hint)}") from None
    raise CrowdlensError(f"--set {name}: this field cannot be set from the command line")


def apply_overrides(cfg: T, assignments: Sequence[str]) -> T:
    """A copy of ``cfg`` with each ``field=value`` applied (values parsed by the field's type).

    Raises:
        CrowdlensError: malformed assignment, unknown field or a value of the wrong type.
    """
    if not assignments:
        return cfg
    hints = typing.get_type_hints(type(cfg))
    changes: dict[str, Any] = {}
    for assignment in assignments:
        name, sep, value = assignment.partition("=")
        name = name.strip()
        if not sep:
            raise CrowdlensError(f"--set {assignment!r}: expected field=value")
        if name not in hints:
            fields = ", ".join(f.name for f in dataclasses.fields(cfg))  # type: ignore[arg-type]
            raise CrowdlensError(f"--set {name}: unknown field of {type(cfg).__name__}; fields: {fields}")
        changes[name] = _coerce(value.strip(), hints[name], name)
    try:
        return dataclasses.replace(cfg, **changes)  # type: ignore[type-var]
    except ValueError as exc:
        raise CrowdlensError(f"--set: {exc}") from None
