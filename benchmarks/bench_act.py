"""ACT: the average computation time per meta-training episode (paper Table I), navigation sequence 1.

For each meta-training sub-task of navigation sequence 1 (tasks I, II, III: 5 robots, 100-step
episodes) it runs the DCG training run of C3F's meta-training phase -- ``SubTaskTrainer`` at paper
scale (GRU 64, batches of 32 whole episodes, one gradient step per episode once 32 are stored) --
and reads the wall time of every episode (collection + learning, the ``time_s`` the recipe's ACT
averages). In the same run, as the baseline, the same TorchRL ``Collector`` set-up collects
episodes with a uniformly random policy: the cost of the env and the collector alone, the floor
under any learner's collection.

Rows:

* "random policy, collection": the baseline, s per 100-step episode;
* "DCG, collection only": episodes 2-31 of a run (no update yet; the first is left out as warm-up);
* "DCG, collection + update": episodes 32 on, one gradient step on [32, 100] each;
* "DCG, ACT over 200 episodes": ``(31 * collection + 169 * (collection + update)) / 200``, the mean a
  200-episode meta-training run of the paper has.

Anchor: the paper's Table I reports 31-44 s per episode (Webots). Goal of the issue: <= 0.3 s on 2
CPU cores. Run: ``python benchmarks/bench_act.py [--episodes 48] [--threads 1,2]`` (on a quiet
machine: the figures are wall times).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from common import machine_description
from torchrl.collectors import Collector
from torchrl.envs import StepCounter
from torchrl.envs.utils import RandomPolicy

from c3f.envs import task_sequence
from c3f.meta import DCGConfig, DCGMethod, SubTaskTrainer

WARM_UP = 31  # episodes before the buffer holds batch_episodes = 32


def random_policy_episode_s(task, episodes: int) -> float:
    """Mean wall time of one episode of a random policy through the trainer's collector set-up."""
    env = task.make_env()
    limit = task.config.max_steps
    env = env.append_transform(StepCounter(max_steps=limit))
    collector = Collector(
        env,
        RandomPolicy(env.full_action_spec),
        frames_per_batch=limit,
        total_frames=-1,
        reset_at_each_iter=True,
        trajs_per_batch=1,
        traj_format="padded",
    )
    batches = iter(collector)
    next(batches)  # warm-up
    times = []
    for _ in range(episodes):
        tic = time.perf_counter()
        next(batches)
        times.append(time.perf_counter() - tic)
    collector.shutdown()
    return float(np.mean(times))


def dcg_episode_s(task, episodes: int, seed: int) -> tuple[float, float]:
    """(collection-only, collection + update) mean episode wall times of a paper-scale DCG run."""
    method = DCGMethod(DCGConfig(hidden_size=64, batch_episodes=32, eps_anneal_steps=10_000))
    result = SubTaskTrainer(task, method, episodes=episodes, seed=seed).run()
    times = [m["time_s"] for m in result.episode_metrics]
    return float(np.mean(times[1:WARM_UP])), float(np.mean(times[WARM_UP:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=48, help="episodes per run (>= 33)")
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts to measure")
    args = parser.parse_args()
    if args.episodes <= WARM_UP + 1:
        parser.error(f"--episodes {args.episodes}; expected >= {WARM_UP + 2} (updates start at episode 32)")
    try:
        thread_counts = [int(t) for t in args.threads.split(",")]
    except ValueError:
        thread_counts = []
    if not thread_counts or min(thread_counts) < 1:
        parser.error(f"--threads {args.threads!r}; expected comma-separated ints >= 1, e.g. 1,2")
    tasks = task_sequence("navigation", 1).train_tasks
    rows = []
    for threads in thread_counts:
        torch.set_num_threads(threads)
        print(machine_description())
        random_s = [random_policy_episode_s(task, 20) for task in tasks]
        dcg = [dcg_episode_s(task, args.episodes, seed=i) for i, task in enumerate(tasks)]
        collect = float(np.mean([c for c, _ in dcg]))
        update = float(np.mean([u for _, u in dcg]))
        act = (WARM_UP * collect + (200 - WARM_UP) * update) / 200
        base = float(np.mean(random_s))
        rows += [
            (threads, "random policy, collection (baseline)", base),
            (threads, "DCG, collection only", collect),
            (threads, "DCG, collection + update", update),
            (threads, "DCG, ACT over 200 episodes", act),
        ]
    print(
        "\nNavigation sequence 1 (tasks I, II, III), 5 robots, 100-step episodes, GRU 64, batch 32 episodes"
    )
    print("| torch threads | what | s / episode | x random-policy collection | vs paper ACT 31-44 s |")
    print("|---|---|---|---|---|")
    baseline = {t: s for t, what, s in rows if what.startswith("random")}
    for threads, what, seconds in rows:
        ratio = seconds / baseline[threads]
        print(
            f"| {threads} | {what} | {seconds:.3f} | {ratio:.2f} | {31 / seconds:.0f}-{44 / seconds:.0f}x faster |"
        )
    print("\nGoal: <= 0.3 s per episode (ACT) on 2 CPU cores.")


if __name__ == "__main__":
    main()
