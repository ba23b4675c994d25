"""``c3f.grid``: the jobs' results in the grid's order on every backend, bad arguments, and the clean
exit of a recipe's main on a stop."""

import os
import signal

import pytest

from c3f.grid import check_ray_address, exit_cleanly_on_stop, run_grid
from c3f.stopping import StopRequested, clear_stop, request_stop, stop_requested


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
    assert run_grid(pow, JOBS, processes=2, backend="ray") == [2**k for k in range(7)]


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
