"""The command line of the recipes in ``examples/``: a recipe's ``Config`` dataclass is its set of
flags, ``--paper`` picks the paper-scale values first, and every bad value is refused by
``parser.error`` naming the flag, its value and what was expected.

Examples:
    >>> import dataclasses
    >>> @dataclasses.dataclass(frozen=True)
    ... class Config:
    ...     episodes: int = 30
    ...     episodes_per_poll: int = 10
    ...     anchor: bool = True
    ...     paper: bool = False
    >>> parser, cfg = parse_recipe_config(Config, {"episodes": 200}, ["--paper", "--no-anchor"])
    >>> cfg
    Config(episodes=200, episodes_per_poll=10, anchor=False, paper=True)
    >>> require_multiples(parser, cfg, "episodes_per_poll", "episodes")
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any, TypeVar

from c3f._checks import FIELD_KINDS

C = TypeVar("C")


def flag(name: str) -> str:
    """The command-line flag of the config field ``name``."""
    return f"--{name.replace('_', '-')}"


def parse_recipe_config(
    config_cls: type[C], paper: dict[str, Any], argv: list[str] | None = None, description: str | None = None
) -> tuple[argparse.ArgumentParser, C]:
    """Parses ``argv`` into a ``config_cls`` (a dataclass with a ``paper: bool`` field).

    Every field is a flag of its default's type; a bool defaulting to False is ``--name``, one
    defaulting to True is ``--no-name``. ``--paper`` starts from ``config_cls(**paper)`` instead of
    the defaults, and the flags given on the command line override either. Returns the parser too,
    for the recipe's own checks (:func:`require`, :func:`require_multiples`)."""
    parser = argparse.ArgumentParser(description=description)
    for field in dataclasses.fields(config_cls):
        if isinstance(field.default, bool) and field.default:
            parser.add_argument(
                f"--no-{field.name.replace('_', '-')}",
                dest=field.name,
                action="store_false",
                default=argparse.SUPPRESS,
            )
        elif isinstance(field.default, bool):
            parser.add_argument(flag(field.name), action="store_true", default=argparse.SUPPRESS)
        else:
            parser.add_argument(flag(field.name), type=type(field.default), default=argparse.SUPPRESS)
    given = vars(parser.parse_args(argv))  # only the flags on the command line
    base = config_cls(**paper) if given.get("paper") else config_cls()
    return parser, dataclasses.replace(base, **given)


def require(parser: argparse.ArgumentParser, cfg: Any, kind: str, *names: str) -> None:
    """``parser.error`` for the first field of ``names`` whose value is not of ``kind`` (one of
    :data:`c3f._checks.FIELD_KINDS`: ``"positive_int"``, ``"nonnegative_real"``, ...)."""
    ok, expected = FIELD_KINDS[kind]
    for name in names:
        if not ok(getattr(cfg, name)):
            parser.error(f"{flag(name)} {getattr(cfg, name)}; expected {expected}")


def require_multiples(parser: argparse.ArgumentParser, cfg: Any, of: str, *names: str) -> None:
    """``parser.error`` for the first field of ``names`` that is not a multiple of the field ``of``
    (episode counts that whole polls of ``of`` episodes must reach exactly)."""
    for name in names:
        if getattr(cfg, name) % getattr(cfg, of):
            parser.error(
                f"{flag(name)} {getattr(cfg, name)}; expected a multiple of {flag(of)} {getattr(cfg, of)}"
            )
