"""Shared by the generated-input tests: how many examples a property gets, and the one rule every
corrupted case must follow."""

from __future__ import annotations

import re
from collections.abc import Callable

import pytest

#: Examples per property in the default run (the slow variants take 20x as many).
EXAMPLES = 200


def expect_error_naming(argument: str, call: Callable[[], object]) -> None:
    """``call()`` must raise ``ValueError`` or ``TypeError`` whose message names ``argument`` (as a
    word: ``actions`` does not count for ``action_mask``)."""
    with pytest.raises((ValueError, TypeError)) as info:
        call()
    message = str(info.value)
    assert re.search(rf"(?<![\w.]){re.escape(argument)}(?!\w)", message), (
        f"the error does not name {argument!r}: {type(info.value).__name__}: {message}"
    )
