"""``examples/c3f_navigation_starts.py``: the fine-tuning starts of a tiny ``c3f_navigation.py``
run, against the run's own table, checkpoints and logs."""

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from recipe_modules import load_recipe
from tensordict import TensorDict

from c3f.checkpoint import read_checkpoint
from c3f.envs.navigation.policies import reference_returns

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    *("--seeds", "0", "--meta-train-episodes", "3", "--meta-test-episodes", "3", "--eval-every", "3"),
    *("--max-steps", "5", "--hidden-size", "8", "--batch-episodes", "1", "--meta-batch-episodes", "1"),
    *("--episodes-per-poll", "1", "--updates-per-episode", "1", "--bootstrap-resamples", "200"),
    *("--eval-episodes", "2", "--sequences", "1"),
]
TASKS = ("I", "II", "III")  # sequence 1's meta-training tasks; IV is held out


def _rows(text: str) -> dict[str, list[str]]:
    rows = [line.strip("|").split(" | ") for line in text.splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [c.strip() for c in cells[1:]] for cells in rows[1:]}  # rows[0]: header


def _distance(a, b) -> float:
    return math.sqrt(sum(float((a[k] - b[k]).double().square().sum()) for k in a.keys(True, True)))


def _table_cell(path: Path, method: str, column: str) -> float:
    with open(path, newline="") as f:
        row = next(r for r in csv.DictReader(f) if r["method"] == method)
    return float(row[column].split(" [")[0])  # one seed: "x [x, x]"


# A diagnostic recipe behind a whole Table I run (about 40 s on a 2-core Xeon): with the slow tests.
@pytest.mark.slow
def test_a_finished_run_gives_every_start_its_distances_and_its_scores(tmp_path, capsys):
    starts = load_recipe("c3f_navigation_starts")
    args = [*TINY, "--outdir", str(tmp_path)]
    run = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "c3f_navigation.py"), *args, "--methods", "C3F,DCG-transfer"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    starts.main(["--outer-rates", "0,0.5", "--outer-targets", "sub-task", *args])
    text = capsys.readouterr().out
    assert "Not there yet" not in text
    rows = _rows(text)
    assert list(rows) == [
        "theta_0",
        *(f"C3F run on {t}" for t in TASKS),
        "their mean",
        "C3F meta policy",
        "C3F meta policy, beta_u 0, sub-task targets",
        "C3F meta policy, beta_u 0.5, sub-task targets",
        "DCG-transfer init",
        *(f"DCG-transfer after {t}" for t in TASKS),
    ]
    header = next(line for line in text.splitlines() if line.startswith("| network"))
    assert header == (
        "| network | from its init | from the mean | TD loss I | TD loss II | TD loss III "
        "| TD loss I, its run's targets | TD loss II, its run's targets | TD loss III, its run's targets "
        "| I | II | III | IV |"
    )
    # the scores where fine-tuning starts are the recipe's own: the untrained network, C3F's meta
    # policy and DCG-transfer's last network on the held-out task IV (its column is the last)
    table = tmp_path / "table.csv"
    assert float(rows["theta_0"][-1]) == pytest.approx(
        _table_cell(table, "C3F", "normalised @ init"), abs=6e-3
    )
    meta_start = _table_cell(table, "C3F", "normalised @ ep 0")
    assert float(rows["C3F meta policy"][-1]) == pytest.approx(meta_start, abs=6e-3)
    transfer_start = _table_cell(table, "DCG-transfer", "normalised @ ep 0")
    assert float(rows["DCG-transfer after III"][-1]) == pytest.approx(transfer_start, abs=6e-3)
    # beta_u 0: no meta step, the network is the mean, cell for cell
    assert rows["C3F meta policy, beta_u 0, sub-task targets"][2:] == rows["their mean"][2:]
    assert float(rows["C3F meta policy, beta_u 0, sub-task targets"][1]) == 0.0
    assert float(rows["C3F meta policy, beta_u 0.5, sub-task targets"][1]) > 0
    # a run bootstrapped from itself: its two TD losses on its own task are one loss
    for i, task in enumerate(TASKS):
        cells = rows[f"C3F run on {task}"]
        assert cells[2 + i] == cells[5 + i]
    assert rows["their mean"][2] != rows["their mean"][5]
    # the distances, against the checkpoints read here
    cfg = starts.recipe.parse_config(args)
    learner = starts.recipe.make_learner(cfg, 1, 0, "dcg")
    folder = learner.workdir / "checkpoints"
    runs = [TensorDict(read_checkpoint(folder / f"meta_train_{i}.pt")["params"], []) for i in range(3)]
    theta_0 = learner.initial_params()
    mean = TensorDict({k: sum(r[k] for r in runs) / 3 for k in theta_0.keys(True, True)}, [])
    assert float(rows["C3F run on II"][0]) == pytest.approx(_distance(runs[1], theta_0), rel=1e-2)
    assert float(rows["their mean"][0]) == pytest.approx(_distance(mean, theta_0), rel=1e-2)
    assert rows["theta_0"][0] == rows["DCG-transfer init"][0] == "0"
    # each task's column is played on that task: theta_0 on task I, normalised by I's references
    task = learner.train_tasks[0]
    refs = [reference_returns(task, episodes=1, seed=s) for s in learner.eval_seeds]
    stop, scripted = (np.mean([r[k] for r in refs]) for k in ("stop", "scripted"))
    expected = (np.mean(learner.evaluate(theta_0, task)) - stop) / (scripted - stop)
    assert float(rows["theta_0"][8]) == pytest.approx(expected, abs=6e-3)
    logged = (
        learner.workdir / "logs" / "meta_update" / "scalars" / "moved_from_mean" / "all.csv"
    ).read_text()
    assert float(rows["C3F meta policy"][1]) == pytest.approx(float(logged.split(",")[-1]), rel=1e-3)
    for cells in rows.values():
        assert all(float(cell) >= 0 for cell in cells[2:8])  # TD losses
        assert all(math.isfinite(float(cell)) for cell in cells[8:])  # normalised scores
    assert (tmp_path / "starts.md").read_text().strip() == text.strip()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--eval-episodes", "0"], "--eval-episodes"),  # the recipe's own check
        (
            ["--population", "2"],
            "--population 2: this script reads one run per seed; expected --population 1",
        ),
    ],
)
def test_bad_flags_are_refused_naming_the_flag_and_write_nothing(flags, message, tmp_path, capsys):
    # (no run, and this script's own flags, are c3f.meta.starts' and tested with the skirmish script)
    with pytest.raises(SystemExit):
        load_recipe("c3f_navigation_starts").main([*TINY, *flags, "--outdir", str(tmp_path)])
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
