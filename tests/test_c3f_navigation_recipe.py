"""Smoke run of ``examples/c3f_navigation.py`` with tiny settings, in a subprocess, as a user would."""

import csv
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from recipe_modules import load_recipe, refusal

from c3f.envs.navigation.policies import reference_returns
from c3f.meta import PopulationMetaLearner

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CELL = re.compile(r"^(-?[\d.]+(?:e[-+]?\d+)?) \[(-?[\d.]+(?:e[-+]?\d+)?), (-?[\d.]+(?:e[-+]?\d+)?)\]$")


TINY = [
    *("--meta-train-episodes", "3", "--meta-test-episodes", "3"),
    *(
        "--eval-every",
        "3",
        "--max-steps",
        "5",
        "--hidden-size",
        "8",
        "--batch-episodes",
        "1",
        "--meta-batch-episodes",
        "1",
    ),
    *("--episodes-per-poll", "1", "--updates-per-episode", "1", "--bootstrap-resamples", "200"),
]


def _run(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "c3f_navigation.py"), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def test_c3f_navigation_recipe_tiny_run_writes_table_and_figures(tmp_path):
    args = [*TINY, "--seeds", "0", "--outdir", str(tmp_path)]
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "c3f_navigation.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-3000:]

    md = (tmp_path / "table.md").read_text()
    assert "| 1 | C3F |" in md and "| 1 | DCG-transfer |" in md
    assert "return @ ep 1" in md and "return @ ep 3" in md  # ~1/3, 2/3, 3/3 of 3 episodes
    assert "collapses to the point" in md  # one seed
    assert md.splitlines()[0] in result.stdout  # the table is printed
    # quiet, useful output: no third-party INFO lines; off a terminal, plain progress lines
    output = result.stdout + result.stderr
    assert "[INFO]" not in output and "Initialized LazyTensorStorage" not in output, output[-2000:]
    assert "\r" not in result.stderr
    assert "dcg seq1 seed0 meta-test IV: 3/3 (100%)" in result.stderr, result.stderr[-2000:]

    with open(tmp_path / "table.csv", newline="") as f:
        rows = list(csv.reader(f))
    # greedy evaluations at 0 and 3 (--eval-every 3) are the closest to episodes 1, 2, 3
    assert rows[0] == [
        *("sequence", "method", "ACT(s)", "return @ ep 1", "return @ ep 2", "return @ ep 3"),
        *("greedy @ ep 0", "greedy @ ep 3"),
        *("normalised @ init", "normalised @ ep 0", "normalised @ ep 3"),
        *("IQM normalised @ ep 0", "IQM normalised @ ep 3"),
    ]
    assert [r[:2] for r in rows[1:]] == [["1", "C3F"], ["1", "DCG-transfer"]]
    for row in [r[1:] for r in rows[1:]]:
        for cell in row[1:-2]:
            match = CELL.match(cell)
            assert match, cell
            mean, lo, hi = map(float, match.groups())
            assert all(math.isfinite(v) for v in (mean, lo, hi))
            assert lo == mean == hi  # one seed: the CI collapses
        assert float(CELL.match(row[1]).group(1)) > 0  # ACT is a positive wall time
        # normalised = (greedy - stop) / (scripted - stop), the references on the evaluation's worlds
        recipe = load_recipe("c3f_navigation")
        cfg = recipe.parse_config(args)
        learner = recipe.make_learner(cfg, 1, 0, "dcg")
        refs = [reference_returns(learner.test_task, episodes=1, seed=s) for s in learner.eval_seeds]
        stop, scripted = (np.mean([r[k] for r in refs]) for k in ("stop", "scripted"))
        for greedy, score in ((row[5], row[8]), (row[6], row[9])):
            expected = (float(CELL.match(greedy).group(1)) - stop) / (scripted - stop)
            assert float(CELL.match(score).group(1)) == pytest.approx(expected, abs=2e-3)
        # one seed: the IQM over seeds is that seed's score
        for score, iqm_cell in ((row[8], row[10]), (row[9], row[11])):
            assert float(iqm_cell) == pytest.approx(float(CELL.match(score).group(1)), abs=1e-3)

    for name in ("learning_curve_seq1.png", "trajectories_seq1.png"):
        path = tmp_path / name
        assert path.read_bytes()[:8] == PNG_MAGIC
        with Image.open(path) as image:
            image.verify()


# Two recipe runs, one of them in two worker processes (25-40 s): with the slow tests, to keep the
# default run under 10 minutes.
@pytest.mark.slow
def test_seeds_in_parallel_jobs_give_the_same_table(tmp_path):
    tables = []
    for jobs in ("1", "2"):
        result = _run(*TINY, "--seeds", "0,1", "--jobs", jobs, "--outdir", str(tmp_path / jobs))
        assert result.returncode == 0, result.stderr[-3000:]
        with open(tmp_path / jobs / "table.csv", newline="") as f:
            # every column but ACT (a wall time)
            tables.append([row[:2] + row[3:] for row in csv.reader(f)])
    assert tables[0] == tables[1]


def _table_but_act(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return [row[:2] + row[3:] for row in csv.reader(f)]


# Starting a local Ray and its workers takes most of a minute on 2 cores: with the slow tests, to
# keep the default run under 10 minutes (the refusal of a dead --address stays in it).
@pytest.mark.slow
def test_the_ray_backend_gives_the_local_table(tmp_path):
    pytest.importorskip("ray")
    # Two algorithms over a population of seeds 0 and 1 and seed 2 alone: four grid jobs on a
    # local Ray of 2 CPUs.
    args = [*TINY, "--seeds", "0,1,2", "--population", "2", "--methods", "C3F,QMIX-transfer"]
    local = _run(*args, "--outdir", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr[-3000:]
    # (Ray's start-up on a loaded 2-core machine took more than 180 s once: 69 s alone.)
    ray = _run(*args, "--backend", "ray", "--jobs", "2", "--outdir", str(tmp_path / "ray"), timeout=600)
    assert ray.returncode == 0, ray.stderr[-3000:]
    assert "4 job(s), 2 at a time (ray backend)" in ray.stdout
    assert _table_but_act(tmp_path / "ray" / "table.csv") == _table_but_act(tmp_path / "local" / "table.csv")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# A cluster started apart from the recipe, as the README's two lines start one, and joined with
# --address: the head and the driver each take most of a minute to start on 2 cores.
@pytest.mark.slow
def test_the_ray_backend_joins_a_running_cluster_and_gives_the_local_table(tmp_path):
    pytest.importorskip("ray")
    port = _free_port()
    # Ray's sockets live under its temp dir, whose path must stay short (AF_UNIX paths).
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    head = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--port", str(port)]
        + ["--num-cpus", "2", "--temp-dir", temp_dir, "--include-dashboard=false", "--disable-usage-stats"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        args = [*TINY, "--seeds", "0,1", "--methods", "C3F"]
        local = _run(*args, "--outdir", str(tmp_path / "local"))
        assert local.returncode == 0, local.stderr[-3000:]
        address = f"127.0.0.1:{port}"
        cluster = _run(
            *args, "--backend", "ray", "--address", address, "--outdir", str(tmp_path / "ray"), timeout=600
        )
        assert cluster.returncode == 0, cluster.stderr[-3000:]
        assert "2 job(s)" in cluster.stdout and "(ray backend)" in cluster.stdout
        assert _table_but_act(tmp_path / "ray" / "table.csv") == _table_but_act(
            tmp_path / "local" / "table.csv"
        )
        # The jobs ran on that cluster (an embedded Ray would log under its own temp dir).
        assert list(Path(temp_dir).glob("session_*/logs/worker-*")), "no worker of the cluster ran a task"
        assert head.poll() is None, "the cluster stopped with the driver"
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # `ray start --block` stops its processes on SIGTERM
        head.wait(timeout=120)
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_a_ray_address_that_does_not_answer_is_refused_before_anything_runs(tmp_path):
    pytest.importorskip("ray")
    result = _run(
        *TINY, "--seeds", "0", "--backend", "ray", "--address", "127.0.0.1:9", "--outdir", str(tmp_path)
    )
    assert result.returncode != 0
    assert "--address '127.0.0.1:9': no Ray cluster answers there" in result.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "table.csv").exists()


# About 40 s on a 2-core Xeon: with the slow tests; a population's members equal separate runs in
# tests/meta/test_population_learner.py, in the default run.
@pytest.mark.slow
def test_a_population_job_trains_its_seeds_together(tmp_path):
    recipe = load_recipe("c3f_navigation")
    args = [*TINY, "--seeds", "3,5,7", "--population", "2", "--methods", "C3F,DCG-scratch,DCG-multitask"]
    cfg = recipe.parse_config([*args, "--outdir", str(tmp_path)])
    assert recipe.grid(cfg) == [(1, "dcg", (3, 5)), (1, "dcg", (7,))]
    result = _run(*args, "--outdir", str(tmp_path))
    assert result.returncode == 0, result.stderr[-3000:]
    assert "2 job(s)" in result.stdout
    (run,) = (tmp_path / "runs").iterdir()
    assert sorted(p.name for p in (run / "seq1" / "dcg").iterdir()) == ["population3-5", "seed7"]
    population = run / "seq1" / "dcg" / "population3-5"
    assert {"meta_train_0", "meta_train_joint", "meta_test", "scratch_test", "multitask_test"} <= {
        p.stem for p in (population / "checkpoints").glob("*.pt")
    }
    assert (population / "seed5" / "logs").is_dir()
    with open(tmp_path / "table.csv", newline="") as f:
        rows = list(csv.reader(f))[1:]
    assert [r[1] for r in rows] == ["C3F", "DCG-scratch", "DCG-multitask"]
    # each job member is that seed's member of the population, trained afresh here without the
    # recipe's folders (same seeds, same results)
    members = recipe.run_job(cfg, 1, "dcg", (3, 5))  # loads the finished runs
    fresh = PopulationMetaLearner(
        recipe.make_sequence(cfg, 1),
        recipe.make_method_algorithm(cfg, "dcg"),
        seeds=[3, 5],
        progress=False,
        **recipe._learner_settings(cfg, 1, "dcg"),
    )
    tests = recipe.METHODS["C3F"].make_protocol().run_population(fresh)
    assert [m["seed"] for m in members] == [3, 5]
    for member, test in zip(members, tests, strict=True):
        assert member["methods"]["C3F"]["eval_returns"] == test.test.eval_returns
        assert member["methods"]["C3F"]["returns"] == test.test.episode_returns


def test_methods_of_several_algorithms_and_protocols_over_two_sequences(tmp_path):
    methods = "C3F,C3F-Reptile,C3F-mean,DCG-scratch,QMIX-transfer,C3F-QMIX"
    args = [*TINY, "--seeds", "0", "--sequences", "1,2", "--methods", methods, "--outdir", str(tmp_path)]
    result = _run(*args)
    assert result.returncode == 0, result.stderr[-3000:]
    with open(tmp_path / "table.csv", newline="") as f:
        rows = {(r[0], r[1]): r for r in list(csv.reader(f))[1:]}
    labels = methods.split(",")
    assert list(rows) == [(k, m) for k in ("1", "2") for m in labels]
    for k in ("1", "2"):
        # from scratch nothing trains before the meta-test; C3F and its Reptile and mean ablations use
        # the same meta-training runs (one MetaLearner per algorithm), so their ACT is the same
        assert rows[k, "DCG-scratch"][2] == "n/a"
        assert rows[k, "C3F"][2] == rows[k, "C3F-Reptile"][2] == rows[k, "C3F-mean"][2] != "n/a"
        for label in ("QMIX-transfer", "C3F-QMIX"):
            assert CELL.match(rows[k, label][2]), rows[k, label]
        for name in (f"learning_curve_seq{k}.png", f"trajectories_seq{k}.png"):
            assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC
    # one checkpoint folder per sequence and algorithm, each with the protocols' own fine-tunings
    (run,) = (tmp_path / "runs").iterdir()
    assert sorted(p.name for p in run.iterdir()) == ["seq1", "seq2"]
    assert sorted(p.name for p in (run / "seq1").iterdir()) == ["dcg", "qmix"]
    dcg = {p.stem for p in (run / "seq1" / "dcg" / "seed0" / "checkpoints").glob("*.pt")}
    assert {"meta_train_0", "meta_test", "meta_test_reptile", "meta_test_mean", "scratch_test"} <= dcg
    assert not any(name.startswith("transfer") for name in dcg)
    qmix = {p.stem for p in (run / "seq1" / "qmix" / "seed0" / "checkpoints").glob("*.pt")}
    assert {"meta_train_0", "meta_test", "transfer_train_0", "transfer_test"} <= qmix


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--jobs", "0"], "--jobs 0; expected an int >= 1"),
        (["--population", "0"], "--population 0; expected an int >= 1"),
        (["--population", "2", "--workers", "2"], "--workers is for one MetaLearner per seed"),
        (["--backend", "dask"], "--backend 'dask'; expected one of ['local', 'ray']"),
        (["--address", "10.0.0.5:6379"], "--address '10.0.0.5:6379' is for --backend ray"),
        (["--seeds", "a,b"], "--seeds 'a,b'; expected comma-separated ints"),
        (["--seeds", "-1"], "--seeds '-1'; expected comma-separated ints >= 0"),
        (["--sequences", "5"], "--sequences '5'; expected comma-separated sequences in 1..4"),
        (["--sequences", "x"], "--sequences 'x'; expected comma-separated sequences in 1..4"),
        (["--methods", "C3F,PPO"], "--methods 'C3F,PPO'; expected 'all', 'table1' or comma-separated labels"),
        (["--fine-tune-eps-start", "1.5"], "--fine-tune-eps-start 1.5; expected a float in"),
        (["--meta-targets", "target"], "--meta-targets 'target'; expected one of ['self', 'sub-task']"),
        (["--meta-updates", "0"], "--meta-updates 0"),
        (
            ["--meta-train-episodes", "25"],
            "--meta-train-episodes 25; expected a multiple of --episodes-per-poll 10",
        ),
        (
            ["--meta-train-episodes", "10", "--meta-batch-episodes", "8"],
            "--meta-batch-episodes 8; expected at most half of --meta-train-episodes 10 for C3F",
        ),
    ],
)
def test_bad_flags_are_refused_with_the_flag_and_its_value(argv, message, capsys):
    assert message in refusal("c3f_navigation", argv, capsys)


def test_the_meta_update_flags_reach_the_learner_and_name_their_own_runs():
    recipe = load_recipe("c3f_navigation")
    base = recipe.parse_config([])
    other = recipe.parse_config(["--meta-targets", "sub-task", "--meta-updates", "5"])
    learner = recipe.make_learner(other, 1, 0, "dcg")
    assert (learner.meta_targets, learner.meta_updates) == ("sub-task", 5)
    default = recipe.make_learner(base, 1, 0, "dcg")
    assert (default.meta_targets, default.meta_updates) == ("self", 1)
    assert recipe.run_dir(other) != recipe.run_dir(base)
    assert recipe.run_dir(base).name == "4412ad3a2d"  # the default runs' folder before these flags
    compiled = recipe.parse_config(["--compile-max-plus"])
    assert recipe.run_dir(compiled) != recipe.run_dir(base)
    learner = recipe.make_learner(compiled, 1, 0, "dcg")
    assert learner.algorithm.config.compile_max_plus and learner.fine_tune_algorithm.config.compile_max_plus
    assert not recipe.make_learner(base, 1, 0, "dcg").algorithm.config.compile_max_plus
    assert not hasattr(recipe.make_learner(compiled, 1, 0, "qmix").algorithm.config, "compile_max_plus")


def test_a_population_flag_groups_the_seeds_into_jobs_and_folders(tmp_path):
    """The wiring of --population without training (the slow test above trains one)."""
    recipe = load_recipe("c3f_navigation")
    argv = [*TINY, "--seeds", "3,5,7", "--methods", "C3F,QMIX-transfer", "--outdir", str(tmp_path)]
    cfg = recipe.parse_config([*argv, "--population", "2"])
    assert recipe.grid(cfg) == [(1, "dcg", (3, 5)), (1, "qmix", (3, 5)), (1, "dcg", (7,)), (1, "qmix", (7,))]
    assert recipe.grid(recipe.parse_config(argv)) == [
        (1, a, (s,)) for s in (3, 5, 7) for a in ("dcg", "qmix")
    ]
    population = recipe.make_population(cfg, 1, (3, 5), "dcg")
    assert population.workdir == recipe.run_dir(cfg) / "seq1" / "dcg" / "population3-5"
    assert population.seeds == [3, 5]
