"""Env-steps per second of the skirmish env with random valid actions.

Measures the battle core alone and the TorchRL env (``step_and_maybe_reset``, the collector's
path) at several batch sizes; finished battles are reset as they end. One env-step is one battle
advancing one step (0.357 s of game time), so ``env-steps/s = B x steps/s``.

Usage::

    python benchmarks/bench_skirmish.py                      # CPU, B in 1 64 1024 8192
    python benchmarks/bench_skirmish.py --device cuda --batch-sizes 1 1024 8192 65536
    python benchmarks/bench_skirmish.py --threads 1 --substeps 8 2 1   # steadier on a shared machine

Anchor (reference/envs.md): smaclite, a per-unit Python re-implementation of SMAC, runs 2s3z at
~49 steps/s on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import time

import torch
from common import machine_description

from c3f.envs.skirmish import SkirmishCore, SkirmishEnv, SkirmishScenario


def _random_valid(mask: torch.Tensor) -> torch.Tensor:
    # argmax of uniform noise over the allowed entries: a uniform choice among valid actions
    return (torch.rand(mask.shape, device=mask.device) * mask).argmax(-1)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_core(scenario: SkirmishScenario, batch_size: int, device: torch.device, seconds: float) -> float:
    core = SkirmishCore(scenario, batch_size=batch_size, device=device)

    def run(steps: int) -> None:
        for _ in range(steps):
            core.step(_random_valid(core.action_mask))
            done = core.done
            if batch_size == 1:
                if done.item():
                    core.reset()
            elif done.any():
                core.reset(done)

    return _timed(run, batch_size, device, seconds)


def bench_torchrl(scenario: SkirmishScenario, batch_size: int, device: torch.device, seconds: float) -> float:
    env = SkirmishEnv(scenario, batch_size=[batch_size], device=device)
    td = env.reset()

    def run(steps: int) -> None:
        nonlocal td
        for _ in range(steps):
            td.set(("agents", "action"), _random_valid(td.get(("agents", "action_mask"))))
            _, td = env.step_and_maybe_reset(td)

    return _timed(run, batch_size, device, seconds)


def _timed(run, batch_size: int, device: torch.device, seconds: float) -> float:
    run(5)  # warm-up
    _sync(device)
    steps, elapsed, chunk = 0, 0.0, 5
    while elapsed < seconds:
        start = time.perf_counter()
        run(chunk)
        _sync(device)
        elapsed += time.perf_counter() - start
        steps += chunk
        chunk = min(chunk * 2, 200)
    return steps * batch_size / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="2s3z_vs_2s3z")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 8192])
    parser.add_argument("--substeps", type=int, nargs="+", default=[None], help="default: the scenario's")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (CPU)")
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(machine_description())
    print(f"task {args.task}, device {device}; baseline (not measured here: smaclite is not on PyPI): ")
    print("smaclite runs 2s3z at ~49 steps/s on a 2-core CPU (reference/envs.md)")
    print(f"{'substeps':>8} {'B':>7} {'core env-steps/s':>17} {'TorchRL env-steps/s':>20}")
    for substeps in args.substeps:
        kwargs = {} if substeps is None else {"substeps": substeps}
        scenario = SkirmishScenario.from_name(args.task, **kwargs)
        for b in args.batch_sizes:
            core = bench_core(scenario, b, device, args.seconds)
            env = bench_torchrl(scenario, b, device, args.seconds)
            print(f"{scenario.substeps:>8} {b:>7} {core:>17,.0f} {env:>20,.0f}", flush=True)


if __name__ == "__main__":
    main()
