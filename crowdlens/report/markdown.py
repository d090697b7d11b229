"""Markdown and number formatting of the report (pure functions of values)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

DASH = "—"

NOT_RUN = "— (not run)"


def num(value: float | None, digits: int) -> str:
    return DASH if value is None else f"{value:.{digits}f}"


def signed(value: float | None, digits: int) -> str:
    return DASH if value is None else f"{value:+.{digits}f}"


def with_interval(value: float | None, interval: tuple[float, float] | None, digits: int, std: float | None = None) -> str:
    """``0.700 [0.658, 0.739]``: a value with its 95 % interval (just the value when it has none);
    with ``std`` (the spread over training seeds) ``0.700 ± 0.030 [0.658, 0.739]``."""
    text = num(value, digits)
    if value is not None and std is not None:
        text += f" ± {std:.{digits}f}"
    if value is not None and interval is not None:
        text += f" [{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"
    return text


def versus_interval(published: float, interval: tuple[float, float] | None) -> str | None:
    """Whether a published value lies ``within`` or ``outside`` our 95 % interval; None without one."""
    if interval is None:
        return None
    return "within" if interval[0] <= published <= interval[1] else "outside"


def pct(value: float | None, digits: int = 1) -> str:
    return DASH if value is None else f"{100 * value:.{digits}f} %"


def md_table(headers: Sequence[str], rows: Sequence[Sequence[str]], *, numeric: Sequence[bool] | None = None) -> str:
    """A GitHub-flavoured Markdown table; ``numeric`` columns are right-aligned."""
    numeric = numeric if numeric is not None else [False] * len(headers)
    lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join("---:" if n else "---" for n in numeric) + " |"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def bullets(lines: Sequence[str]) -> str:
    return "\n".join(f"- {line}" for line in lines)


def seconds(value: float) -> str:
    whole = int(round(value))
    return f"{value:.1f} s ({whole // 3600}:{whole // 60 % 60:02d}:{whole % 60:02d})"


def json_block(value: Any) -> str:
    return "```json\n" + json.dumps(value, indent=2, sort_keys=True, default=str) + "\n```"


def scalar(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)
