"""Stops and kills anywhere: the recipe (tiny config) killed and restarted ends with the table and
parameters of an uninterrupted run; SIGTERM / SIGINT stop it cleanly at a checkpoint first."""

from __future__ import annotations

import contextlib
import csv
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from c3f.algorithms import DCG, DCGConfig
from c3f.checkpoint import read_checkpoint
from c3f.envs import make_task
from c3f.meta import SubTaskTrainer, TrainerConfig
from c3f.stopping import StopRequested, clear_stop, request_stop, stop_on_signals, stop_requested
from c3f.testing import params_equal

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "examples" / "c3f_navigation.py"
SMALL = [
    *("--methods", "C3F,DCG-transfer", "--seeds", "0", "--meta-train-episodes", "8"),
    *("--meta-test-episodes", "6", "--eval-every", "3", "--max-steps", "5", "--hidden-size", "8"),
    *("--batch-episodes", "2", "--meta-batch-episodes", "2", "--episodes-per-poll", "1"),
    *("--updates-per-episode", "1", "--bootstrap-resamples", "200", "--checkpoint-every", "1"),
]


@pytest.fixture(autouse=True)
def _no_pending_stop():
    clear_stop()
    yield
    clear_stop()


# -- in-process --------------------------------------------------------------------------------------
def _trainer(path, episodes):
    task = make_task("navigation", "I").replace_config(max_steps=6)
    algorithm = DCG(DCGConfig(hidden_size=8, eps_anneal_steps=50))
    config = TrainerConfig(batch_episodes=2, buffer_episodes=6, target_update_episodes=3)
    stop_at = {"episode": None}

    def on_episode(episode, row):
        if episode == stop_at["episode"]:
            request_stop()

    trainer = SubTaskTrainer(
        task,
        algorithm,
        config,
        episodes=episodes,
        seed=4,
        checkpoint_path=path,
        checkpoint_every=50,
        on_episode=on_episode,
    )
    return trainer, stop_at


def test_a_requested_stop_ends_the_poll_writes_a_checkpoint_and_resumes_bit_identically(tmp_path):
    path = tmp_path / "run.pt"
    full = _trainer(None, 8)[0].run()
    trainer, stop_at = _trainer(path, 8)
    stop_at["episode"] = 2  # requested after episode 3; the next poll (episode 4) still completes
    with pytest.raises(StopRequested, match=r"stopped after episode 4 of 8 \(checkpoint .*run\.pt"):
        trainer.run()
    assert read_checkpoint(path)["episode"] == 4  # checkpoint_every=50: written because of the stop
    clear_stop()
    resumed = _trainer(path, 8)[0].run()
    assert params_equal(resumed.params, full.params)
    assert resumed.episode_returns == full.episode_returns


def test_signals_request_a_stop_and_a_second_one_interrupts_at_once():
    # Python's own SIGINT handler before the block (another test or library may have changed it)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
        with stop_on_signals():
            signal.raise_signal(signal.SIGTERM)
            assert stop_requested()  # nothing raised: the training loop decides where to stop
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signal.SIGINT)  # the second: the previous handler's, now
        assert {s: signal.getsignal(s) for s in before} == before
    finally:
        signal.signal(signal.SIGINT, outer)


def test_a_stop_asked_for_while_the_outputs_are_written_waits_for_them(tmp_path, monkeypatch):
    """The runs have ended when SIGTERM arrives (the race a signal at a random point can hit): the
    table and the figures are still written whole, and the exit says it was stopped."""
    from recipe_modules import load_recipe

    recipe = load_recipe("c3f_navigation")
    write_table = recipe.write_table

    def signalled_write_table(*args, **kwargs):
        signal.raise_signal(signal.SIGTERM)
        return write_table(*args, **kwargs)

    def outside_the_recipes_handler(signum, frame):
        raise AssertionError("SIGTERM reached the handler from before the recipe's stop block")

    monkeypatch.setattr(recipe, "write_table", signalled_write_table)
    threads, before = torch.get_num_threads(), signal.signal(signal.SIGTERM, outside_the_recipes_handler)
    try:
        with pytest.raises(SystemExit) as stopped:
            recipe.main([*SMALL, "--outdir", str(tmp_path)])
    finally:
        torch.set_num_threads(threads)
        signal.signal(signal.SIGTERM, before)
    assert stopped.value.code == 128 + signal.SIGTERM
    assert _table(tmp_path)[1][:2] == ["1", "C3F"]
    for name in ("learning_curve_seq1.png", "trajectories_seq1.png"):
        assert (tmp_path / name).stat().st_size > 0, name


# -- the recipe in subprocesses ---------------------------------------------------------------------
def _start(outdir: Path, *flags: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, str(RECIPE), *SMALL, *flags, "--outdir", str(outdir)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _table(outdir: Path) -> list[list[str]]:
    with open(outdir / "table.csv", newline="") as f:
        rows = list(csv.reader(f))
    act = rows[0].index("ACT(s)")  # wall time: the one column that may differ
    return [row[:act] + row[act + 1 :] for row in rows]


def _final_params(outdir: Path) -> dict[str, dict]:
    files = sorted((outdir / "runs").rglob("checkpoints/*.pt"))
    return {str(f.relative_to(outdir)): read_checkpoint(f) for f in files}


def _same_runs(a: Path, b: Path) -> None:
    assert _table(a) == _table(b)
    pa, pb = _final_params(a), _final_params(b)
    assert sorted(pa) == sorted(pb)
    for name in pa:
        for key in ("params", "eval_params"):
            if key in pa[name]:
                left, right = pa[name][key], pb[name][key]
                left = left if isinstance(left, list) else [left]
                right = right if isinstance(right, list) else [right]
                for x, y in zip(left, right, strict=True):
                    assert params_equal(_td(x), _td(y)), (name, key)


def _td(d):
    from tensordict import TensorDict

    return TensorDict(d)


def _wait_for_a_checkpoint(outdir: Path, proc: subprocess.Popen, timeout=180) -> None:
    """Until this process has written a checkpoint: it is past its imports and training."""
    since = time.time()
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        if any(f.stat().st_mtime >= since for f in (outdir / "runs").rglob("checkpoints/*.pt")):
            return
        time.sleep(0.05)
    raise AssertionError(f"no checkpoint appeared (exit {proc.poll()})")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    outdir = tmp_path_factory.mktemp("uninterrupted")
    proc = _start(outdir)
    start = time.monotonic()
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    return outdir, time.monotonic() - start


@pytest.mark.parametrize(
    ("sig", "flags"),
    [
        (signal.SIGTERM, ()),
        pytest.param(signal.SIGINT, (), marks=pytest.mark.slow),
        # Ray's driver: ray.init's own SIGTERM handler would abort it (exit -6)
        pytest.param(signal.SIGTERM, ("--backend", "ray"), marks=pytest.mark.slow, id="SIGTERM-ray"),
    ],
)
def test_sigterm_and_sigint_stop_cleanly_and_the_rerun_gives_the_uninterrupted_result(
    tmp_path, uninterrupted, sig, flags
):
    if flags:
        pytest.importorskip("ray")
    proc = _start(tmp_path, *flags)
    _wait_for_a_checkpoint(tmp_path, proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err[-3000:]
    assert "stopped cleanly" in err and "resumes" in err
    assert "Traceback" not in err
    if flags:  # the Ray task stopped at its checkpoint too, as a local run does
        assert "stopped the Ray tasks at their checkpoints: stopped after episode" in err, err[-3000:]
    rerun = _start(tmp_path, *flags)
    out, err = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, err[-3000:]
    _same_runs(tmp_path, uninterrupted[0])


@pytest.mark.slow
def test_sigkill_at_five_random_points_then_a_restart_each_time_gives_the_uninterrupted_result(
    tmp_path, uninterrupted
):
    outdir, seconds = uninterrupted
    rng = random.Random(20261216)
    points = []
    for _ in range(5):
        proc = _start(tmp_path)
        # past the imports and one new checkpoint, then a random point in a fifth of a full run's
        # time: each restart resumes and gets a little further
        _wait_for_a_checkpoint(tmp_path, proc)
        points.append(rng.uniform(0.0, 0.2 * seconds))
        time.sleep(points[-1])
        assert proc.poll() is None, f"the run finished before kill {len(points)} (points {points})"
        proc.kill()
        proc.communicate()
        assert proc.returncode == -signal.SIGKILL
    final = _start(tmp_path)
    out, err = final.communicate(timeout=300)
    assert final.returncode == 0, err[-3000:]
    _same_runs(tmp_path, outdir)


@pytest.mark.slow
def test_sigterm_and_sigint_at_five_random_points_each_stop_cleanly_and_end_identical(
    tmp_path, uninterrupted
):
    outdir, seconds = uninterrupted
    rng = random.Random(16122026)
    for i in range(5):
        sig = (signal.SIGTERM, signal.SIGINT)[i % 2]
        proc = _start(tmp_path)
        _wait_for_a_checkpoint(tmp_path, proc)  # a signal before the handlers exist is no clean stop
        time.sleep(rng.uniform(0.0, 0.2 * seconds))
        assert proc.poll() is None, f"the run finished before stop {i + 1}"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 128 + sig and "stopped cleanly" in err, err[-3000:]
    final = _start(tmp_path)
    out, err = final.communicate(timeout=300)
    assert final.returncode == 0, err[-3000:]
    _same_runs(tmp_path, outdir)


# -- a lost Ray worker --------------------------------------------------------------------------------
def _ray_task_pids() -> list[int]:
    """The processes running a grid job as a Ray task (Ray titles them after the task)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if (proc / "cmdline").read_bytes().startswith(b"ray::run_job_in_worker"):
                    pids.append(int(proc.name))
            except OSError:
                pass
    return pids


@pytest.mark.slow
def test_a_ray_worker_killed_mid_job_is_retried_resumes_and_gives_the_uninterrupted_result(
    tmp_path, uninterrupted
):
    pytest.importorskip("ray")
    proc = _start(tmp_path, "--backend", "ray")
    _wait_for_a_checkpoint(tmp_path, proc)
    pids = _ray_task_pids()
    assert pids, "no Ray task process found"
    for pid in pids:
        os.kill(pid, signal.SIGKILL)  # as a node that vanishes: no stop, no last checkpoint
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    _same_runs(tmp_path, uninterrupted[0])


def _wait_for_a_finished_sub_task_run(outdir: Path, proc: subprocess.Popen, timeout=300) -> Path:
    """Until the first meta-training run's checkpoint holds its last episode (the job goes on with
    the next sub-task); returns that file."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        for path in (outdir / "runs").rglob("checkpoints/meta_train_1.pt"):
            return path.with_name("meta_train_0.pt")  # the second run starts once the first has ended
        time.sleep(0.05)
    raise AssertionError(f"no meta-training run finished while the job ran (exit {proc.poll()})")


@pytest.mark.slow
def test_a_lost_node_of_a_ray_cluster_is_replaced_and_its_job_resumes_with_the_uninterrupted_result(
    tmp_path, uninterrupted
):
    """A multi-node cluster on this machine (``ray.cluster_utils.Cluster``: a head without CPUs and
    one worker node, each its own raylet): the recipe joins it with ``--address`` and its job runs
    on the worker node. That node is lost mid-job (its raylet removed, the task's process killed:
    no last checkpoint) and another one joins: Ray retries the task there (a second task process
    logs to the driver), it resumes from the job's checkpoints (the nodes share this machine's disk,
    as a cluster's nodes share a file system), and the result is the uninterrupted run's."""
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cluster = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 0, "include_dashboard": False},
        enable_token_auth=False,
    )
    proc = None
    try:
        first = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        proc = _start(tmp_path, "--backend", "ray", "--address", cluster.address)
        finished = _wait_for_a_finished_sub_task_run(tmp_path, proc)
        written = finished.stat().st_mtime_ns
        pids = _ray_task_pids()
        assert pids and proc.poll() is None, "the job ended before its node could be lost"
        cluster.remove_node(first, allow_graceful=False)
        for pid in pids:  # the raylet's end does not stop its workers at once
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        cluster.add_node(num_cpus=1)
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
        task_processes = set(re.findall(r"run_job_in_worker pid=(\d+)", out + err))
        assert len(task_processes) >= 2, f"no retried task logged: {sorted(task_processes)}"
        _same_runs(tmp_path, uninterrupted[0])
        # resumed, not rerun: the first sub-task's run, finished before the loss, was not trained again
        assert finished.stat().st_mtime_ns == written
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate()
        cluster.shutdown()
