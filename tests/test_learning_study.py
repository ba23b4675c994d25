"""The learning study recipe (``examples/learning_study.py``): a tiny run end to end, its resume, and
(slow) the learning test on one robot / one target that fails when learning breaks."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from recipe_modules import refusal

from c3f.algorithms import DCG
from c3f.envs import make_task
from c3f.envs.navigation.policies import reference_returns
from c3f.evaluation import normalised_score
from c3f.meta import SubTaskTrainer, greedy_returns
from c3f.meta.presets import navigation_dcg_config, navigation_trainer_config

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TINY = [
    *("--tasks", "1x1,2x2", "--methods", "dcg,vdn-graph", "--seeds", "0,1"),
    *("--episodes", "20", "--eval-every", "10", "--max-steps", "25", "--hidden-size", "8"),
    *("--eval-worlds", "4", "--bootstrap-resamples", "200"),
]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "learning_study.py"), *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )


# The learning study is a diagnostic of the navigation tasks (about 60 s on a 2-core Xeon): with the
# slow tests.
@pytest.mark.slow
def test_tiny_study_writes_report_csv_and_figures_and_resumes(tmp_path):
    result = _run(*TINY, "--outdir", str(tmp_path))
    assert result.returncode == 0, result.stderr[-3000:]
    md = (tmp_path / "study.md").read_text()
    for task in ("1x1", "2x2"):
        assert f"| {task} | dcg |" in md and f"| {task} | vdn-graph |" in md
    assert "Goals (issue 9" in md and md.splitlines()[0] in result.stdout
    for png in ("study.png", "study_trajectories.png"):
        assert (tmp_path / png).read_bytes()[:8] == PNG_MAGIC

    with open(tmp_path / "study.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 * 2 * 3  # tasks x methods x seeds x evaluations (0, 10, 20)
    # the normalised column is (raw - stop) / (scripted - stop) with the references on the same worlds
    task = make_task("navigation", "1x1")
    task = task.replace_config(max_steps=25)
    refs = reference_returns(task, episodes=4, seed=12345)
    for row in rows:
        if row["task"] == "1x1":
            expected = normalised_score(float(row["greedy_return"]), refs["stop"], refs["scripted"])
            assert float(row["normalised"]) == pytest.approx(expected, abs=1e-3)
    assert {r["episode"] for r in rows} == {"0", "10", "20"}

    # a rerun reuses the finished runs: same numbers, much faster
    again = _run(*TINY, "--outdir", str(tmp_path))
    assert again.returncode == 0, again.stderr[-3000:]
    assert (tmp_path / "study.md").read_text() == md


# The anchor runs of the learning study (about 20 s on a 2-core Xeon): with the slow tests.
@pytest.mark.slow
def test_tiny_anchor_run(tmp_path):
    # the anchor's batches are 16 worlds x 25 steps: evaluations every 16 episodes of 25 steps
    args = [
        "--tasks",
        "1x1",
        "--methods",
        "anchor-vdn,anchor-iql",
        "--seeds",
        "0",
        "--episodes",
        "32",
        "--eval-every",
        "16",
    ]
    result = _run(*args, "--max-steps", "25", "--eval-worlds", "4", "--outdir", str(tmp_path))
    assert result.returncode == 0, result.stderr[-3000:]
    md = (tmp_path / "study.md").read_text()
    rows = {
        line.split(" | ")[1]: line.split(" | ")[2:-1]
        for line in md.splitlines()
        if line.startswith("| 1x1 | anchor")
    }
    # One agent: VDN's sum is the agent's own Q, so IQL is the same learner (same numbers).
    assert set(rows) == {"anchor-vdn", "anchor-iql"} and rows["anchor-vdn"] == rows["anchor-iql"]
    assert not (tmp_path / "study_trajectories.png").exists()  # only drawn for dcg


@pytest.mark.parametrize(
    "args, message",
    [
        (["--methods", "dcg,ppo"], "--methods 'dcg,ppo'; expected comma-separated names from"),
        (["--episodes", "30", "--eval-every", "20"], "--episodes 30; expected a multiple of --eval-every 20"),
        # not a multiple of DCG's poll
        (
            ["--episodes", "30", "--eval-every", "15"],
            "--eval-every 15; expected a multiple of DCG's episodes",
        ),
        # 10 episodes of 100 steps are not a whole number of the anchor's batches
        (
            ["--methods", "anchor-vdn", "--episodes", "30", "--eval-every", "10"],
            "--eval-every 10: 1000 frames",
        ),
        (["--tasks", "IX"], "--tasks 'IX'"),
        (["--seeds", "-1"], "--seeds '-1'; expected comma-separated ints >= 0"),
        (["--jobs", "0"], "--jobs 0; expected an int >= 1"),
    ],
)
def test_bad_flags_name_the_flag(args, message, capsys):
    assert message in refusal("learning_study", args, capsys)


@pytest.mark.slow
def test_dcg_learns_one_robot_one_target():
    """1 robot / 1 target with the chosen settings: the greedy policy, on fixed worlds, moves from
    below standing still (the random init drives into a wall) to most of the scripted heuristic's
    score within 200 episodes. Breaking the learning signal, the loss or the trainer fails this."""
    task = make_task("navigation", "1x1")
    algorithm = DCG(navigation_dcg_config(hidden_size=32))
    config = navigation_trainer_config(task.config)
    result = SubTaskTrainer(task, algorithm, config, episodes=200, seed=0).run()
    refs = reference_returns(task, episodes=16, seed=12345)
    score = normalised_score(np.mean(greedy_returns(algorithm, result.params, task, worlds=16, seed=12345)),
                             refs["stop"], refs["scripted"])  # fmt: skip
    assert score >= 0.8, score
