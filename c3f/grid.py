"""Where a recipe's grid of jobs runs: in this process, in a pool of local processes, or as Ray tasks.

A recipe's grid is a list of independent jobs (e.g. one per sequence, algorithm and seed), each of
which checkpoints under the run directory and, run again, resumes from there (or reads its
finished result back). :func:`run_grid` runs them and returns their results in the grid's order,
whatever ran where; so the table a recipe writes from them does not depend on the backend.

* ``backend="local"``: one job after the other in this process (``processes=1``), or ``processes``
  spawned worker processes at a time;
* ``backend="ray"``: one Ray task per job (one CPU each), on an embedded local Ray of
  ``processes`` CPUs or on the cluster at ``address``. Ray retries a task whose worker or node died
  (:data:`RAY_RETRIES` times), and the retry resumes from the job's checkpoints: the nodes must
  share the run directory's file system.

A stop signal (SIGTERM / SIGINT to this process, see :mod:`c3f.stopping`) reaches every job:

* in this process and in the worker processes, each running job stops at its next checkpoint
  (the workers handle the signals as stop requests from their start, between jobs too), and a job
  that had not started when the stop came does not start;
* on Ray, the same: the driver sets a flag (a Ray actor on its node) that every task watches
  and that a queued task reads before it starts; a task still running :data:`RAY_STOP_WAIT_S`
  later is killed (it keeps its last checkpoint, as after a lost worker).

Either way the same command resumes.

Examples:
    >>> run_grid(pow, [(2, 3), (3, 2)])
    [8, 9]
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, NamedTuple, TypeVar

from c3f.console import quiet_third_party_logs
from c3f.stopping import (
    StopRequested,
    clear_stop,
    install_stop_handlers,
    request_stop,
    requested_signal,
    stop_on_signals,
    stop_requested,
)

__all__ = [
    "BACKENDS",
    "RAY_RETRIES",
    "RAY_STOP_WAIT_S",
    "check_ray_address",
    "exit_cleanly_on_stop",
    "run_grid",
]

T = TypeVar("T")

#: Where a grid's jobs run (the recipes' ``--backend``).
BACKENDS = ("local", "ray")
#: Ray retries a task whose worker died this often (each retry resumes from the checkpoints).
RAY_RETRIES = 3
#: Seconds a stopped grid waits for its Ray tasks to reach their next checkpoint before it cancels
#: the rest (a poll of a paper-scale job takes seconds to a minute).
RAY_STOP_WAIT_S = 300.0


def run_grid(
    job: Callable[..., T],
    jobs: Sequence[tuple],
    *,
    processes: int = 1,
    backend: str = "local",
    address: str = "",
) -> list[T]:
    """``job(*args)`` for every ``args`` of ``jobs``; the results in the order of ``jobs``.

    Args:
        job: a module-level function (it is pickled by reference into worker processes, by value
            into Ray tasks); it should checkpoint and resume, and handle a stop request
            (:func:`c3f.stopping.stop_requested`) by raising :class:`~c3f.stopping.StopRequested`.
        jobs: each job's positional arguments.
        processes: local worker processes at a time, or the CPUs of the embedded local Ray.
        backend: one of :data:`BACKENDS`.
        address: ``backend="ray"``: the cluster to join (``host:port``, ``ray://host:port`` or
            ``auto``); empty: start a local Ray.

    Raises:
        ValueError: a bad ``processes``, ``backend`` or an ``address`` without Ray.
        SystemExit: ``address`` does not answer (:func:`check_ray_address`; nothing has run), or
            Ray is not installed.
        StopRequested: a stop signal arrived; every job stopped at a checkpoint (on Ray, or was
            killed :data:`RAY_STOP_WAIT_S` later, keeping its last one).
    """
    if not isinstance(processes, int) or isinstance(processes, bool) or processes < 1:
        raise ValueError(f"processes={processes!r}; expected an int >= 1")
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r}; expected one of {list(BACKENDS)}")
    if address and backend != "ray":
        raise ValueError(f"address={address!r} is for backend='ray'; got backend={backend!r}")
    jobs = [tuple(args) for args in jobs]
    if backend == "ray":
        return _run_on_ray(job, jobs, processes, address)
    if processes == 1 or len(jobs) <= 1:
        return [job(*args) for args in jobs]
    context = multiprocessing.get_context("spawn")  # fork would copy torch's threads and locks
    with ProcessPoolExecutor(
        max_workers=min(processes, len(jobs)), mp_context=context, initializer=_init_worker
    ) as pool:
        return list(pool.map(run_job_in_worker, [job] * len(jobs), *zip(*jobs, strict=True)))


def _init_worker() -> None:
    """A pool worker handles the stop signals as stop requests for its whole life: a worker between
    two jobs that died of the main process's forwarded SIGTERM would break the pool, and the pool
    would then kill the busy workers with a second one, before their checkpoints."""
    quiet_third_party_logs()
    install_stop_handlers(forward_to_children=False)


def run_job_in_worker(job: Callable[..., T], *args: Any, stop_flag: Any = None) -> T:
    """``job(*args)`` in a worker process or Ray task, which handles the stop signals on its own;
    not started when a stop was requested before (the pool hands jobs to its workers ahead of
    time). In a Ray task (``stop_flag``: the driver's :class:`_StopFlag` actor) a thread watches the
    flag and requests the stop in this process when the driver sets it; a stopped job returns a
    :class:`_Stopped` (Ray takes a ``KeyboardInterrupt`` for a cancelled task). (Ray titles a
    task's process after this function.)"""
    quiet_third_party_logs()
    with stop_on_signals(forward_to_children=False):
        if stop_flag is None:
            return _start(job, args)
        clear_stop()  # a Ray worker process runs one task after another
        import ray

        if ray.get(stop_flag.is_set.remote()):  # queued behind busy CPUs when the stop came
            return _Stopped("not started: a stop had been requested")
        watching = _watch(stop_flag)
        try:
            return _start(job, args)
        except StopRequested as stop:
            return _Stopped(str(stop))
        finally:
            watching.set()


def _start(job: Callable[..., T], args: tuple) -> T:
    if stop_requested():
        raise StopRequested("not started: a stop had been requested", requested_signal())
    return job(*args)


class _StopFlag:
    """A Ray actor: the driver sets it on a stop; every task of the grid watches it."""

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set


class _Stopped(NamedTuple):
    """What a Ray task returns when its job stopped at a checkpoint (the job's stop message)."""

    message: str


def _watch(stop_flag: Any, every_s: float = 1.0) -> threading.Event:
    """A daemon thread that requests a stop in this process once ``stop_flag`` is set; ends when
    the returned event is set (the task's end)."""
    import ray

    done = threading.Event()

    def watch() -> None:
        while not done.wait(every_s):
            try:
                if ray.get(stop_flag.is_set.remote(), timeout=30):
                    request_stop(signal.SIGTERM)
                    return
            except Exception:  # noqa: BLE001 -- unreachable for now (a restarting actor): ask again
                continue

    threading.Thread(target=watch, name="c3f-stop-flag", daemon=True).start()
    return done


def check_ray_address(address: str, timeout_s: float = 5.0) -> None:
    """Raises SystemExit naming ``--address`` unless something answers there (before Ray is started,
    so nothing is lost). "auto" is left to Ray, which looks for a cluster on this machine."""
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise SystemExit(
            f"--address {address!r}; expected host:port (e.g. 10.0.0.5:6379), ray://host:port or auto"
        )
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as error:
        raise SystemExit(
            f"--address {address!r}: no Ray cluster answers there ({error}); start one with "
            "`ray start --head --port=6379`, or leave --address out for a local Ray"
        ) from None


def _run_on_ray(job: Callable[..., T], jobs: list[tuple], processes: int, address: str) -> list[T]:
    """Every job as a Ray task (one CPU each). A task whose worker dies is retried by Ray and resumes
    from the job's checkpoints. On a stop signal the driver sets the grid's stop flag, which every
    task watches: each running job stops at its next checkpoint, as in a local worker; a task still
    running :data:`RAY_STOP_WAIT_S` later is cancelled (Ray interrupts it where it is; it keeps its
    last checkpoint)."""
    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError:
        raise SystemExit("--backend ray needs Ray: pip install 'c3f[ray]'") from None
    if address:
        check_ray_address(address)
    # ray.init installs its own SIGTERM handler (it aborts the driver): the one from before, again
    # (so that a second signal during the stop does what it does without Ray, and the outputs after
    # the grid are written under the caller's handler).
    before = signal.getsignal(signal.SIGTERM)
    if address:
        ray.init(address=address, log_to_driver=True)
    else:
        ray.init(num_cpus=processes, include_dashboard=False, object_store_memory=256 * 2**20)
    signal.signal(signal.SIGTERM, before)
    try:
        with stop_on_signals(forward_to_children=False):
            # on the driver's node, which is there as long as the grid (a lost worker node must
            # not take the flag with it); restarted by Ray if its process dies
            stop_flag = (
                ray.remote(num_cpus=0, max_restarts=-1)(_StopFlag)
                .options(
                    scheduling_strategy=NodeAffinitySchedulingStrategy(
                        ray.get_runtime_context().get_node_id(), soft=False
                    )
                )
                .remote()
            )
            task = ray.remote(num_cpus=1, max_retries=RAY_RETRIES)(run_job_in_worker)
            refs = [task.remote(job, *args, stop_flag=stop_flag) for args in jobs]
            pending = list(refs)
            while pending and not stop_requested():
                _, pending = ray.wait(pending, num_returns=len(pending), timeout=1.0)
            if pending:  # stopped: every task to its next checkpoint, then the laggards cancelled
                deadline = time.monotonic() + RAY_STOP_WAIT_S
                while pending and time.monotonic() < deadline:  # short waits: a second signal acts
                    stop_flag.set.remote()  # again each time: a restarted actor starts unset
                    _, pending = ray.wait(pending, num_returns=len(pending), timeout=1.0)
                for ref in pending:
                    # force: a task's own stop handler takes Ray's soft cancel (a SIGINT) for a stop
                    ray.cancel(ref, force=True)
            done = [ref for ref in refs if ref not in pending]
            results = ray.get(done)
            stopped = [r.message for r in results if isinstance(r, _Stopped)]
            if pending or stopped:
                message = "stopped the Ray tasks at their checkpoints: " + (
                    "; ".join(stopped) or "none reached one"
                )
                if pending:
                    message += f"; {len(pending)} cancelled, at their last checkpoint"
                raise StopRequested(message, requested_signal())
            return results
    finally:
        ray.shutdown()
        signal.signal(signal.SIGTERM, before)


@contextlib.contextmanager
def exit_cleanly_on_stop() -> Iterator[None]:
    """A recipe's ``main`` around its grid and outputs: within the block SIGTERM / SIGINT ask every
    job to stop at its next checkpoint (:func:`c3f.stopping.stop_on_signals`); a stop ends the
    process with exit code 128 + the signal and a line on stderr saying that the same command
    resumes. A stop asked for once the jobs have ended lets the block finish (the outputs: a table
    or a figure cut off halfway is no clean stop) and then exits the same way."""
    try:
        with stop_on_signals():
            yield
    except (StopRequested, BrokenProcessPool) as stop:
        if not isinstance(stop, StopRequested) and not stop_requested():
            raise  # a worker died on its own
        print(f"stopped cleanly: {stop}; the same command resumes from the checkpoints", file=sys.stderr)
        raise SystemExit(128 + (requested_signal() or signal.SIGINT)) from None
    if stop_requested():
        print("stopped cleanly: the runs had ended and the outputs are written", file=sys.stderr)
        raise SystemExit(128 + (requested_signal() or signal.SIGINT))
