"""Smoke runs of the example recipes, in subprocesses, as a user would run them."""

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str, timeout: float = 300) -> str:
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


def test_dcg_climbing_game_demo_learns_the_optimum_and_shows_vdn_failing():
    out = _run("dcg_climbing_game.py", "--frames", "3200")
    dcg = re.search(r"^full \(DCG\)\s+\((\d), (\d)\)\s+(-?[\d.]+)\s+(-?\d+)", out, re.M)
    vdn = re.search(r"^empty \(VDN-like\)\s+\((\d), (\d)\)", out, re.M)
    assert dcg and vdn, out
    assert dcg.groups()[:2] == ("0", "0") and abs(float(dcg.group(3)) - 11) < 1.0
    assert vdn.groups() == ("2", "2")


# A diagnostic (about 20 s on a 2-core Xeon): with the slow tests.
@pytest.mark.slow
def test_diagnose_dcg_tiny_run_prints_scores_and_overestimation(tmp_path):
    args = ["--task", "1x1", "--variants", "before,chosen", "--episodes", "20", "--eval-every", "10"]
    out = _run("diagnose_dcg.py", *args, "--max-steps", "20", "--hidden-size", "8", "--outdir", str(tmp_path))
    rows = re.findall(r"^\| (before|chosen) \| (.*) \|$", out, re.M)
    assert [name for name, _ in rows] == ["before", "chosen"], out
    for _, cells in rows:
        values = [float(v) for v in cells.split(" | ")]
        assert len(values) == 3 + 2  # scores at 0, 10, 20; Q; MC return
        # the signal has eq. (6)'s constant removed: the Monte-Carlo return is progress minus collisions
        assert all(math.isfinite(v) for v in values) and abs(values[-1]) < 50, values
    # both start from the same init (seed 0): the same score before training
    assert rows[0][1].split(" | ")[0] == rows[1][1].split(" | ")[0]


# Two runs of the diagnostic (about 45 s on a 2-core Xeon): with the slow tests.
@pytest.mark.slow
def test_diagnose_dcg_scripted_worlds_change_the_data_not_the_init(tmp_path):
    common = [
        "--task",
        "2x2",
        "--variants",
        "chosen",
        "--episodes",
        "20",
        "--eval-every",
        "10",
        "--max-steps",
        "20",
    ]
    common += ["--hidden-size", "8", "--outdir", str(tmp_path)]
    rows = {}
    for extra in ([], ["--scripted-worlds", "3"]):
        out = _run("diagnose_dcg.py", *common, *extra)
        rows.update(re.findall(r"^\| (chosen\S*) \| (.*) \|$", out, re.M))
    assert set(rows) == {"chosen", "chosen_scripted3"}, rows
    plain, scripted = ([float(v) for v in rows[k].split(" | ")] for k in ("chosen", "chosen_scripted3"))
    assert plain[0] == scripted[0]  # the same init
    assert plain[1:] != scripted[1:]  # other episodes in the replay: another learner
    bad = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "diagnose_dcg.py"), *common, "--scripted-worlds", "11"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert bad.returncode == 2 and "--scripted-worlds 11" in bad.stderr
