"""c3f.console: progress lines off a terminal, and third-party logs kept quiet."""

import io
import logging
import os

import pytest

from c3f.console import LogProgress, progress_bar, quiet_third_party_logs


def _lines(total, every, steps):
    out = io.StringIO()
    with LogProgress("phase", total=total, every=every, file=out, clock=lambda: 0.0) as bar:
        for n in steps:
            bar.update(n)
    return [line.split(" ")[1] for line in out.getvalue().splitlines()]


def test_a_line_each_time_a_multiple_of_every_is_crossed_and_at_the_end():
    assert _lines(10, 3, [1] * 10) == ["3/10", "6/10", "9/10", "10/10"]
    # jumps (a finished run loaded at once) print once, and the end is never printed twice
    assert _lines(10, 3, [7, 3, 0]) == ["7/10", "10/10"]
    assert _lines(4, 2, [1, 1, 1, 1]) == ["2/4", "4/4"]


@pytest.mark.parametrize("every", [0, -1, 1.5, True])
def test_bad_every_raises_naming_it(every):
    with pytest.raises(ValueError, match=r"every=.*expected an int >= 1"):
        LogProgress("phase", total=3, every=every)


def test_progress_bar_picks_lines_off_a_terminal_and_nothing_when_disabled(capsys):
    bar = progress_bar("phase", 20, None)  # capsys's stderr is no terminal
    assert isinstance(bar, LogProgress) and bar.every == 2
    with progress_bar("quiet", 5, False) as off:
        off.update(5)
    assert "quiet" not in capsys.readouterr().err


def test_quiet_third_party_logs_lowers_torchrl_unless_the_user_set_its_level(monkeypatch):
    logger = logging.getLogger("torchrl")
    monkeypatch.setattr(logger, "level", logging.INFO)
    for handler in logger.handlers:
        monkeypatch.setattr(handler, "level", handler.level)
    monkeypatch.delenv("RL_LOGGING_LEVEL", raising=False)
    quiet_third_party_logs()
    assert not logger.isEnabledFor(logging.INFO) and logger.isEnabledFor(logging.WARNING)
    assert os.environ["RL_LOGGING_LEVEL"] == "WARNING"  # for worker processes
    logger.setLevel(logging.INFO)
    monkeypatch.setenv("RL_LOGGING_LEVEL", "INFO")
    quiet_third_party_logs()
    assert logger.isEnabledFor(logging.INFO)
