"""Env-steps per second of the skirmish env with random valid actions.

Measures the battle core alone and the TorchRL env (``step_and_maybe_reset``, the collector's
path) at several batch sizes; finished battles are reset as they end. One env-step is one battle
advancing one step (0.357 s of game time), so ``env-steps/s = B x steps/s``. The clock starts after
one episode limit of steps (120 for 2s3z): by then the battles end at spread-out steps, a few
resets every step, as in a long collection. (Timed from the first step, all battles of a batch
would run their first episode in step, and a 2 s window at large B would hold few resets.)

Columns: the core eager and with ``compile=True`` (one compiled graph per step, compiled before
the timing starts), the TorchRL env on both, and JaxMARL's SMAX (``HeuristicEnemySMAX`` on 2s3z,
random valid actions, ``jit(vmap(step))``: one call per step as an env is driven, and 50 steps
per call under ``lax.scan``), measured in the same run by ``--smax-python`` (an interpreter with
``pip install jaxmarl``; default: this one), or "n/a" where jaxmarl does not import. "Parallel Wx
comp": TorchRL's ``ParallelEnv`` of ``--workers`` processes of B / W battles each, one thread and
the compiled core per worker, the actions drawn in the parent (how a TorchRL user spreads B battles
over the cores; "n/a" where W does not divide B).

Usage::

    python benchmarks/bench_skirmish.py                      # CPU, B in 1 64 1024 8192
    python benchmarks/bench_skirmish.py --device cuda --batch-sizes 1 1024 8192 65536
    python benchmarks/bench_skirmish.py --threads 1 --substeps 8 2 1   # steadier on a shared machine
    git worktree add /tmp/base <rev> && python benchmarks/bench_skirmish.py --baseline /tmp/base

Anchor (reference/envs.md): smaclite, a per-unit Python re-implementation of SMAC, runs 2s3z at
~49 steps/s on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from functools import partial

import torch
from common import machine_description
from torchrl.envs import ParallelEnv

from c3f.envs.skirmish import SkirmishCore, SkirmishEnv, SkirmishScenario


def _random_valid(mask: torch.Tensor) -> torch.Tensor:
    # argmax of uniform noise over the allowed entries: a uniform choice among valid actions
    return (torch.rand(mask.shape, device=mask.device) * mask).argmax(-1)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_core(
    scenario: SkirmishScenario, batch_size: int, device: torch.device, seconds: float, compile: bool = False
) -> float:
    core = SkirmishCore(scenario, batch_size=batch_size, device=device, compile=compile)

    def run(steps: int) -> None:
        for _ in range(steps):
            core.step(_random_valid(core.action_mask))
            done = core.done
            if batch_size == 1:
                if done.item():
                    core.reset()
            elif done.any():
                core.reset(done)

    return _timed(run, batch_size, device, seconds, scenario.episode_limit)


def bench_torchrl(
    scenario: SkirmishScenario, batch_size: int, device: torch.device, seconds: float, compile: bool = False
) -> float:
    env = SkirmishEnv(scenario, batch_size=[batch_size], device=device, compile_core=compile)
    return _timed_env(env, batch_size, device, seconds, scenario.episode_limit)


def _timed_env(env, batch_size: int, device: torch.device, seconds: float, warmup_steps: int) -> float:
    """:func:`_timed` of a TorchRL env driven as a collector drives it (``step_and_maybe_reset``)."""
    td = env.reset()

    def run(steps: int) -> None:
        nonlocal td
        for _ in range(steps):
            td.set(("agents", "action"), _random_valid(td.get(("agents", "action_mask"))))
            _, td = env.step_and_maybe_reset(td)

    return _timed(run, batch_size, device, seconds, warmup_steps)


def _worker_env(scenario: SkirmishScenario, batch_size: int, threads: int, compile: bool) -> SkirmishEnv:
    torch.set_num_threads(threads)  # in the worker process: each worker its own share of the cores
    return SkirmishEnv(scenario, batch_size=[batch_size], compile_core=compile)


def bench_parallel(
    scenario: SkirmishScenario, batch_size: int, workers: int, seconds: float, compile: bool = True
) -> float:
    """TorchRL's ``ParallelEnv`` of ``workers`` processes, each a ``SkirmishEnv`` of
    ``batch_size / workers`` battles on one thread: how a TorchRL user puts B battles on several
    cores. The random actions are drawn in the parent, as a collector's policy would act there."""
    threads = torch.get_num_threads()
    env = ParallelEnv(workers, partial(_worker_env, scenario, batch_size // workers, 1, compile))
    try:
        return _timed_env(env, batch_size, torch.device("cpu"), seconds, scenario.episode_limit)
    finally:
        env.close()
        # ParallelEnv takes threads from the parent when it starts and gives back its own guess
        # when it closes: the next rows' columns must run at --threads again
        torch.set_num_threads(threads)


# Run by --smax-python: env-steps/s of SMAX 2s3z at each B given in argv, one jitted call per step
# and 50 steps per jitted call (lax.scan). Three warm-up calls: the first call's output state has
# other weak types than reset's, so the second call traces again.
_SMAX = r"""
import json, sys, time
import jax, jax.numpy as jnp
from jaxmarl import make
from jaxmarl.environments.smax import map_name_to_scenario

env = make("HeuristicEnemySMAX", scenario=map_name_to_scenario("2s3z"))

def one_step(key, state):
    k_act, k_step = jax.random.split(key)
    avail = env.get_avail_actions(state)
    keys = jax.random.split(k_act, len(env.agents))
    acts = {a: jax.random.choice(k, jnp.arange(avail[a].shape[-1]), p=avail[a] / avail[a].sum())
            for a, k in zip(env.agents, keys)}
    return env.step(k_step, state, acts)[1]

def bench(batch, chunk, seconds):
    vstep = jax.vmap(one_step)
    @jax.jit
    def run(key, state):
        def body(carry, _):
            key, state = carry
            key, sub = jax.random.split(key)
            return (key, vstep(jax.random.split(sub, batch), state)), None
        return jax.lax.scan(body, (key, state), None, length=chunk)[0]
    key = jax.random.PRNGKey(0)
    state = jax.vmap(env.reset)(jax.random.split(key, batch))[1]
    for _ in range(3):
        key, state = run(key, state)
    jax.block_until_ready(state)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        key, state = run(key, state)
        steps += chunk
    jax.block_until_ready(state)
    return steps * batch / (time.perf_counter() - start)

seconds = float(sys.argv[1])
print(json.dumps({b: [bench(int(b), 1, seconds), bench(int(b), 50, seconds)] for b in sys.argv[2:]}))
"""


def bench_smax(python: str, batch_sizes: list[int], seconds: float, threads: int) -> dict[int, list[float]]:
    """``{B: [env-steps/s one call per step, 50 steps per call]}``, or {} where jaxmarl does not import."""
    # XLA's CPU backend uses every core by default; OMP_NUM_THREADS mirrors --threads for numpy.
    try:
        out = subprocess.run(
            [python, "-c", _SMAX, str(seconds), *map(str, batch_sizes)],
            capture_output=True,
            text=True,
            timeout=1800,
            env={**os.environ, "OMP_NUM_THREADS": str(threads)},
        )
    except (OSError, subprocess.TimeoutExpired):
        return {}
    if out.returncode != 0:
        return {}
    return {int(b): v for b, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}


def bench_baseline(checkout: str, args: argparse.Namespace) -> dict[tuple[int, int], list[float]]:
    """``{(substeps, B): [core, core compiled]}`` of the c3f in ``checkout`` (another revision's
    source tree), measured by this script in a subprocess that imports it instead of this one."""
    argv = [sys.executable, __file__, "--core-json", "--task", args.task, "--device", args.device]
    argv += ["--threads", str(args.threads), "--seconds", str(args.seconds), "--batch-sizes"]
    argv += [str(b) for b in args.batch_sizes]
    if args.substeps != [None]:
        argv += ["--substeps", *map(str, args.substeps)]
    if args.no_compile:
        argv.append("--no-compile")
    env = {**os.environ, "PYTHONPATH": os.path.abspath(checkout)}
    out = subprocess.run(argv, capture_output=True, text=True, env=env, check=True)
    lines = out.stdout.strip().splitlines()
    print(f"baseline: {lines[0]}")
    return {tuple(map(int, k.split(","))): v for k, v in json.loads(lines[-1]).items()}


def _core_json(args: argparse.Namespace) -> None:
    """``--core-json``: the core's columns only, as JSON (what :func:`bench_baseline` reads)."""
    import c3f

    print(f"c3f from {os.path.dirname(os.path.dirname(os.path.abspath(c3f.__file__)))}")
    device, rows = torch.device(args.device), {}
    for substeps in args.substeps:
        kwargs = {} if substeps is None else {"substeps": substeps}
        scenario = SkirmishScenario.from_name(args.task, **kwargs)
        for b in args.batch_sizes:
            compiled = math.nan if args.no_compile else bench_core(scenario, b, device, args.seconds, True)
            rows[f"{scenario.substeps},{b}"] = [bench_core(scenario, b, device, args.seconds), compiled]
    print(json.dumps(rows))


def _timed(run, batch_size: int, device: torch.device, seconds: float, warmup_steps: int) -> float:
    run(warmup_steps)  # warm-up (the compilation, and battles that end at spread-out steps)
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
    parser.add_argument("--smax-python", default=sys.executable, help="an interpreter with jaxmarl")
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled columns")
    parser.add_argument(
        "--workers",
        type=int,
        default=2,
        help="processes of the ParallelEnv column (one thread each, B / workers battles each; 0: skip)",
    )
    parser.add_argument(
        "--baseline",
        metavar="DIR",
        help="a c3f source tree of another revision (e.g. from `git worktree add`): its core, eager "
        "and compiled, is measured in the same run as the baseline columns",
    )
    parser.add_argument("--core-json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.core_json:
        return _core_json(args)
    device = torch.device(args.device)
    print(machine_description())
    print(f"task {args.task}, device {device}; env-steps/s (B battles x steps/s)")
    smax = bench_smax(args.smax_python, args.batch_sizes, args.seconds, args.threads)
    print(
        f"SMAX 2s3z via {args.smax_python}: {'measured' if smax else 'n/a (jaxmarl does not import there)'}"
    )
    baseline = bench_baseline(args.baseline, args) if args.baseline else {}
    if args.workers < 0:
        parser.error(f"--workers {args.workers}; expected an int >= 0 (0: no ParallelEnv column)")
    header = ("core", "core compiled", "TorchRL", "TorchRL compiled", "SMAX per step", "SMAX scan 50")
    if args.workers:
        header += (f"Parallel {args.workers}x comp",)
    if baseline:
        header += ("baseline core", "baseline compiled")
    print(f"{'substeps':>8} {'B':>6} " + " ".join(f"{h:>16}" for h in header))
    for substeps in args.substeps:
        kwargs = {} if substeps is None else {"substeps": substeps}
        scenario = SkirmishScenario.from_name(args.task, **kwargs)
        for b in args.batch_sizes:
            row = [bench_core(scenario, b, device, args.seconds)]
            row.append(math.nan if args.no_compile else bench_core(scenario, b, device, args.seconds, True))
            row.append(bench_torchrl(scenario, b, device, args.seconds))
            row.append(
                math.nan if args.no_compile else bench_torchrl(scenario, b, device, args.seconds, True)
            )
            row += smax.get(b, [math.nan, math.nan])
            if args.workers:
                # whole battles per worker, on the CPU, and compiled (the eager core is slower)
                fits = device.type == "cpu" and b % args.workers == 0 and not args.no_compile
                row.append(bench_parallel(scenario, b, args.workers, args.seconds) if fits else math.nan)
            if baseline:
                row += baseline[(scenario.substeps, b)]
            cells = " ".join("n/a".rjust(16) if math.isnan(v) else f"{v:>16,.0f}" for v in row)
            print(f"{scenario.substeps:>8} {b:>6} {cells}", flush=True)


if __name__ == "__main__":
    main()
