"""A/B of skirmish cores in one process: env-steps/s of two or more revisions of ``core.py``, interleaved.

On a shared machine the load drifts between the cells of ``bench_skirmish.py`` (each core is timed
once, in its own window). Here each given ``core.py`` is imported under its own name, all cores
step the same scenario in the same process, and the timing rounds alternate between them, so a
drift hits every core alike; the median over rounds is reported. Warm-up: ``--warmup`` steps (the
compilation, and battles that end at spread-out steps).

Usage::

    git show a77a437:c3f/envs/skirmish/core.py > /tmp/core_old.py
    python benchmarks/ab_skirmish_core.py /tmp/core_old.py c3f/envs/skirmish/core.py --batch-size 1024 --compile
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path

import torch
from common import machine_description

from c3f.envs.skirmish import SkirmishScenario


def load_core_class(path: Path, index: int) -> type:
    if not path.is_file():
        raise SystemExit(f"core file {str(path)!r} does not exist; expected a skirmish core.py")
    spec = importlib.util.spec_from_file_location(f"_ab_core_{index}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.SkirmishCore


def step_with_resets(core, steps: int) -> None:
    for _ in range(steps):
        mask = core.action_mask
        core.step((torch.rand(mask.shape) * mask).argmax(-1))  # a uniform valid action
        done = core.done
        if done.any():
            core.reset(None if core.batch_size == 1 else done)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("cores", nargs="+", type=Path, help="core.py files to compare")
    parser.add_argument("--task", default="2s3z_vs_2s3z")
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=300, help="steps before the timing")
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--steps", type=int, default=20, help="steps per core and round")
    args = parser.parse_args()
    for name in ("batch_size", "threads", "rounds", "steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}; expected an int >= 1")
    torch.set_num_threads(args.threads)
    scenario = SkirmishScenario.from_name(args.task)
    cores = [
        load_core_class(path, i)(scenario, batch_size=args.batch_size, compile=args.compile)
        for i, path in enumerate(args.cores)
    ]
    for core in cores:
        step_with_resets(core, args.warmup)
    rates: list[list[float]] = [[] for _ in cores]
    for _ in range(args.rounds):
        for core, rate in zip(cores, rates, strict=True):
            start = time.perf_counter()
            step_with_resets(core, args.steps)
            rate.append(args.steps * args.batch_size / (time.perf_counter() - start))
    print(machine_description())
    print(
        f"{args.task}, B = {args.batch_size}, compile={args.compile}; env-steps/s over {args.rounds} rounds"
    )
    for path, rate in zip(args.cores, rates, strict=True):
        print(
            f"{str(path):>50}  median {statistics.median(rate):>10,.0f}  min {min(rate):>10,.0f}  max {max(rate):>10,.0f}"
        )


if __name__ == "__main__":
    main()
