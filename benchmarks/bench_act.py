"""ACT: the average computation time per meta-training episode (paper Table I), navigation sequence 1,
for every algorithm (``--algorithms``, default DCG and QMIX).

For each meta-training sub-task of navigation sequence 1 (tasks I, II, III: 5 robots, 100-step
episodes) it runs the training run of a meta-training (or transfer) phase of each algorithm --
``SubTaskTrainer`` at paper scale (GRU 64; UPDeT: tokens of width 64) -- with two settings and reads
the wall time of every episode (collection + learning, the ``time_s`` the recipe's ACT averages):

* "reference": the DCG reference's (pymarl's) use of the budget (one episode per poll, one gradient
  step on 32 whole episodes per episode once 32 are stored);
* "chosen": the settings of ``c3f.meta.presets`` that the learning study chose, the same for every
  algorithm (10 episodes per poll from one batched env, 4 gradient steps on 16 episodes per episode
  once 16 are stored, Adam);
* "compiled" (DCG only): "chosen" with the TD target's max-plus compiled (``compile_max_plus``).
  Its compilation (about 12 s, once per process and batch shape) happens in an untimed warm-up run
  first, and its time is printed.

In the same run, as the baseline, the same TorchRL ``Collector`` set-up collects episodes with a
uniformly random policy: the cost of the env and the collector alone, the floor under any learner's
collection.

Rows, per setting:

* "random policy, collection": the baseline, s per 100-step episode;
* "collection only": the episodes before learning starts (the first poll left out as warm-up when
  there is a later one);
* "collection + update": the episodes from the first update on;
* "ACT over 200 episodes": ``(w * collection + (200 - w) * (collection + update)) / 200`` with ``w``
  the episodes before learning starts: the mean a 200-episode meta-training run of the paper has;
* "ACT / QMIX's ACT" (when QMIX is measured): each algorithm's wall clock relative to QMIX's on the
  same tasks, settings and thread count (anchor: DCG-S costs 2.2-4.4x QMIX in published logs; goal of
  the algorithms issue: DCG <= 1.5x).

Anchor: the paper's Table I reports 31-44 s per episode (Webots). Goal of the issue: <= 0.3 s on 2
CPU cores. Run: ``python benchmarks/bench_act.py [--algorithms dcg,qmix] [--settings chosen] [--episodes 48] [--threads 1,2]`` (on a quiet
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

from c3f.algorithms import ALGORITHMS, Algorithm, make_algorithm
from c3f.envs import task_sequence
from c3f.meta import SubTaskTrainer, TrainerConfig
from c3f.meta.presets import navigation_q_learning_settings, navigation_trainer_config

WARM_UP = 31  # episodes before the reference's buffer holds batch_episodes = 32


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


def settings(name: str, algorithm: str, task) -> tuple[Algorithm, TrainerConfig]:
    if name == "reference":
        return make_algorithm(algorithm, hidden_size=64, eps_anneal_steps=10_000), TrainerConfig(
            batch_episodes=32
        )
    compiled = {"compile_max_plus": True} if name == "compiled" else {}
    chosen = make_algorithm(algorithm, **{**navigation_q_learning_settings(), "hidden_size": 64, **compiled})
    return chosen, navigation_trainer_config(task.config)


def episode_s(
    setup: tuple[Algorithm, TrainerConfig], task, episodes: int, seed: int
) -> tuple[float, float, int]:
    """(collection-only, collection + update) mean episode wall times of a paper-scale training run,
    and the number of episodes before its first update."""
    algorithm, config = setup
    episodes -= episodes % config.episodes_per_poll
    result = SubTaskTrainer(task, algorithm, config, episodes=episodes, seed=seed).run()
    times = [m["time_s"] for m in result.episode_metrics]
    warm_up = next(i for i, m in enumerate(result.episode_metrics) if m["loss"] == m["loss"])
    # the first poll (collector and env warm-up) is left out of the collection-only mean unless it is
    # the only poll before learning starts
    skip = config.episodes_per_poll if warm_up > config.episodes_per_poll else 0
    return float(np.mean(times[skip:warm_up])), float(np.mean(times[warm_up:])), warm_up


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--episodes",
        type=int,
        default=48,
        help="episodes per run (>= 33 with the reference settings, >= 20 with the chosen ones alone)",
    )
    parser.add_argument(
        "--settings",
        default="reference,chosen",
        help="comma-separated: reference, chosen, compiled (DCG only)",
    )
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts to measure")
    parser.add_argument(
        "--algorithms", default="dcg,qmix", help=f"comma-separated, from {', '.join(ALGORITHMS)}"
    )
    args = parser.parse_args()
    algorithms = [a for a in args.algorithms.split(",") if a]
    if not algorithms or any(a not in ALGORITHMS for a in algorithms):
        parser.error(
            f"--algorithms {args.algorithms!r}; expected comma-separated names from {', '.join(ALGORITHMS)}"
        )

    try:
        thread_counts = [int(t) for t in args.threads.split(",")]
    except ValueError:
        thread_counts = []
    if not thread_counts or min(thread_counts) < 1:
        parser.error(f"--threads {args.threads!r}; expected comma-separated ints >= 1, e.g. 1,2")
    chosen = [s for s in args.settings.split(",") if s]
    if not chosen or any(s not in ("reference", "chosen", "compiled") for s in chosen):
        parser.error(
            f"--settings {args.settings!r}; expected comma-separated names from reference, chosen, compiled"
        )
    if "compiled" in chosen and algorithms != ["dcg"]:
        parser.error(f"--settings compiled with --algorithms {args.algorithms!r}; expected --algorithms dcg")
    # updates start once a batch is stored: episode 32 for the reference's settings, 16 for the chosen
    # ones (whose polls of 10 episodes need two polls to get there)
    minimum = WARM_UP + 2 if "reference" in chosen else 20
    if args.episodes < minimum:
        parser.error(f"--episodes {args.episodes}; expected >= {minimum} for --settings {args.settings}")
    tasks = task_sequence("navigation", 1).train_tasks
    rows, ratios = [], []
    if "compiled" in chosen:  # compile once, off the clock (every run's batches have one shape)
        tic = time.perf_counter()
        episode_s(settings("compiled", "dcg", tasks[0]), tasks[0], 20, seed=len(tasks))
        print(
            f"compiled max-plus: warm-up run of 20 episodes, compilation included: {time.perf_counter() - tic:.1f} s"
        )
    for threads in thread_counts:
        torch.set_num_threads(threads)
        print(machine_description())
        random_s = [random_policy_episode_s(task, 20) for task in tasks]
        rows.append((threads, "random policy, collection (baseline)", float(np.mean(random_s))))
        for name in chosen:
            acts = {}
            for algorithm in algorithms:
                runs = [
                    episode_s(settings(name, algorithm, task), task, args.episodes, seed=i)
                    for i, task in enumerate(tasks)
                ]
                collect = float(np.mean([c for c, _, _ in runs]))
                update = float(np.mean([u for _, u, _ in runs]))
                warm_up = runs[0][2]
                acts[algorithm] = (warm_up * collect + (200 - warm_up) * update) / 200
                label = ALGORITHMS[algorithm].__name__
                rows += [
                    (threads, f"{label} {name}, collection only", collect),
                    (threads, f"{label} {name}, collection + update", update),
                    (threads, f"{label} {name}, ACT over 200 episodes", acts[algorithm]),
                ]
            if "qmix" in acts:
                for algorithm, act in acts.items():
                    if algorithm != "qmix":
                        label = ALGORITHMS[algorithm].__name__
                        ratios.append((threads, f"{label} {name} ACT / QMIX {name} ACT", act / acts["qmix"]))
    print("\nNavigation sequence 1 (tasks I, II, III), 5 robots, 100-step episodes, GRU 64")
    print("| torch threads | what | s / episode | x random-policy collection | vs paper ACT 31-44 s |")
    print("|---|---|---|---|---|")
    baseline = {t: s for t, what, s in rows if what.startswith("random")}
    for threads, what, seconds in rows:
        ratio = seconds / baseline[threads]
        print(
            f"| {threads} | {what} | {seconds:.3f} | {ratio:.2f} | {31 / seconds:.0f}-{44 / seconds:.0f}x faster |"
        )
    if ratios:
        print("\n| torch threads | wall clock vs QMIX | ratio |")
        print("|---|---|---|")
        for threads, what, ratio in ratios:
            print(f"| {threads} | {what} | {ratio:.2f} |")
    print("\nGoals: DCG's ACT <= 0.3 s per episode on 2 CPU cores; DCG <= 1.5x QMIX's wall clock.")


if __name__ == "__main__":
    main()
