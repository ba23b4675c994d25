"""Population training's cost per member: S seeds of one run in one process (``PopulationTrainer``),
against separate runs (``SubTaskTrainer``, the baseline) measured in the same run.

Task: navigation sequence 1's sub-task I (5 robots, 100-step episodes), the algorithm at paper width
(GRU 64) with the chosen settings of ``c3f.meta.presets`` (Adam, 4 gradient steps on 16 episodes per
collected episode). One torch thread unless ``--threads``.

Columns, seconds per member per episode:

* "acting": collection only (one batched env of S * k worlds, one policy call per step for all
  members), the mean over the polls after the first (warm-up); learning is kept off by a replay
  larger than the run;
* "learning": ``updates_per_episode`` gradient steps of every member, each on a [16, 100] batch
  sampled from its own replay, divided by S (the members' losses go through one backward pass; the
  arithmetic is S times one member's);
* "ACT": acting + learning, what one training episode of one member costs.

Baseline rows ("separate run"): ``SubTaskTrainer`` with k worlds per poll, the same settings.

Run: ``python benchmarks/bench_population.py [--members 1,4,10,30] [--worlds 1,4,16] [--polls 3]``.
"""

from __future__ import annotations

import argparse
import time

import torch
from common import machine_description

from c3f.algorithms import make_algorithm
from c3f.envs import task_sequence
from c3f.meta import PopulationTrainer, SubTaskTrainer, TrainerConfig
from c3f.meta.population import _StackedLearner
from c3f.meta.presets import navigation_q_learning_settings, navigation_trainer_config
from c3f.meta.training import make_target_updater, replay_buffer


def acting_settings(task, k: int) -> TrainerConfig:
    # A replay larger than any run here: batch_episodes is never reached, nothing is learned.
    return navigation_trainer_config(
        task.config, episodes_per_poll=k, batch_episodes=5000, buffer_episodes=5000
    )


def acting_s(trainer_results, k: int) -> float:
    """Mean time per member-episode over the polls after the first."""
    times = [m["time_s"] for m in trainer_results[0].episode_metrics[k:]]
    return sum(times) / len(times)


def learning_s(algorithm, task, settings: TrainerConfig, members: int, batches, steps: int) -> float:
    """Seconds per member per collected episode spent learning: ``updates_per_episode`` gradient
    steps of every member, each on a batch sampled from its replay (holding ``batches``)."""
    template = algorithm.build(task.make_env())
    make_target_updater(template.loss, settings)
    learner = _StackedLearner(template, [template.get_params()] * members, settings)
    buffers = []
    for s in range(members):
        buffers.append(replay_buffer(settings, torch.Generator().manual_seed(s)))
        buffers[-1].extend(batches)
    learner.learn(buffers, 1)  # warm-up
    tic = time.perf_counter()
    learner.learn(buffers, steps)
    return (time.perf_counter() - tic) / steps / members * settings.updates_per_episode


def separate_learning_s(algorithm, task, settings: TrainerConfig, batches, steps: int) -> float:
    parts = algorithm.build(task.make_env())
    updater = make_target_updater(parts.loss, settings)
    buffer = replay_buffer(settings)
    buffer.extend(batches)
    trainer = SubTaskTrainer(task, algorithm, settings, episodes=0, seed=0)
    trainer._learn(parts, updater, buffer, 1)  # warm-up
    tic = time.perf_counter()
    trainer._learn(parts, updater, buffer, steps)
    return (time.perf_counter() - tic) / steps * settings.updates_per_episode


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algorithm", default="dcg")
    parser.add_argument("--members", default="1,4,10,30", help="S values, comma-separated")
    parser.add_argument("--worlds", default="1,4,16", help="k values (worlds per member per poll)")
    parser.add_argument(
        "--polls", type=int, default=3, help="polls per acting measurement (the first is warm-up)"
    )
    parser.add_argument("--steps", type=int, default=3, help="timed gradient steps per learning measurement")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    members = [int(v) for v in args.members.split(",")]
    worlds = [int(v) for v in args.worlds.split(",")]
    task = task_sequence("navigation", 1).train_tasks[0]
    algorithm = make_algorithm(args.algorithm, hidden_size=64, **navigation_q_learning_settings())
    learn_settings = navigation_trainer_config(task.config)
    print(machine_description())
    print(
        f"task I of navigation sequence 1, {args.algorithm} at width 64, chosen settings: "
        f"{learn_settings.updates_per_episode} steps on {learn_settings.batch_episodes} episodes per episode\n"
    )

    # The batches every learner trains on: 16 episodes of this task, as stored.
    filled = SubTaskTrainer(task, algorithm, acting_settings(task, 16), episodes=16, seed=0).run()
    batches = filled.replay_buffer[: learn_settings.batch_episodes]

    rows = []
    separate_learn = separate_learning_s(algorithm, task, learn_settings, batches, args.steps)
    for k in worlds:
        run = SubTaskTrainer(task, algorithm, acting_settings(task, k), episodes=args.polls * k, seed=0).run()
        times = [m["time_s"] for m in run.episode_metrics[k:]]
        act = sum(times) / len(times)
        rows.append(("separate run", 1, k, act, separate_learn))
        print(f"separate run k={k}: acting {act:.4f} s, learning {separate_learn:.4f} s", flush=True)
    learn_by_members = {}
    for S in members:
        learn_by_members[S] = learning_s(algorithm, task, learn_settings, S, batches, args.steps)
        for k in worlds:
            trainer = PopulationTrainer(
                task, algorithm, acting_settings(task, k), episodes=args.polls * k, seeds=list(range(S))
            )
            act = acting_s(trainer.run(), k)
            rows.append(("population", S, k, act, learn_by_members[S]))
            print(
                f"population S={S} k={k}: acting {act:.4f} s, learning {learn_by_members[S]:.4f} s",
                flush=True,
            )

    print("\n| run | S | k | acting (s / member-episode) | learning | ACT |")
    print("|---|---|---|---|---|---|")
    for name, S, k, act, learn in rows:
        print(f"| {name} | {S} | {k} | {act:.4f} | {learn:.4f} | {act + learn:.4f} |")


if __name__ == "__main__":
    main()
