"""Argument checks shared by the library: each error names the argument, its value
and what was expected."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from typing import Any

import torch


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


#: The value kinds :func:`check_fields` knows: a predicate and how the error message names it.
FIELD_KINDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "positive_int": (lambda v: is_int(v) and v >= 1, "an int >= 1"),
    "positive_real": (lambda v: is_real(v) and v > 0, "a finite float > 0"),
    "nonnegative_real": (lambda v: is_real(v) and v >= 0, "a finite float >= 0"),
    "unit_interval": (lambda v: is_real(v) and 0 <= v <= 1, "a float in [0, 1]"),
    "real": (is_real, "a finite float"),
    "bool": (lambda v: isinstance(v, bool), "a bool"),
}


def check_fields(config: Any, kind: str, *names: str) -> None:
    """Checks the attributes ``names`` of ``config`` (a config dataclass) against one of
    :data:`FIELD_KINDS`, with :func:`check`'s message for the first that fails."""
    ok, expected = FIELD_KINDS[kind]
    for name in names:
        value = getattr(config, name)
        check(name, value, ok(value), expected)


def values_checkable() -> bool:
    """Whether checks on tensor *values* may run here: not inside a ``torch.func`` transform
    (``vmap``), where data-dependent control flow is impossible. A caller that vmaps c3f's
    modules (:class:`c3f.meta.PopulationTrainer`) checks the stacked inputs once, outside."""
    return torch._C._functorch.peek_interpreter_stack() is None
