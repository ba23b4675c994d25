"""The whole protocol for S seeds as populations, against one MetaLearner per seed (the baseline),
measured in the same run: ``examples/c3f_navigation.py`` with ``--population S`` and with
``--population 1``, same seeds, methods and settings, one process (``--jobs 1``), one torch thread.

Reported per configuration: the recipe's wall time, the time per seed, and the mean ACT over
methods (seconds per training episode of one member, collection + learning, from the table). The
default is the recipe's quick configuration (sequence 1, C3F and DCG-transfer, 30 + 30 episodes,
20-step episodes, GRU 16); ``--paper-shape`` keeps the quick budgets but the paper's episode length
and width (100 steps, GRU 64), where learning dominates.

Run: ``python benchmarks/bench_population_protocol.py [--seeds 0,1,2,3] [--population 4] [--paper-shape]``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import importlib.util
import io
import sys
import tempfile
import time
from pathlib import Path

from common import machine_description

ROOT = Path(__file__).resolve().parents[1]


def load_recipe():
    spec = importlib.util.spec_from_file_location("c3f_navigation", ROOT / "examples" / "c3f_navigation.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # the recipe's dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def run_recipe(recipe, args: list[str]) -> tuple[float, float]:
    """(wall seconds, mean ACT over the table's rows) of one recipe run in a fresh folder."""
    with tempfile.TemporaryDirectory() as outdir:
        tic = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            recipe.main([*args, "--outdir", outdir])
        wall = time.perf_counter() - tic
        with open(Path(outdir) / "table.csv", newline="") as f:
            acts = [float(row[2].split(" ")[0]) for row in list(csv.reader(f))[1:] if row[2] != "n/a"]
    return wall, sum(acts) / len(acts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0,1,2,3")
    parser.add_argument("--population", type=int, default=4)
    parser.add_argument("--methods", default="C3F,DCG-transfer")
    parser.add_argument("--paper-shape", action="store_true")
    args = parser.parse_args()
    recipe = load_recipe()
    common = ["--seeds", args.seeds, "--methods", args.methods, "--jobs", "1", "--threads", "1"]
    if args.paper_shape:
        common += ["--max-steps", "100", "--hidden-size", "64"]
    n_seeds = len(args.seeds.split(","))
    print(machine_description())
    print(f"recipe {' '.join(common)}")
    print(f"{'configuration':<34} {'wall s':>8} {'s per seed':>11} {'ACT s':>7}")
    rows = {}
    for name, population in (
        ("one MetaLearner per seed", 1),
        (f"populations of {args.population}", args.population),
    ):
        wall, act = run_recipe(recipe, [*common, "--population", str(population)])
        rows[name] = wall
        print(f"{name:<34} {wall:>8.1f} {wall / n_seeds:>11.2f} {act:>7.3f}", flush=True)
    base, pop = rows.values()
    print(f"speed-up of the populations: {base / pop:.2f}x")


if __name__ == "__main__":
    main()
