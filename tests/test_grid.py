"""``c3f.grid``: the jobs' results in the grid's order on every backend, bad arguments, and the clean
exit of a recipe's main on a stop."""

import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from c3f.grid import check_ray_address, exit_cleanly_on_stop, run_grid
from c3f.stopping import (
    StopRequested,
    clear_stop,
    request_stop,
    requested_signal,
    stop_on_signals,
    stop_requested,
)


@pytest.fixture(autouse=True)
def _no_pending_stop():
    clear_stop()
    yield
    clear_stop()


JOBS = [(2, k) for k in range(7)]


def test_one_process_runs_the_jobs_here_in_order():
    assert run_grid(pow, JOBS) == [2**k for k in range(7)]
    assert run_grid(os.getpid, [(), ()]) == [os.getpid()] * 2


def test_worker_processes_give_the_results_in_the_grids_order():
    # more jobs than processes, so the pool hands them out as workers free up
    assert run_grid(pow, JOBS, processes=2) == [2**k for k in range(7)]
    pids = run_grid(os.getpid, [()] * 4, processes=2)
    assert os.getpid() not in pids and 1 <= len(set(pids)) <= 2


@pytest.mark.slow
def test_ray_tasks_give_the_results_in_the_grids_order():
    pytest.importorskip("ray")
    with stop_on_signals():
        handler = signal.getsignal(signal.SIGTERM)
        assert run_grid(pow, JOBS, processes=2, backend="ray") == [2**k for k in range(7)]
        # ray.init's own SIGTERM handler (it aborts the driver) is gone with the grid
        assert signal.getsignal(signal.SIGTERM) is handler


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"processes": 0}, "processes=0; expected an int >= 1"),
        ({"processes": 1.5}, "processes=1.5; expected an int >= 1"),
        ({"backend": "slurm"}, "backend='slurm'; expected one of ['local', 'ray']"),
        ({"address": "10.0.0.5:6379"}, "address='10.0.0.5:6379' is for backend='ray'; got backend='local'"),
    ],
)
def test_bad_arguments_are_refused_before_anything_runs(kwargs, message):
    ran = []
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(")):
        run_grid(ran.append, [(1,)], **kwargs)
    assert ran == []


@pytest.mark.parametrize(
    ("address", "message"),
    [
        ("nowhere", "--address 'nowhere'; expected host:port"),
        ("127.0.0.1:1", "--address '127.0.0.1:1': no Ray cluster answers there"),
    ],
)
def test_a_ray_address_that_is_malformed_or_silent_is_refused(address, message):
    with pytest.raises(SystemExit, match=message):
        check_ray_address(address, timeout_s=1.0)


def test_no_stop_leaves_the_block_as_it_is():
    with exit_cleanly_on_stop():
        done = True
    assert done and not stop_requested()


def test_a_stop_inside_a_job_exits_with_128_plus_the_signal(capsys):
    with pytest.raises(SystemExit) as stopped, exit_cleanly_on_stop():
        request_stop(signal.SIGTERM)
        raise StopRequested("stopped after episode 4 of 8", signal.SIGTERM)
    assert stopped.value.code == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert "stopped cleanly: stopped after episode 4 of 8; the same command resumes" in err


def test_a_signal_after_the_jobs_lets_the_outputs_finish_then_exits(capsys):
    written = []
    with pytest.raises(SystemExit) as stopped, exit_cleanly_on_stop():
        signal.raise_signal(signal.SIGINT)  # recorded by the block's handler, not raised
        written.append("table")
    assert written == ["table"]
    assert stopped.value.code == 128 + signal.SIGINT
    assert "the runs had ended and the outputs are written" in capsys.readouterr().err


def test_an_error_that_is_no_stop_passes_through():
    with pytest.raises(ValueError, match="no stop"), exit_cleanly_on_stop():
        raise ValueError("no stop")


# -- a stop while worker processes run the jobs ----------------------------------------------------
# Jobs of the pool's workers (module-level: pickled by reference, this module imported there).
def _short_job(folder: str, name: str) -> str:
    (Path(folder) / f"{name}.done").touch()
    return name


def _job_until_stopped(folder: str, name: str) -> str:
    """A training loop's stop: polls until a stop is requested, then ends at its 'checkpoint'."""
    (Path(folder) / f"{name}.started").touch()
    deadline = time.monotonic() + 60
    while not stop_requested():
        assert time.monotonic() < deadline, "no stop reached the job"
        time.sleep(0.02)
    (Path(folder) / f"{name}.stopped").touch()
    raise StopRequested(f"{name} stopped at its checkpoint", requested_signal())


def _sigterm_once(folder: Path, *names: str) -> threading.Timer:
    """SIGTERM to this process once ``folder`` holds every file of ``names``."""

    def wait_then_signal():
        deadline = time.monotonic() + 120
        while not all((folder / n).exists() for n in names) and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=wait_then_signal, daemon=True)
    thread.start()
    return thread


def test_a_stop_reaches_the_busy_worker_past_an_idle_one(tmp_path):
    """The short job's worker is idle when SIGTERM comes (forwarded to both workers): it must not
    die of it (which would break the pool, whose clean-up kills the busy worker at once)."""
    folder = str(tmp_path)
    signaller = _sigterm_once(tmp_path, "short.done", "long.started")
    with pytest.raises(StopRequested, match="long stopped at its checkpoint"), stop_on_signals():
        run_grid(_dispatch, [("short", folder, "short"), ("long", folder, "long")], processes=2)
    signaller.join()
    assert (tmp_path / "long.stopped").exists()


def test_a_job_handed_out_before_the_stop_does_not_start(tmp_path):
    """Both workers busy, a third job queued for them (the pool hands out jobs ahead of time)."""
    folder = str(tmp_path)
    signaller = _sigterm_once(tmp_path, "a.started", "b.started")
    with pytest.raises(StopRequested), stop_on_signals():
        run_grid(
            _dispatch, [("long", folder, "a"), ("long", folder, "b"), ("short", folder, "late")], processes=2
        )
    signaller.join()
    assert (tmp_path / "a.stopped").exists() and (tmp_path / "b.stopped").exists()
    assert not (tmp_path / "late.done").exists()


def _dispatch(kind: str, folder: str, name: str) -> str:
    return (_short_job if kind == "short" else _job_until_stopped)(folder, name)


@pytest.mark.slow
def test_a_stop_on_ray_lets_every_task_reach_its_checkpoint(tmp_path):
    ray = pytest.importorskip("ray")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the jobs, into Ray's workers
    folder = str(tmp_path)
    signaller = _sigterm_once(tmp_path, "a.started", "b.started")
    jobs = [("long", folder, "a"), ("long", folder, "b"), ("short", folder, "late")]  # 2 CPUs
    with pytest.raises(StopRequested) as stopped, stop_on_signals():
        run_grid(_dispatch, jobs, processes=2, backend="ray")
    signaller.join()
    assert (tmp_path / "a.stopped").exists() and (tmp_path / "b.stopped").exists()
    assert not (tmp_path / "late.done").exists()  # queued behind a and b: not started
    message = str(stopped.value)
    assert "a stopped at its checkpoint" in message and "b stopped at its checkpoint" in message
    assert "not started" in message and "cancelled" not in message


def _job_that_ignores_stops(folder: str, name: str) -> str:
    (Path(folder) / f"{name}.started").touch()
    time.sleep(120)
    (Path(folder) / f"{name}.done").touch()
    return name


@pytest.mark.slow
def test_a_ray_task_that_does_not_stop_is_killed_after_the_wait(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    import c3f.grid

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    monkeypatch.setattr(c3f.grid, "RAY_STOP_WAIT_S", 3.0)
    signaller = _sigterm_once(tmp_path, "slow.started")
    start = time.monotonic()
    with pytest.raises(StopRequested, match="none reached one; 1 cancelled"), stop_on_signals():
        run_grid(_job_that_ignores_stops, [(str(tmp_path), "slow")], processes=1, backend="ray")
    signaller.join()
    assert time.monotonic() - start < 100 and not (tmp_path / "slow.done").exists()
