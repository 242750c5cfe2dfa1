"""Checks of configuration values, shared by every settings dataclass so that a bad value
gets the same one-line message wherever it is set (``--config`` YAML, Python, a preset).

Each check reads fields of ``section`` (a dataclass) by name and raises :class:`ValueError`
naming the field, what it must be and what it got; callers turn it into their own error type.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable
from typing import Any


def _is_int(value: Any) -> bool:  # numpy's integers too; a bool is no size
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def at_least(section: Any, low: int, *names: str) -> None:
    """Each field is an integer ``>= low`` (``10.5`` or ``"10"`` is not)."""
    for name in names:
        value = getattr(section, name)
        if not _is_int(value) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def positive(section: Any, *names: str) -> None:
    """Each field is a number ``> 0``."""
    for name in names:
        value = getattr(section, name)
        if not _is_number(value) or not value > 0:
            raise ValueError(f"{name} must be a number > 0, got {value!r}")


def number(section: Any, *names: str) -> None:
    """Each field is a number (any sign)."""
    for name in names:
        value = getattr(section, name)
        if not _is_number(value) or value != value:  # NaN is no setting
            raise ValueError(f"{name} must be a number, got {value!r}")


def within(section: Any, name: str, low: float, high: float, interval: str) -> None:
    """The field is a number in ``interval``, written as in its message, e.g. ``"(0, 1]"``."""
    value = getattr(section, name)
    ok = _is_number(value)
    if ok:
        above = value > low if interval[0] == "(" else value >= low
        below = value < high if interval[-1] == ")" else value <= high
        ok = above and below
    if not ok:
        raise ValueError(f"{name} must be a number in {interval}, got {value!r}")


def one_of(section: Any, name: str, valid: Iterable[Any]) -> None:
    """The field is one of ``valid``."""
    valid = tuple(valid)
    value = getattr(section, name)
    if value not in valid:
        raise ValueError(f"{name} must be one of {', '.join(map(str, valid))}, got {value!r}")


def flag(section: Any, *names: str) -> None:
    """Each field is ``True`` or ``False``."""
    for name in names:
        value = getattr(section, name)
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")


def layer_sizes(section: Any, *names: str) -> None:
    """Each field is a non-empty sequence of integers ``>= 1`` (hidden layer sizes)."""
    for name in names:
        value = getattr(section, name)
        if (not isinstance(value, (tuple, list)) or not value
                or not all(_is_int(h) and h >= 1 for h in value)):
            raise ValueError(f"{name} must be a list of integers >= 1, got {value!r}")
