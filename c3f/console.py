"""What a long run shows on the console: a progress display per phase, and third-party logs kept
to what needs the user's attention.

A phase's progress is a tqdm bar on a terminal and, when stderr is not one (a log file, a CI job,
``nohup``), one plain line every ``log_every`` episodes and at the end, so that a log shows how
far a run got. :func:`quiet_third_party_logs` is for main jobs: TorchRL logs an INFO line each
time a replay buffer's storage is allocated, once per training run, which floods a recipe's log.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from typing import Any, TextIO

#: The loggers :func:`quiet_third_party_logs` lowers, and the environment variable that overrides
#: each one's level (TorchRL reads ``RL_LOGGING_LEVEL`` itself at import).
THIRD_PARTY_LOGGERS = {"torchrl": "RL_LOGGING_LEVEL"}


def quiet_third_party_logs(level: str = "WARNING") -> None:
    """Sets the third-party loggers of :data:`THIRD_PARTY_LOGGERS` to ``level`` (a logging level
    name), except those whose environment variable the user set (``RL_LOGGING_LEVEL=INFO`` brings
    TorchRL's INFO lines back). The variable is set too, so worker processes started afterwards
    (which import TorchRL afresh) are as quiet."""
    for name, variable in THIRD_PARTY_LOGGERS.items():
        if variable in os.environ:
            continue
        os.environ[variable] = level
        logger = logging.getLogger(name)
        logger.setLevel(level)
        for handler in logger.handlers:
            handler.setLevel(level)


class LogProgress:
    """A progress display for output that is not a terminal: one line per ``every`` steps, and the
    last one, as ``"<desc>: <n>/<total> (<percent>) <elapsed> s <postfix>"``.

    It has the part of tqdm's interface the trainers use (``n``, ``update``, ``set_postfix``,
    ``set_postfix_str``, a context manager), so either can be passed where a bar is expected.

    Examples:
        >>> import io
        >>> out = io.StringIO()
        >>> with LogProgress("fine-tune IV", total=4, every=2, file=out, clock=lambda: 0.0) as bar:
        ...     for _ in range(4):
        ...         bar.update(1)
        ...         bar.set_postfix({"return": "1.50"})
        >>> print(out.getvalue(), end="")
        fine-tune IV: 2/4 (50%) 0 s return=1.50
        fine-tune IV: 4/4 (100%) 0 s return=1.50
    """

    def __init__(
        self,
        desc: str,
        total: int,
        every: int,
        file: TextIO | None = None,
        clock: Any = time.perf_counter,
    ) -> None:
        if not isinstance(every, int) or isinstance(every, bool) or every < 1:
            raise ValueError(f"every={every!r}; expected an int >= 1")
        self.desc, self.total, self.every = desc, total, every
        self.n = 0
        self._file, self._clock = file, clock
        self._start = clock()
        self._postfix = ""
        self._printed_at = 0

    def update(self, n: int = 1) -> None:
        """Advances by ``n``; prints a line when a multiple of ``every`` (or the total) is crossed."""
        before, self.n = self.n, self.n + n
        if n > 0 and (self.n // self.every > before // self.every or self.n >= self.total):
            self._print()

    def set_postfix(self, values: dict[str, Any], refresh: bool = False) -> None:
        """Shown after the count in the next line, as ``key=value`` pairs."""
        self._postfix = " ".join(f"{k}={v}" for k, v in values.items())

    def set_postfix_str(self, text: str, refresh: bool = False) -> None:
        self._postfix = text

    def _print(self) -> None:
        if self._printed_at == self.n:
            return
        self._printed_at = self.n
        percent = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        line = f"{self.desc}: {self.n}/{self.total}{percent} {self._clock() - self._start:.0f} s"
        print(f"{line} {self._postfix}".rstrip(), file=self._file or sys.stderr, flush=True)

    def close(self) -> None:
        pass

    def __enter__(self) -> LogProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def progress_bar(desc: str, total: int, enabled: bool | None = None, log_lines: int = 10):
    """A progress display for a phase of ``total`` steps.

    ``enabled=None``: a tqdm bar when stderr is a terminal, else a :class:`LogProgress` with about
    ``log_lines`` lines over the phase; ``True``: a tqdm bar always; ``False``: nothing shown.
    """
    from tqdm import tqdm

    if enabled is False:
        return tqdm(total=total, desc=desc, disable=True)
    if enabled is None and not sys.stderr.isatty():
        return LogProgress(desc, total, every=max(1, -(-total // log_lines)))
    return tqdm(total=total, desc=desc)
