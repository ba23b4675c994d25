"""Smoke runs of the example recipes, in subprocesses, as a user would run them."""

import re
import subprocess
import sys
from pathlib import Path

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
