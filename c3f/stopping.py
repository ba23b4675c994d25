"""A clean stop on SIGTERM / SIGINT: the training loop finishes its poll, writes its checkpoint and
raises :class:`StopRequested`, so that a rerun of the same command resumes where it stopped.

A signal arriving in the middle of a poll (collection, replay, gradient steps) would leave the run
between two consistent states, and Python's default SIGINT raises ``KeyboardInterrupt`` wherever
the main thread is. :func:`stop_on_signals` replaces both handlers by one that only records the
request; :class:`~c3f.meta.SubTaskTrainer` checks it after every poll. A second signal while the
first is pending restores Python's default behaviour (an immediate ``KeyboardInterrupt`` or
termination), for a user who does not want to wait for the poll.

Examples:
    >>> with stop_on_signals():
    ...     stop_requested()
    False
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import threading
from collections.abc import Iterator

__all__ = [
    "StopRequested",
    "clear_stop",
    "install_stop_handlers",
    "request_stop",
    "requested_signal",
    "stop_on_signals",
    "stop_requested",
]

#: The signals :func:`stop_on_signals` handles.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_requested = threading.Event()
_signal_number: list[int] = []


class StopRequested(KeyboardInterrupt):
    """Training stopped at a checkpoint because a stop was requested (a ``KeyboardInterrupt``, so
    that ``except Exception`` in between does not swallow it).

    Attributes:
        signal_number: the signal that asked for it (None when :func:`request_stop` was called).
    """

    def __init__(self, message: str, signal_number: int | None = None) -> None:
        super().__init__(message)
        self.signal_number = signal_number


def request_stop(signal_number: int | None = None) -> None:
    """Asks the running training loops of this process to stop at their next checkpoint."""
    if signal_number is not None:
        _signal_number.append(signal_number)
    _requested.set()


def stop_requested() -> bool:
    return _requested.is_set()


def clear_stop() -> None:
    _requested.clear()
    _signal_number.clear()


def requested_signal() -> int | None:
    """The first signal that requested the pending stop, if any."""
    return _signal_number[0] if _signal_number else None


def install_stop_handlers(forward_to_children: bool = True) -> dict[int, object]:
    """From now on, SIGTERM and SIGINT request a clean stop (main thread only; elsewhere nothing is
    installed): what :func:`stop_on_signals` does for a block, for the rest of the process (a
    worker process, between its jobs too). Returns the previous handlers.

    With ``forward_to_children`` a stop request is passed on as SIGTERM to this process's
    multiprocessing children (e.g. a ``ProcessPoolExecutor``'s workers, which handle it with their
    own handlers; a SIGINT from a terminal reaches them by itself). A second signal while the first
    is pending restores the previous handlers and raises the signal again."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    def handle(signum, frame):
        if stop_requested():  # the second signal: do what the user's shell expects, now
            for s, handler in previous.items():
                signal.signal(s, handler)
            signal.raise_signal(signum)
            return
        request_stop(signum)
        # A Ctrl-C reaches the whole process group already; a SIGTERM only this process.
        if forward_to_children and signum == signal.SIGTERM:
            for child in multiprocessing.active_children():
                child.terminate()

    for s in STOP_SIGNALS:
        signal.signal(s, handle)
    return previous


@contextlib.contextmanager
def stop_on_signals(forward_to_children: bool = True) -> Iterator[None]:
    """Within the block, SIGTERM and SIGINT request a clean stop instead of interrupting at once
    (main thread only; elsewhere the block does nothing); see :func:`install_stop_handlers`."""
    previous = install_stop_handlers(forward_to_children)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
