"""The recipes' command line (`c3f.recipes`): flags from the Config dataclass, the paper preset
under the given flags, and refusals that name the flag, its value and what was expected."""

import dataclasses
import hashlib

import pytest
from recipe_modules import load_recipe

from c3f.recipes import field_comments, parse_recipe_config, require, require_multiples, settings_digest


@dataclasses.dataclass(frozen=True)
class Config:
    episodes: int = 30
    episodes_per_poll: int = 10
    alpha: float = 0.1
    name: str = "a"
    anchor: bool = True
    wandb: bool = False
    paper: bool = False


PAPER = dict(episodes=200, alpha=0.5)


def test_defaults_paper_preset_and_flags_over_it():
    assert parse_recipe_config(Config, PAPER, [])[1] == Config()
    assert parse_recipe_config(Config, PAPER, ["--paper"])[1] == Config(episodes=200, alpha=0.5, paper=True)
    # a flag given with --paper overrides the preset, wherever it stands
    cfg = parse_recipe_config(Config, PAPER, ["--episodes", "40", "--paper", "--name", "b"])[1]
    assert cfg == Config(episodes=40, alpha=0.5, name="b", paper=True)
    cfg = parse_recipe_config(Config, PAPER, ["--no-anchor", "--wandb"])[1]
    assert (cfg.anchor, cfg.wandb) == (False, True)


def test_a_flag_of_the_wrong_type_is_refused(capsys):
    with pytest.raises(SystemExit):
        parse_recipe_config(Config, PAPER, ["--episodes", "x"])
    assert "--episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a True bool has only its --no- flag
        parse_recipe_config(Config, PAPER, ["--anchor"])


@pytest.mark.parametrize(
    "argv, kind, names, message",
    [
        (
            ["--episodes", "0"],
            "positive_int",
            ("episodes_per_poll", "episodes"),
            "--episodes 0; expected an int >= 1",
        ),
        (["--alpha", "-0.5"], "nonnegative_real", ("alpha",), "--alpha -0.5; expected a finite float >= 0"),
        (["--alpha", "nan"], "nonnegative_real", ("alpha",), "--alpha nan; expected a finite float >= 0"),
        (["--alpha", "1.5"], "unit_interval", ("alpha",), "--alpha 1.5; expected a float in [0, 1]"),
    ],
)
def test_require_names_the_flag_its_value_and_what_was_expected(argv, kind, names, message, capsys):
    parser, cfg = parse_recipe_config(Config, PAPER, argv)
    with pytest.raises(SystemExit):
        require(parser, cfg, kind, *names)
    assert message in capsys.readouterr().err


def test_require_passes_good_values():
    parser, cfg = parse_recipe_config(Config, PAPER, ["--episodes", "1", "--alpha", "0"])
    require(parser, cfg, "positive_int", "episodes", "episodes_per_poll")
    require(parser, cfg, "nonnegative_real", "alpha")
    require(parser, cfg, "unit_interval", "alpha")


def test_require_multiples(capsys):
    parser, cfg = parse_recipe_config(Config, PAPER, ["--episodes", "40"])
    require_multiples(parser, cfg, "episodes_per_poll", "episodes")
    parser, cfg = parse_recipe_config(Config, PAPER, ["--episodes", "45"])
    with pytest.raises(SystemExit):
        require_multiples(parser, cfg, "episodes_per_poll", "episodes")
    assert "--episodes 45; expected a multiple of --episodes-per-poll 10" in capsys.readouterr().err


@dataclasses.dataclass(frozen=True)
class Commented:
    # a block above the field, kept
    # over two lines
    above: int = 1
    trailing: int = 2  # the comment on the field's line, 10 % of it
    bare: int = 5
    wrapped: tuple = (
        3,
        4,  # a comment inside the field's multi-line statement
    )
    # a comment separated from the field by a blank line is not the field's

    plain: int = 4
    logging: bool = True  # write the log
    paper: bool = False


def test_field_comments_reads_each_fields_comment_from_the_source():
    assert field_comments(Commented) == {
        "above": "a block above the field, kept over two lines",
        "trailing": "the comment on the field's line, 10 % of it",
        "wrapped": "a comment inside the field's multi-line statement",
        "logging": "write the log",
    }


def test_help_shows_each_fields_comment_default_and_paper_value(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_recipe_config(Commented, {"trailing": 20}, ["--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "--trailing TRAILING the comment on the field's line, 10 % of it (default: 2; --paper: 20)" in text
    assert "--above ABOVE a block above the field, kept over two lines (default: 1)" in text
    assert "--plain PLAIN (default: 4)" in text
    # a field defaulting to True is a --no- flag: its help says the flag turns the comment's thing off
    assert "--no-logging turns off: write the log (default: True)" in text


def test_the_skirmish_recipes_help_documents_its_flags(capsys):
    with pytest.raises(SystemExit):
        load_recipe("c3f_skirmish").parse_config(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert (
        "--meta-train-episodes META_TRAIN_EPISODES battles per meta-training setting (default: 16; --paper: 1000)"
        in text
    )


def test_settings_digest_leaves_out_later_settings_only_at_their_earlier_value():
    # hand-computed: the SHA-1 of the sorted JSON of what is kept
    expected = hashlib.sha1(b'{"a": 1, "b": "x"}').hexdigest()[:10]
    assert settings_digest({"b": "x", "a": 1}) == expected
    assert settings_digest({"b": "x", "a": 1, "meta_updates": 1, "meta_targets": "self"}) == expected
    moved = hashlib.sha1(b'{"a": 1, "b": "x", "meta_targets": "sub-task"}').hexdigest()[:10]
    assert settings_digest({"a": 1, "b": "x", "meta_targets": "sub-task", "meta_updates": 1}) == moved
