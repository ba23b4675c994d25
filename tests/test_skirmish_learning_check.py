"""``examples/skirmish_learning_check.py``, tiny, in a subprocess: outputs, references, resume."""

import csv
import re
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_modules import load_recipe, refusal

ROOT = Path(__file__).resolve().parents[1]
# one gradient step per battle, not the default four: the mechanics, at a quarter of the cost
TINY = [
    *("--algorithms", "dicg", "--episodes", "4", "--eval-every", "2", "--eval-battles", "3"),
    *("--hidden-size", "8", "--batch-episodes", "2", "--episodes-per-poll", "2", "--eps-anneal-steps", "200"),
    *("--updates-per-episode", "1"),
]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "skirmish_learning_check.py"), *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )


def test_tiny_run_writes_the_table_and_a_rerun_loads_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RL_LOGGING_LEVEL", "WARNING")  # the in-process rerun sets it; restored afterwards
    first = _run(*TINY, "--outdir", str(tmp_path))
    assert first.returncode == 0, first.stderr[-3000:]
    with open(tmp_path / "learning_check.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["algorithm"], r["episode"]) for r in rows] == [("dicg", e) for e in ("0", "2", "4")]
    assert all(0.0 <= float(r["win_rate"]) <= 1.0 for r in rows)
    table = (tmp_path / "learning_check.md").read_text()
    assert "attack-nearest" in table and "| dicg | 1 |" in table
    # a rerun (in-process: the first run was the user's) loads every evaluation, retrains nothing
    load_recipe("skirmish_learning_check").main([*TINY, "--outdir", str(tmp_path)])
    assert re.search(r"episode \d+:", capsys.readouterr().out) is None  # no evaluation ran
    assert (tmp_path / "learning_check.md").read_text() == table


# Three runs of the recipe (about 2 min on a 2-core Xeon): with the slow tests. A trainer's exact resume
# at another checkpoint interval stays in the default run (tests/meta/test_training.py).
@pytest.mark.slow
def test_how_often_a_run_is_checkpointed_changes_nothing(tmp_path):
    """A run resumed with another --checkpoint-every continues in the same run folder, and ends
    where an uninterrupted run with the default ends (resuming is exact)."""
    base = list(TINY)
    base[base.index("--episodes") + 1] = "2"
    first = _run(*base, "--outdir", str(tmp_path / "a"))
    assert first.returncode == 0, first.stderr[-3000:]
    resumed = _run(*TINY, "--checkpoint-every", "1", "--outdir", str(tmp_path / "a"))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "episode 2:" not in resumed.stdout and "episode 4:" in resumed.stdout
    straight = _run(*TINY, "--outdir", str(tmp_path / "b"))
    assert straight.returncode == 0, straight.stderr[-3000:]
    csv_a, csv_b = ((tmp_path / d / "learning_check.csv").read_text() for d in "ab")
    assert csv_a == csv_b


@pytest.mark.parametrize(
    "args, message",
    [
        (["--algorithms", "ppo"], "--algorithms 'ppo'; expected names of"),
        (
            ["--eval-every", "3", "--episodes-per-poll", "2"],
            "--eval-every 3 must be a multiple of --episodes-per-poll 2",
        ),
        (["--checkpoint-every", "-1"], "--checkpoint-every -1; expected an int >= 0"),
    ],
)
def test_bad_flags_name_the_flag(args, message, capsys):
    assert message in refusal("skirmish_learning_check", args, capsys)


def test_the_checkpoint_interval_is_not_part_of_the_run_folder():
    """So that a run resumed with another --checkpoint-every continues in its folder (the slow test
    above resumes one)."""
    recipe = load_recipe("skirmish_learning_check")
    base = recipe.run_dir(recipe.parse_config(TINY))
    assert recipe.run_dir(recipe.parse_config([*TINY, "--checkpoint-every", "1"])) == base
    assert recipe.run_dir(recipe.parse_config([*TINY, "--hidden-size", "16"])) != base
