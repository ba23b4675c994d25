"""``examples/c3f_skirmish_starts.py``: the fine-tuning starts of a tiny ``c3f_skirmish.py`` run,
against the run's own checkpoints and logs."""

import math
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_modules import load_recipe
from tensordict import TensorDict

from c3f.checkpoint import read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    *("--seeds", "0", "--meta-train-episodes", "4", "--meta-test-episodes", "4", "--eval-every", "2"),
    *("--episode-limit", "15", "--eval-battles", "3", "--hidden-size", "8", "--batch-episodes", "2"),
    *("--meta-batch-episodes", "2", "--episodes-per-poll", "2", "--updates-per-episode", "1"),
    # rates that move theta_m, beta_p in a ratio other than DCG's default 0.8 (which a dropped
    # payoff rate would fall back to)
    *("--beta-utility", "0.05", "--beta-payoff", "0.01", "--no-anchor"),
]


def _rows(text: str) -> dict[str, list[str]]:
    rows = [line.strip("|").split(" | ") for line in text.splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [c.strip() for c in cells[1:]] for cells in rows[1:]}  # rows[0]: header


def _distance(a, b) -> float:
    return math.sqrt(sum(float((a[k] - b[k]).double().square().sum()) for k in a.keys(True, True)))


# A diagnostic recipe behind a whole Fig. 6 run (about 70 s on a 2-core Xeon): with the slow tests.
@pytest.mark.slow
def test_a_finished_run_gives_every_start_its_distances_and_its_battles(tmp_path, capsys):
    starts = load_recipe("c3f_skirmish_starts")
    args = [*TINY, "--methods", "C3F", "--outdir", str(tmp_path)]
    # C3F alone first: DCG-transfer's networks are reported missing, not made up
    run = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "c3f_skirmish.py"), *args],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    starts.main(["--outer-rates", "0,0.05,0.5", *args])
    text = capsys.readouterr().out
    assert "Not there yet (run not finished or not started): DCG-transfer after 3s2z_vs_3s2z, " in text
    rows = _rows(text)
    assert list(rows) == [
        "theta_0",
        "C3F run on 3s2z_vs_3s2z",
        "C3F run on 1s4z_vs_1s4z",
        "their mean",
        "C3F meta policy",
        "C3F meta policy, beta_u 0",
        "C3F meta policy, beta_u 0.05",
        "C3F meta policy, beta_u 0.5",
        "DCG-transfer init",  # built from the seed: it needs no run
    ]
    # beta_u 0 (and beta_p 0.8 x 0): no meta step, the network is the mean, cell for cell
    assert rows["C3F meta policy, beta_u 0"][0] == rows["their mean"][0]
    assert rows["C3F meta policy, beta_u 0"][2:] == rows["their mean"][2:]
    assert float(rows["C3F meta policy, beta_u 0"][1]) == 0.0
    # the run's own beta_u: its outer-rate row is the run's meta policy (beta_p scaled with it)
    assert rows["C3F meta policy, beta_u 0.05"] == rows["C3F meta policy"]
    assert float(rows["C3F meta policy, beta_u 0.5"][1]) > float(rows["C3F meta policy"][1])
    header = next(line for line in text.splitlines() if line.startswith("| network"))
    assert "| TD loss 3s2z_vs_3s2z | TD loss 1s4z_vs_1s4z |" in header
    assert "| TD loss 3s2z_vs_3s2z, its run's targets | TD loss 1s4z_vs_1s4z, its run's targets |" in header
    # a run bootstrapped from itself: its two TD losses on its own setting are one loss
    assert rows["C3F run on 3s2z_vs_3s2z"][2] == rows["C3F run on 3s2z_vs_3s2z"][4]
    assert rows["C3F run on 1s4z_vs_1s4z"][3] == rows["C3F run on 1s4z_vs_1s4z"][5]
    assert rows["their mean"][2] != rows["their mean"][4]
    assert rows["theta_0"][0] == rows["DCG-transfer init"][0] == "0"
    # the distances, against the checkpoints read here
    cfg = starts.recipe.parse_config(args)
    learner = starts.recipe.make_learner(cfg, starts.recipe.EASIEST, 0, "dcg")
    folder = learner.workdir / "checkpoints"
    runs = [read_checkpoint(folder / f"meta_train_{i}.pt")["params"] for i in (0, 1)]
    theta_0 = learner.initial_params()
    runs = [TensorDict(p, []) for p in runs]
    mean = TensorDict({k: (runs[0][k] + runs[1][k]) / 2 for k in theta_0.keys(True, True)}, [])
    assert float(rows["C3F run on 1s4z_vs_1s4z"][0]) == pytest.approx(_distance(runs[1], theta_0), rel=1e-2)
    assert float(rows["their mean"][0]) == pytest.approx(_distance(mean, theta_0), rel=1e-2)
    # the meta policy's distance from the mean is the one the meta-update logged
    logged = (
        learner.workdir / "logs" / "meta_update" / "scalars" / "moved_from_mean" / "all.csv"
    ).read_text()
    assert float(rows["C3F meta policy"][1]) == pytest.approx(float(logged.split(",")[-1]), rel=1e-3)
    assert float(rows["C3F meta policy"][1]) > 0
    # every TD loss is a loss; every battle cell a win rate over 3 battles (a multiple of 1/3) /
    # the health lost, in [0, 1]
    for cells in rows.values():
        assert all(float(cell) >= 0 for cell in cells[2:6])
        for cell in cells[6:]:
            win, lost = (float(x) for x in cell.split(" / "))
            assert round(win * 3, 2) in (0.0, 1.0, 2.0, 3.0) and 0 <= lost <= 1
    # theta_0's battles are those of the untrained network the recipe evaluates
    untrained = starts.recipe.evaluate_params(
        cfg, starts.recipe.make_method_algorithm(cfg, "dcg"), theta_0, learner.test_task
    )
    assert rows["theta_0"][-1] == f"{untrained['win']:.2f} / {untrained['ally_hp_loss']:.2f}"
    assert (tmp_path / "starts.md").read_text().strip() == text.strip()
    # other targets, or other steps, for the --outer-rates rows: named so, another network each
    for flags, name in (
        (["--outer-targets", "sub-task"], "C3F meta policy, beta_u 0.5, sub-task targets"),
        (["--outer-steps", "2"], "C3F meta policy, beta_u 0.5, 2 steps"),
    ):
        starts.main(["--outer-rates", "0.5", *flags, *args])
        other = _rows(capsys.readouterr().out)[name]
        assert other[1] != rows["C3F meta policy, beta_u 0.5"][1]


def test_no_run_is_a_line_saying_so(tmp_path, capsys):
    starts = load_recipe("c3f_skirmish_starts")
    starts.main([*TINY, "--outdir", str(tmp_path)])
    assert (
        "Not there yet (run not finished or not started): every network (no run in" in capsys.readouterr().out
    )
    assert not (tmp_path / "runs").exists()  # nothing made on the way


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--outer-rates", "0.1,-1"], "--outer-rates 0.1,-1: '-1' is not a float >= 0; expected e.g. 0.1,1"),
        (["--outer-steps", "0"], "--outer-steps 0; expected an int >= 1"),
        (["--outer-targets", "own"], "argument --outer-targets: invalid choice: 'own'"),
    ],
)
def test_bad_outer_flags_are_refused_naming_the_flag(flags, message, capsys):
    with pytest.raises(SystemExit):
        load_recipe("c3f_skirmish_starts").main([*flags, *TINY])
    assert message in capsys.readouterr().err
