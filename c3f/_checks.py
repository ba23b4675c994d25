"""Argument checks shared by the library: each error names the argument, its value
and what was expected."""

from __future__ import annotations

import math
import numbers
from typing import Any


def check(name: str, value: Any, ok: bool, expected: str) -> None:
    """Raises ``ValueError("<name>=<value!r>; expected <expected>")`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{name}={value!r}; expected {expected}")


def is_int(value: Any) -> bool:
    """An integer that is not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value: Any) -> bool:
    """A finite real number that is not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def positive_int(name: str, value: Any) -> int:
    """``value`` as an int, if it is an int >= 1."""
    check(name, value, is_int(value) and value >= 1, "an int >= 1")
    return int(value)
