"""The command line of the recipes in ``examples/``: a recipe's ``Config`` dataclass is its set of
flags, ``--paper`` picks the paper-scale values first, and every bad value is refused by
``parser.error`` naming the flag, its value and what was expected. A flag's ``--help`` line is
the comment its field carries in the dataclass's source, then its default (and ``--paper`` value).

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
import ast
import dataclasses
import hashlib
import inspect
import io
import json
import textwrap
import tokenize
from collections.abc import Mapping
from typing import Any, TypeVar

from c3f._checks import FIELD_KINDS
from c3f.grid import BACKENDS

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
    comments = field_comments(config_cls)
    for field in dataclasses.fields(config_cls):
        text = comments.get(field.name, "")
        if field.default is True:  # the flag is --no-name: it turns off what the comment describes
            text = f"turns off: {text}" if text else "turns it off"
        text += f"{' ' if text else ''}(default: {field.default!r}"
        if field.name in paper and paper[field.name] != field.default:
            text += f"; --paper: {paper[field.name]!r}"
        help_text = (text + ")").replace("%", "%%")  # argparse formats help with %
        if isinstance(field.default, bool) and field.default:
            parser.add_argument(
                f"--no-{field.name.replace('_', '-')}",
                dest=field.name,
                action="store_false",
                default=argparse.SUPPRESS,
                help=help_text,
            )
        elif isinstance(field.default, bool):
            parser.add_argument(
                flag(field.name), action="store_true", default=argparse.SUPPRESS, help=help_text
            )
        else:
            parser.add_argument(
                flag(field.name), type=type(field.default), default=argparse.SUPPRESS, help=help_text
            )
    given = vars(parser.parse_args(argv))  # only the flags on the command line
    base = config_cls(**paper) if given.get("paper") else config_cls()
    return parser, dataclasses.replace(base, **given)


def field_comments(config_cls: type) -> dict[str, str]:
    """The comment of each field of ``config_cls`` in its source, by field name: the comments on
    the lines of the field's statement, or, if there are none, the block of comment lines right
    above it. Empty when the source cannot be read (a class made in a REPL or a doctest).

    A recipe documents its settings once, beside their defaults, as a reader of the file expects;
    this makes the same words its ``--help``.
    """
    try:
        source = textwrap.dedent(inspect.getsource(config_cls))
    except (OSError, TypeError):
        return {}
    comments: dict[int, str] = {}  # line -> comment text, without the "#"
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string.lstrip("#:").strip()
    lines = source.splitlines()
    found: dict[str, str] = {}
    (class_def,) = ast.parse(source).body
    for node in class_def.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        own = [comments[i] for i in range(node.lineno, node.end_lineno + 1) if i in comments]
        if not own:  # the comment lines directly above (a line holding only a comment)
            i = node.lineno - 1
            while i in comments and lines[i - 1].lstrip().startswith("#"):
                own.insert(0, comments[i])
                i -= 1
        if own:
            found[node.target.id] = " ".join(own)
    return found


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


def require_grid_flags(parser: argparse.ArgumentParser, cfg: Any) -> None:
    """``parser.error`` for bad ``--jobs``, ``--backend`` and ``--address`` flags (the fields
    ``jobs``, ``backend`` and ``address`` of :func:`c3f.grid.run_grid`)."""
    require(parser, cfg, "positive_int", "jobs")
    if cfg.backend not in BACKENDS:
        parser.error(f"--backend {cfg.backend!r}; expected one of {list(BACKENDS)}")
    if cfg.address and cfg.backend != "ray":
        parser.error(f"--address {cfg.address!r} is for --backend ray; expected --backend ray with it")


#: Settings the recipes gained after runs had been made, with the value those runs had: they
#: enter a run folder's name (:func:`settings_digest`) only when set to another value.
LATER_SETTINGS: dict[str, Any] = {
    "meta_updates": 1,
    "meta_targets": "self",
    "compile_max_plus": False,
    "compile_core": False,
    "rode_role_update_steps": 50_000,
    "rode_role_space_rule": "smac",
}


def settings_digest(settings: Mapping[str, Any]) -> str:
    """A run folder's name: 10 hex digits of the SHA-1 of ``settings`` as sorted JSON, without the
    :data:`LATER_SETTINGS` that hold their earlier value (so the runs made before a setting existed
    keep their folder, and the others get their own).

    Examples:
        >>> settings_digest({"episodes": 200}) == settings_digest({"episodes": 200, "meta_updates": 1})
        True
        >>> settings_digest({"episodes": 200}) == settings_digest({"episodes": 200, "meta_updates": 50})
        False
    """
    kept = {k: v for k, v in settings.items() if k not in LATER_SETTINGS or v != LATER_SETTINGS[k]}
    return hashlib.sha1(json.dumps(kept, sort_keys=True).encode()).hexdigest()[:10]
