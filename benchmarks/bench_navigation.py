"""Throughput of the navigation env: env-steps/s with random actions, next to VMAS ``navigation``.

For 5 robots (Task IV) and 8 robots (Task VIII) at B in {1, 64, 512} parallel worlds it times

* "c3f torchrl": ``NavigationEnv.step_and_maybe_reset`` (what collectors call), random actions;
* "c3f core": the numpy/pymunk core alone (``NavigationCore.step``), random actions;
* VMAS's ``navigation`` scenario with the same agent count, CPU, discrete random actions (only
  if ``import vmas`` works), through TorchRL's ``VmasEnv.step_and_maybe_reset`` ("VMAS torchrl",
  to compare with "c3f torchrl") and through ``vmas.make_env(...).step`` ("VMAS native", to
  compare with "c3f core").

Each figure is the best of ``--repeats`` timed runs of ``--seconds`` each, the runners taking
turns (on a shared machine best-of is the least noisy estimate of what the code costs). A last
line times VMAS with 4 agents, the issue's anchor (2-core CPU: 132 / 7.2k / 34k env-steps/s at
1 / 64 / 512 envs), to show how this machine and its load compare. VMAS runs torch ops on
``torch.get_num_threads()`` threads; on a busy 2-core machine ``--torch-threads 1`` avoids
oversubscription and makes VMAS several times faster. Run:
``python benchmarks/bench_navigation.py [--torch-threads 1]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import pymunk
import torch
from common import machine_description

from c3f.envs.navigation import NavigationCore, NavigationEnv
from c3f.envs.navigation.tasks import TASKS

TASK_OF = {5: "IV", 8: "VIII"}


def timed(run, batch: int, seconds: float) -> float:
    """env-steps/s of ``run(k)`` (k steps of ``batch`` envs) over about ``seconds``."""
    chunk, steps, t0 = 1, 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        run(chunk)
        steps += chunk
        if elapsed < seconds / 10:
            chunk *= 2  # keep the clock reads rare
    return steps * batch / elapsed


def best_rates(runs: dict, batch: int, repeats: int, seconds: float) -> dict[str, float]:
    """Best env-steps/s of each runner over ``repeats`` rounds. The runners take turns within a
    round, so that a change in the machine's load hits all of them alike."""
    for run in runs.values():
        run(2)  # warm-up
    best = dict.fromkeys(runs, 0.0)
    for _ in range(repeats):
        for name, run in runs.items():
            best[name] = max(best[name], timed(run, batch, seconds))
    return best


_POOL = 64  # pre-drawn random action steps, cycled


def torchrl_runner(n_robots: int, batch: int):
    env = NavigationEnv(TASKS[TASK_OF[n_robots]], batch_size=[batch], seed=0)
    return _step_and_maybe_reset_runner(env, env.n_actions, batch, n_robots)


def _step_and_maybe_reset_runner(env, n_actions: int, batch: int, n_agents: int):
    """Steps a TorchRL env with pre-drawn random actions, as a collector does."""
    gen = torch.Generator().manual_seed(0)
    actions = torch.randint(0, n_actions, (_POOL, batch, n_agents), generator=gen)
    state = {"td": env.reset(), "i": 0}

    def run(k: int) -> None:
        td, i = state["td"], state["i"]
        for _ in range(k):
            td["agents", "action"] = actions[i % _POOL]
            _, td = env.step_and_maybe_reset(td)
            i += 1
        state["td"], state["i"] = td, i

    return run


def core_runner(n_robots: int, batch: int):
    core = NavigationCore(TASKS[TASK_OF[n_robots]], num_envs=batch, seed=0)
    actions = np.random.default_rng(0).integers(0, 5, (_POOL, batch, n_robots))
    state = {"i": 0}

    def run(k: int) -> None:
        i = state["i"]
        for _ in range(k):
            result = core.step(actions[i % _POOL])
            if result.truncated.any():
                core.reset(np.flatnonzero(result.truncated))
            i += 1
        state["i"] = i

    return run


def vmas_runner(vmas, n_agents: int, batch: int):
    env = vmas.make_env(
        "navigation", num_envs=batch, device="cpu", continuous_actions=False, seed=0, n_agents=n_agents
    )
    env.reset()
    gen = torch.Generator().manual_seed(0)
    n_actions = env.action_space[0].n
    actions = torch.randint(0, n_actions, (_POOL, n_agents, batch), generator=gen)
    state = {"i": 0}

    def run(k: int) -> None:
        i = state["i"]
        for _ in range(k):
            _, _, dones, _ = env.step(list(actions[i % _POOL]))
            for j in torch.nonzero(dones).flatten().tolist():
                env.reset_at(j)
            i += 1
        state["i"] = i

    return run


def vmas_torchrl_runner(n_agents: int, batch: int):
    from torchrl.envs.libs.vmas import VmasEnv

    env = VmasEnv(
        "navigation", num_envs=batch, continuous_actions=False, n_agents=n_agents, device="cpu", seed=0
    )
    return _step_and_maybe_reset_runner(
        env, env.full_action_spec["agents", "action"].space.n, batch, n_agents
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 512])
    parser.add_argument("--robots", type=int, nargs="+", default=[5, 8], choices=sorted(TASK_OF))
    parser.add_argument("--seconds", type=float, default=2.0, help="length of one timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per figure (the best is shown)")
    parser.add_argument("--torch-threads", type=int, default=None, help="torch.set_num_threads (VMAS)")
    args = parser.parse_args()

    if args.torch_threads is not None:
        torch.set_num_threads(args.torch_threads)
    try:
        import vmas
    except ImportError:
        vmas = None
    print(machine_description() + f", numpy {np.__version__}, pymunk {pymunk.version}")
    print(f"VMAS: {'vmas ' + vmas.__version__ if vmas else 'absent (pip install vmas to compare)'}")
    print()
    header = (
        f"{'robots':>6} {'B':>5} | {'c3f torchrl':>11} {'c3f core':>9} | {'VMAS torchrl':>12} {'VMAS native':>11}"
        f" | {'torchrl ratio':>13} {'core ratio':>10}"
    )
    print(header)
    print("-" * len(header))
    for n in args.robots:
        for b in args.batches:
            runs = {"torchrl": torchrl_runner(n, b), "core": core_runner(n, b)}
            if vmas:
                runs["vmas_torchrl"] = vmas_torchrl_runner(n, b)
                runs["vmas"] = vmas_runner(vmas, n, b)
            r = best_rates(runs, b, args.repeats, args.seconds)
            line = f"{n:>6} {b:>5} | {r['torchrl']:11.0f} {r['core']:9.0f} | "
            if vmas:
                line += f"{r['vmas_torchrl']:12.0f} {r['vmas']:11.0f} | "
                line += f"{r['torchrl'] / r['vmas_torchrl']:12.1f}x {r['core'] / r['vmas']:9.1f}x"
            else:
                line += f"{'-':>12} {'-':>11} | {'-':>13} {'-':>10}"
            print(line, flush=True)
    if vmas:
        # The anchor (VMAS navigation, 4 agents, 2-core CPU: 132 / 7.2k / 34k env-steps/s
        # at 1 / 64 / 512 envs) tells how this machine and its load compare.
        anchor = {
            b: best_rates({"vmas": vmas_runner(vmas, 4, b)}, b, args.repeats, args.seconds)["vmas"]
            for b in args.batches
        }
        print(
            "\nVMAS navigation, 4 agents (anchor 132 / 7.2k / 34k at B = 1 / 64 / 512): "
            + ", ".join(f"B={b}: {r:.0f}" for b, r in anchor.items())
        )
    if hasattr(os, "getloadavg"):
        print("\nload average at end: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
