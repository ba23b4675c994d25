"""``examples/c3f_skirmish.py`` (Fig. 6): a tiny run as a user would, resume, the learning check's
verdict against hand-made outcomes, and bad flags."""

import csv
import dataclasses
import hashlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from recipe_modules import load_recipe, refusal

from c3f.checkpoint import read_checkpoint
from c3f.modules.rode import actions_in_no_role

ROOT = Path(__file__).resolve().parents[1]
recipe = load_recipe("c3f_skirmish")

# one gradient step per battle, not the default four: the mechanics, at a quarter of the cost
TINY = [
    *("--seeds", "0", "--meta-train-episodes", "4", "--meta-test-episodes", "4", "--eval-every", "2"),
    *("--episode-limit", "15", "--eval-battles", "3", "--hidden-size", "8", "--batch-episodes", "2"),
    *("--meta-batch-episodes", "2", "--episodes-per-poll", "2", "--anchor-frames", "800"),
    *("--anchor-eval-every-frames", "800", "--bootstrap-resamples", "200", "--updates-per-episode", "1"),
]


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "c3f_skirmish.py"), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def _mtimes(folder: Path) -> dict[Path, int]:
    return {f: f.stat().st_mtime_ns for f in folder.rglob("*") if f.is_file()}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The tiny run in one process: its arguments, and its outdir (the evaluations of every job)."""
    outdir = tmp_path_factory.mktemp("tiny")
    args = [*TINY, "--methods", "C3F,QMIX", "--outdir", str(outdir)]
    run = _run(*args)
    assert run.returncode == 0, run.stderr[-3000:]
    return args, outdir


def test_tiny_run_writes_the_figure_the_table_and_resumes(tiny_run, capsys, monkeypatch):
    monkeypatch.setenv("RL_LOGGING_LEVEL", "WARNING")  # the in-process rerun sets it; restored afterwards
    args, tmp_path = tiny_run
    with open(tmp_path / "fig6.csv") as f:
        rows = list(csv.DictReader(f))
    # two methods at fine-tuning battles 0, 2, 4, and the anchor at frames 0 and 800
    assert sorted((r["method"], int(r["episode"])) for r in rows if r["method"] != "anchor") == [
        ("C3F", 0),
        ("C3F", 2),
        ("C3F", 4),
        ("QMIX", 0),
        ("QMIX", 2),
        ("QMIX", 4),
    ]
    anchor = [r for r in rows if r["method"] == "anchor"]
    assert [float(r["frames"]) for r in anchor] == [0.0, 800.0]
    for r in rows:
        assert 0 <= float(r["win"]) <= 1 and 0 <= float(r["ally_hp_loss"]) <= 1
        # a win rate over 3 battles is a multiple of 1/3
        assert float(r["win"]) * 3 == pytest.approx(round(float(r["win"]) * 3))
    # the frames before an evaluation are the fine-tuning battles' lengths, each <= the limit
    qmix = {int(r["episode"]): float(r["frames"]) for r in rows if r["method"] == "QMIX"}
    assert qmix[0] == 0 and 2 <= qmix[2] <= 30 and qmix[2] < qmix[4] <= qmix[2] + 30
    table = (tmp_path / "table.md").read_text()
    for label in ("C3F", "QMIX", "anchor"):
        assert f"| {label} |" in table
    assert "anchor 800 frames" in table
    assert (tmp_path / "fig6.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # the stored evaluation of the last fine-tuned QMIX policy is that policy's, played again
    cfg = recipe.parse_config(args)
    learner = recipe.make_learner(cfg, recipe.EASIEST, 0, "qmix")
    saved = json.loads((learner.workdir / "QMIX_fig6.json").read_text())
    test = recipe.METHODS["QMIX"].make_protocol().run(learner).test  # read back from the checkpoints
    again = recipe.evaluate_params(cfg, learner.fine_tune_algorithm, test.eval_params[-1], learner.test_task)
    assert {**saved["evals"][-1], **again} == saved["evals"][-1]

    # a rerun (in-process: a user's run is the fixture's) reads every finished job back: nothing
    # trains, the same table comes out
    written = _mtimes(tmp_path / "runs")
    capsys.readouterr()
    recipe.main(args)
    assert "transfer" not in capsys.readouterr().err  # no progress bar: no training phase ran
    assert _mtimes(tmp_path / "runs") == written  # no checkpoint, log or evaluation rewritten
    assert (tmp_path / "table.md").read_text() == table


def _outputs(outdir: Path) -> tuple[str, str]:
    return (outdir / "fig6.csv").read_text(), (outdir / "table.md").read_text()


@pytest.mark.parametrize(
    "flags",
    [
        # about 50 s on a 2-core Xeon: slow, as the navigation recipe's; worker processes give one
        # process's results in tests/meta/test_learner.py (meta-training) and tests/test_grid.py (the
        # grid's order), in the default run
        pytest.param(("--jobs", "2"), marks=pytest.mark.slow),
        pytest.param(("--jobs", "2", "--backend", "ray"), marks=pytest.mark.slow, id="ray"),
    ],
    ids=lambda f: " ".join(f),
)
def test_jobs_in_worker_processes_give_the_one_process_outputs(tiny_run, tmp_path, flags):
    """C3F, QMIX and the anchor as three jobs (two at a time): each job seeds itself, so the
    figure's data and the table are those of the run in one process."""
    if "ray" in flags:
        pytest.importorskip("ray")
    args, single = tiny_run
    args = [*args[:-1], str(tmp_path), *flags]
    run = _run(*args)
    assert run.returncode == 0, run.stderr[-3000:]
    assert _outputs(tmp_path) == _outputs(single)


def _arm(final_win: float, untrained_win: float = 0.0) -> dict:
    evals = [
        {"episode": 0, "frames": 0.0, "win": untrained_win, "ally_hp_loss": 0.5, "return": 0.0},
        {"episode": 8, "frames": 500.0, "win": final_win, "ally_hp_loss": 0.4, "return": 1.0},
    ]
    return {"evals": evals, "untrained": dict(evals[0]), "pretrain_frames": 100.0}


def _check(finals: dict[str, list[float]], untrained: float = 0.0):
    cfg = recipe.parse_config(
        [
            "--seeds",
            ",".join(str(s) for s in range(3)),
            "--methods",
            "C3F,QMIX",
            "--no-anchor",
            "--bootstrap-resamples",
            "500",
        ]
    )
    runs = {
        (recipe.EASIEST, label, s): _arm(w, untrained)
        for label, ws in finals.items()
        for s, w in enumerate(ws)
    }
    return cfg, runs, {row["method"]: row for row in recipe.learning_check(cfg, runs)[1]}


def test_learning_check_verdicts():
    # every seed gains 0.5: learned; every seed gains 0.05 (< the margin): not
    _, _, rows = _check({"C3F": [0.5, 0.5, 0.5], "QMIX": [0.05, 0.05, 0.05]})
    assert rows["C3F"]["learned"] and not rows["QMIX"]["learned"]
    assert rows["C3F"]["gain"] == pytest.approx((0.5, 0.5, 0.5))
    # one seed of three wins: the interval reaches 0, so not learned (the learning check of
    # docs/skirmish/learning_check_2s3z.md had this case)
    _, _, rows = _check({"C3F": [0.66, 0.0, 0.0], "QMIX": [0.3, 0.4, 0.5]})
    assert not rows["C3F"]["learned"] and rows["QMIX"]["learned"]
    assert rows["C3F"]["gain"][1] == 0.0
    # the gain is over the untrained network's win rate, not over 0
    _, _, rows = _check({"C3F": [0.5, 0.5, 0.5], "QMIX": [0.5, 0.5, 0.5]}, untrained=0.45)
    assert not rows["C3F"]["learned"]


def test_one_seed_gives_no_verdict_and_no_comparison(tmp_path):
    cfg = recipe.parse_config(
        ["--seeds", "0", "--methods", "C3F", "--no-anchor", "--bootstrap-resamples", "50"]
    )
    runs = {(recipe.EASIEST, "C3F", 0): _arm(0.9)}
    assert recipe.learning_check(cfg, runs)[1][0]["learned"] is None
    refs = {recipe.EASIEST: {"random": {"win": 0.0, "ally_hp_loss": 1.0}}}
    text = recipe.write_table(cfg, runs, refs, tmp_path)
    assert "no verdict (one seed)" in text and "Fewer than 2 seeds" in text and "## Comparison" not in text
    assert "no anchor." in text and "anchor 1600 frames" not in text  # --no-anchor: no anchor budget


def test_the_comparison_is_written_only_when_every_method_learned(tmp_path):
    refs = {recipe.EASIEST: {"random": {"win": 0.0, "ally_hp_loss": 1.0}}}
    cfg, runs, _ = _check({"C3F": [0.5, 0.6, 0.7], "QMIX": [0.4, 0.5, 0.6]})
    text = recipe.write_table(cfg, runs, refs, tmp_path)
    assert "## Comparison after fine-tuning" in text and "failed" not in text
    # frames before / during fine-tuning, the mean final win rate over seeds, the health lost
    row = next(line for line in text.splitlines() if line.startswith(f"| {recipe.EASIEST} | C3F |"))
    assert row.startswith(f"| {recipe.EASIEST} | C3F | 100 | 500 | 0.60 [0.5")
    assert row.endswith("| 0.40 [0.40, 0.40] |")
    cfg, runs, _ = _check({"C3F": [0.5, 0.6, 0.7], "QMIX": [0.0, 0.0, 0.0]})
    text = recipe.write_table(cfg, runs, refs, tmp_path)
    assert "Learning check failed for QMIX" in text and "## Comparison" not in text


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--sequences", "symmetric:9z_vs_9z"],
            "--sequences 'symmetric:9z_vs_9z': ['symmetric:9z_vs_9z'] unknown",
        ),
        (["--methods", "C3F,QTRAN"], "--methods 'C3F,QTRAN': ['QTRAN'] unknown"),
        (["--seeds", "0,x"], "--seeds '0,x'; expected comma-separated ints >= 0"),
        (
            ["--anchor-frames", "900"],
            "--anchor-frames 900; expected a multiple of the anchor's poll, 800 frames",
        ),
        (["--eval-every", "16", "--meta-test-episodes", "24"], "--eval-every 16; expected a divisor"),
        (["--meta-batch-episodes", "9"], "--meta-batch-episodes 9; expected at most half"),
        (["--episode-limit", "-1"], "--episode-limit -1; expected an int >= 0"),
        (["--checkpoint-every", "-1"], "--checkpoint-every -1; expected an int >= 0"),
        (["--fine-tune-eps-start", "1.5"], "--fine-tune-eps-start 1.5; expected a float in [0, 1]"),
        (["--meta-targets", "target"], "--meta-targets 'target'; expected one of ['self', 'sub-task']"),
        (["--meta-updates", "0"], "--meta-updates 0"),
        (["--jobs", "0"], "--jobs 0; expected an int >= 1"),
        (["--backend", "slurm"], "--backend 'slurm'; expected one of ['local', 'ray']"),
        (["--address", "10.0.0.5:6379"], "--address '10.0.0.5:6379' is for --backend ray"),
        (
            ["--methods", "none", "--no-anchor"],
            "expected sequences, seeds and at least one method or the anchor",
        ),
    ],
)
def test_bad_flags_are_refused_naming_them(args, message, capsys):
    assert message in refusal("c3f_skirmish", args, capsys)


def test_paper_switch_and_flags_beside_it():
    cfg = recipe.parse_config(["--paper", "--seeds", "3"])
    assert cfg.meta_test_episodes == 3000 and cfg.anchor_frames == 280_000 and cfg.seeds == "3"
    assert recipe.sequence_list(cfg) == list(recipe.SEQUENCES) and len(recipe.SEQUENCES) == 9
    assert not recipe.parse_config(["--no-anchor"]).anchor
    none = recipe.parse_config(["--methods", "none"])  # the anchor alone
    assert recipe.method_list(none) == [] and recipe.labels(none) == [recipe.ANCHOR]
    # "all" is Fig. 6's five; the ablation without a meta-update is asked for by name
    assert recipe.method_list(recipe.parse_config(["--methods", "all"])) == [
        "C3F",
        "DCG",
        "QMIX",
        "DICG",
        "RODE",
    ]
    mean = recipe.parse_config(["--methods", "C3F,C3F-mean"])
    assert [recipe.METHODS[m].make_protocol().label for m in recipe.method_list(mean)] == [
        "c3f-maml",
        "c3f-mean",
    ]


def test_the_methods_runs_and_the_anchors_are_kept_apart():
    base = recipe.parse_config([])
    with_anchor = recipe.parse_config(["--anchor-frames", "2400", "--no-anchor"])
    other_training = recipe.parse_config(["--hidden-size", "32"])
    # the anchor's settings leave the methods' runs where they are, and the other way round
    assert recipe.run_dir(base) == recipe.run_dir(with_anchor) != recipe.run_dir(other_training)
    assert recipe.anchor_dir(base) != recipe.anchor_dir(with_anchor)
    assert recipe.anchor_dir(base) == recipe.anchor_dir(other_training)
    assert recipe.anchor_dir(base) != recipe.anchor_dir(recipe.parse_config(["--eval-battles", "4"]))


def test_settings_added_later_keep_the_earlier_runs_folders_until_set_otherwise():
    """A run made before --meta-updates, --meta-targets, --compile-max-plus and --compile-core
    existed had 1, "self", the eager max-plus and the eager core: with those values its folder's
    hash is the one computed without them; another value is another folder, and the learner (or its
    DCG algorithm) gets the value."""
    base = recipe.parse_config([])
    settings = dataclasses.asdict(base)
    later = (
        "meta_updates",
        "meta_targets",
        "compile_max_plus",
        "compile_core",
        "rode_role_update_steps",
        "rode_role_space_rule",
    )
    skip = {*recipe.NOT_TRAINING_SETTINGS, *later}
    before = hashlib.sha1(
        json.dumps({k: v for k, v in settings.items() if k not in skip}, sort_keys=True).encode()
    ).hexdigest()[:10]
    assert recipe.run_dir(base).name == before == "90f1eaac91"  # the name before those settings
    for flag, value in (("--meta-updates", "50"), ("--meta-targets", "sub-task")):
        other = recipe.parse_config([flag, value])
        assert recipe.run_dir(other) != recipe.run_dir(base)
        learner = recipe.make_learner(other, recipe.EASIEST, 0, "dcg")
        assert str(getattr(learner, flag[2:].replace("-", "_"))) == value
    compiled = recipe.parse_config(["--compile-max-plus"])
    assert recipe.run_dir(compiled) != recipe.run_dir(base)
    for fine_tune in (False, True):  # DCG's runs and its fine-tuning; the other algorithms have no max-plus
        assert recipe.make_method_algorithm(compiled, "dcg", fine_tune).config.compile_max_plus
        assert not recipe.make_method_algorithm(base, "dcg", fine_tune).config.compile_max_plus
        assert not hasattr(
            recipe.make_method_algorithm(compiled, "qmix", fine_tune).config, "compile_max_plus"
        )


def test_the_compiled_core_is_every_battles_and_has_run_folders_of_its_own():
    base, compiled = recipe.parse_config([]), recipe.parse_config(["--compile-core"])
    # added after runs had been made: off, the earlier folders; on, others (the battles differ
    # from the eager core's at float rounding)
    assert recipe.run_dir(compiled) != recipe.run_dir(base) == recipe.run_dir(recipe.parse_config([]))
    assert recipe.anchor_dir(base).name == "anchor-3cc88a1fc9"  # the anchor's folder before the flag
    assert recipe.anchor_dir(compiled) != recipe.anchor_dir(base)
    for cfg, expected in ((base, False), (compiled, True)):
        seq = recipe.make_sequence(cfg, "asymmetric_1:1s4z_vs_2s3z")  # meta-training, held-out, anchor
        for task in (*seq.train_tasks, seq.test_task):
            assert task.make_env(batch_size=[1]).core.compiled is expected, (task.name, expected)
        learner = recipe.make_learner(cfg, "asymmetric_1:1s4z_vs_2s3z", 0, "qmix")
        assert learner.test_task.make_env(batch_size=[1]).core.compiled is expected


def test_runs_checkpoint_at_every_evaluation_unless_told_otherwise():
    """A checkpoint holds the replay: by default every run writes one per --eval-every battles,
    and the interval, which changes no result, leaves the run folder where it is."""
    default = recipe.parse_config(["--eval-every", "16"])
    told = recipe.parse_config(["--eval-every", "16", "--checkpoint-every", "2"])
    assert recipe.make_learner(default, recipe.EASIEST, 0, "dcg").checkpoint_every == 16
    assert recipe.make_learner(told, recipe.EASIEST, 0, "dcg").checkpoint_every == 2
    assert recipe.run_dir(default) == recipe.run_dir(told)


# About 50 s on a 2-core Xeon: with the slow tests; the grid's stop at checkpoints is the same code as
# the navigation recipe's, whose SIGTERM test (tests/test_kills.py) is in the default run.
@pytest.mark.slow
def test_sigterm_stops_cleanly_and_the_rerun_gives_the_uninterrupted_outputs(tiny_run, tmp_path):
    args, single = tiny_run
    args = [*args[:-1], str(tmp_path)]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "c3f_skirmish.py"), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    deadline = time.monotonic() + 120
    while not any((tmp_path / "runs").rglob("checkpoints/*.pt")):  # past the imports and a poll
        assert proc.poll() is None and time.monotonic() < deadline, "no checkpoint while it ran"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert "stopped cleanly" in err and "Traceback" not in err
    assert not (tmp_path / "fig6.csv").exists()
    rerun = _run(*args)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert _outputs(tmp_path) == _outputs(single)


def test_the_grid_puts_the_methods_that_share_runs_in_one_job():
    """C3F and C3F-mean fine-tune from the same meta-training runs (the files of one job);
    DCG-transfer, of the same algorithm, writes files of its own; the anchor is a job per seed."""
    cfg = recipe.parse_config(["--methods", "C3F,DCG,C3F-mean,QMIX", "--seeds", "0,1"])
    s = recipe.EASIEST
    assert recipe.grid(cfg) == [
        *[(s, 0, ("C3F", "C3F-mean")), (s, 0, ("DCG",)), (s, 0, ("QMIX",)), (s, 0, ("anchor",))],
        *[(s, 1, ("C3F", "C3F-mean")), (s, 1, ("DCG",)), (s, 1, ("QMIX",)), (s, 1, ("anchor",))],
    ]
    assert (s, 0, ("anchor",)) not in recipe.grid(recipe.parse_config([*TINY, "--no-anchor"]))


def test_rodes_clustering_step_reaches_rode_alone_and_has_run_folders_of_its_own():
    base, early = recipe.parse_config([]), recipe.parse_config(["--rode-role-update-steps", "10000"])
    assert recipe.run_dir(early) != recipe.run_dir(base) == recipe.run_dir(recipe.parse_config([]))
    for fine_tune in (False, True):
        assert recipe.make_method_algorithm(early, "rode", fine_tune).config.role_update_steps == 10_000
        assert recipe.make_method_algorithm(base, "rode", fine_tune).config.role_update_steps == 50_000
        assert not hasattr(recipe.make_method_algorithm(early, "qmix", fine_tune).config, "role_update_steps")


def test_rodes_role_space_rule_reaches_rode_alone_and_has_run_folders_of_its_own():
    base, clusters = recipe.parse_config([]), recipe.parse_config(["--rode-role-space-rule", "clusters"])
    assert recipe.run_dir(clusters) != recipe.run_dir(base)
    for fine_tune in (False, True):
        assert recipe.make_method_algorithm(clusters, "rode", fine_tune).config.role_space_rule == "clusters"
        assert recipe.make_method_algorithm(base, "rode", fine_tune).config.role_space_rule == "smac"
        assert not hasattr(
            recipe.make_method_algorithm(clusters, "dicg", fine_tune).config, "role_space_rule"
        )


def test_an_unknown_role_space_rule_is_refused_naming_the_flag(capsys):
    with pytest.raises(SystemExit):
        recipe.parse_config(["--rode-role-space-rule", "roles"])
    assert "--rode-role-space-rule 'roles'; expected one of ['smac', 'clusters']" in capsys.readouterr().err


def test_the_table_names_the_actions_in_no_role_per_run():
    cfg = recipe.parse_config(["--seeds", "0,1,2,3", "--methods", "QMIX,RODE", "--no-anchor"])
    runs = {(recipe.EASIEST, "QMIX", s): _arm(0.5) for s in range(4)}
    coverage = [
        {"roles_clustered": True, "actions_in_no_role": [8]},
        {"roles_clustered": True, "actions_in_no_role": []},
        {"roles_clustered": False, "actions_in_no_role": []},
        {},  # a run from before the listing whose evaluations are gone: not known, not listed
    ]
    for seed, listed in enumerate(coverage):
        runs[(recipe.EASIEST, "RODE", seed)] = {**_arm(0.0), **listed}
    lines = recipe.role_coverage_lines(cfg, runs)
    assert lines[-1] == (
        f"- {recipe.EASIEST}, RODE: seed 0: attack enemy 2 (8); seed 1: none; "
        "seed 2: roles not clustered (every action in every role)."
    )
    assert len([line for line in lines if line.startswith("- ")]) == 1  # QMIX has no roles
    assert recipe.role_coverage_lines(recipe.parse_config(["--methods", "QMIX", "--no-anchor"]), runs) == []


def test_rodes_role_coverage_is_read_from_its_parameters():
    cfg = recipe.parse_config(["--hidden-size", "8"])
    env = recipe.make_sequence(cfg, recipe.EASIEST).test_task.make_env()
    params = recipe.make_method_algorithm(cfg, "rode").build(env).params.data
    # before the clustering every role holds every action
    assert recipe.role_coverage(params) == {"roles_clustered": False, "actions_in_no_role": []}
    params.get(("clustering", "clustered")).fill_(1.0)
    agents = params.get("agents")
    n_actions = agents.get("role_spaces").shape[1]
    agents.get("role_spaces")[:3, -1] = 0.0  # the last attack in none of the three roles ...
    agents.get("role_spaces")[3:, :] = 1.0  # ... but in the role slots no role fills
    assert agents.get("role_active")[:4].tolist() == [1.0, 1.0, 1.0, 0.0]
    assert recipe.role_coverage(params) == {"roles_clustered": True, "actions_in_no_role": [n_actions - 1]}


# A RODE run and two readbacks (about 35 s on a 2-core Xeon): with the slow tests; the two tests
# above check the coverage and the table's lines in the default run.
@pytest.mark.slow
def test_rodes_evaluations_give_its_role_coverage_and_a_rerun_reads_it_for_older_runs(
    tmp_path, capsys, monkeypatch
):
    """In-process (no subprocess's imports): RODE alone, clustering within its first battles."""
    monkeypatch.setenv("RL_LOGGING_LEVEL", "WARNING")  # the recipe sets it; restored afterwards
    args = [*TINY, "--methods", "RODE", "--no-anchor", "--rode-role-update-steps", "20"]
    args[args.index("--meta-test-episodes") + 1] = "2"  # evaluations at 0 and 2
    args += ["--outdir", str(tmp_path)]
    recipe.main(args)
    cfg = recipe.parse_config(args)
    learner = recipe.make_learner(cfg, recipe.EASIEST, 0, "rode")
    # the file spelled out, not through saved_evaluations: the layout on disk is what older runs have
    evals = read_checkpoint(learner.workdir / "checkpoints" / "transfer_test_evals.pt")
    last = evals["eval_params"][-1]
    assert last["clustering"]["clustered"] == 1
    expected = actions_in_no_role(last["agents"]["role_spaces"], last["agents"]["role_active"])
    path = learner.workdir / "RODE_fig6.json"
    saved = json.loads(path.read_text())
    assert (saved["roles_clustered"], saved["actions_in_no_role"]) == (True, expected)
    table = (tmp_path / "table.md").read_text()
    assert recipe.role_coverage_lines(cfg, {(recipe.EASIEST, "RODE", 0): saved})[-1] in table

    # a run finished before the evaluations listed its roles: read back, nothing trained
    older = {k: v for k, v in saved.items() if k not in ("roles_clustered", "actions_in_no_role")}
    path.write_text(json.dumps(older))
    checkpoints = _mtimes(learner.workdir / "checkpoints")
    capsys.readouterr()
    recipe.main(args)
    assert "transfer" not in capsys.readouterr().err  # no progress bar: no training phase ran
    assert _mtimes(learner.workdir / "checkpoints") == checkpoints
    assert json.loads(path.read_text()) == saved
    assert (tmp_path / "table.md").read_text() == table

    # ... and one whose evaluations are gone: its coverage is not known, and nothing trains
    path.write_text(json.dumps(older))
    for f in (learner.workdir / "checkpoints").glob("transfer_test*"):
        f.unlink()
    recipe.main(args)
    assert "transfer" not in capsys.readouterr().err
    assert json.loads(path.read_text()) == older
    assert "Actions in none of the roles" not in (tmp_path / "table.md").read_text()
