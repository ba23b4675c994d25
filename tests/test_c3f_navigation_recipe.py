"""Smoke run of ``examples/c3f_navigation.py`` with tiny settings, in a subprocess, as a user would."""

import csv
import math
import re
import subprocess
import sys
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CELL = re.compile(r"^(-?[\d.]+(?:e[-+]?\d+)?) \[(-?[\d.]+(?:e[-+]?\d+)?), (-?[\d.]+(?:e[-+]?\d+)?)\]$")


def test_c3f_navigation_recipe_tiny_run_writes_table_and_figures(tmp_path):
    args = [
        *("--seeds", "0", "--meta-train-episodes", "3", "--meta-test-episodes", "3"),
        *("--eval-every", "3", "--max-steps", "5", "--hidden-size", "8", "--batch-episodes", "1"),
        *("--bootstrap-resamples", "200", "--outdir", str(tmp_path)),
    ]
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "c3f_navigation.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-3000:]

    md = (tmp_path / "table.md").read_text()
    assert "| C3F |" in md and "| DCG-transfer |" in md
    assert "return @ ep 1" in md and "return @ ep 3" in md  # ~1/3, 2/3, 3/3 of 3 episodes
    assert "collapses to the point" in md  # one seed
    assert md.splitlines()[0] in result.stdout  # the table is printed

    with open(tmp_path / "table.csv", newline="") as f:
        rows = list(csv.reader(f))
    # greedy evaluations at 0 and 3 (--eval-every 3) are the closest to episodes 1, 2, 3
    assert rows[0] == [
        *("method", "ACT(s)", "return @ ep 1", "return @ ep 2", "return @ ep 3"),
        *("greedy @ ep 0", "greedy @ ep 3"),
    ]
    assert [r[0] for r in rows[1:]] == ["C3F", "DCG-transfer"]
    for row in rows[1:]:
        for cell in row[1:]:
            match = CELL.match(cell)
            assert match, cell
            mean, lo, hi = map(float, match.groups())
            assert all(math.isfinite(v) for v in (mean, lo, hi))
            assert lo == mean == hi  # one seed: the CI collapses
        assert float(CELL.match(row[1]).group(1)) > 0  # ACT is a positive wall time

    for name in ("learning_curve.png", "trajectories.png"):
        path = tmp_path / name
        assert path.read_bytes()[:8] == PNG_MAGIC
        with Image.open(path) as image:
            image.verify()
