"""Soak: one long training run of short episodes, the process's resident memory (RSS) every
``--every`` episodes; the goal (hardening issue) is < 5 % growth after the first 1,000 episodes.

The run is a ``SubTaskTrainer`` of ``--algorithm`` on the navigation task ``--task`` with episodes
cut to ``--max-steps`` steps, the learning study's trainer settings (``c3f.meta.presets``: 10
episodes per poll, 4 gradient steps per episode, a 500-episode replay) and a checkpoint every
``--every`` episodes (the save path is part of what a week-long run repeats). The replay fills in
the first 500 episodes, so memory may grow until then; from episode 1,000 on every structure is at
its final size and growth would be a leak.

In the same run, as the baseline, the RSS after the imports and the env and network construction,
before the first episode.

Run: ``python benchmarks/soak.py [--episodes 10000] [--every 1000] [--algorithm dcg] [--out report.md]``.
"""

from __future__ import annotations

import argparse
import gc
import os
import tempfile
import time
from pathlib import Path

import torch
from common import machine_description

from c3f.algorithms import make_algorithm
from c3f.console import quiet_third_party_logs
from c3f.envs import make_task
from c3f.meta import SubTaskTrainer
from c3f.meta.presets import navigation_q_learning_settings, navigation_trainer_config

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mib() -> float:
    """The current resident set size (not the peak), from /proc/self/statm."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=10_000)
    parser.add_argument("--every", type=int, default=1_000)
    parser.add_argument("--algorithm", default="dcg")
    parser.add_argument("--task", default="1x1")
    parser.add_argument("--max-steps", type=int, default=5)
    parser.add_argument("--hidden-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="also write the report (markdown) here")
    args = parser.parse_args()
    for name in ("episodes", "every", "max_steps", "hidden_size", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}; expected an int >= 1")
    quiet_third_party_logs()
    torch.set_num_threads(args.threads)
    task = make_task("navigation", args.task).replace_config(max_steps=args.max_steps)
    trainer_config = navigation_trainer_config(task.config)
    if args.episodes % trainer_config.episodes_per_poll or args.every % trainer_config.episodes_per_poll:
        parser.error(f"--episodes and --every must be multiples of {trainer_config.episodes_per_poll}")
    settings = navigation_q_learning_settings()
    settings.update(
        hidden_size=args.hidden_size, eps_anneal_steps=max(1, args.episodes * args.max_steps // 2)
    )
    algorithm = make_algorithm(args.algorithm, **settings)
    rows = []
    start = time.perf_counter()

    def on_episode(episode: int, row: dict) -> None:
        if (episode + 1) % args.every == 0:
            gc.collect()
            rows.append((episode + 1, rss_mib(), time.perf_counter() - start))
            print(f"episode {episode + 1}: RSS {rows[-1][1]:.1f} MiB, {rows[-1][2]:.0f} s", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        trainer = SubTaskTrainer(
            task,
            algorithm,
            trainer_config,
            episodes=args.episodes,
            seed=0,
            checkpoint_path=Path(tmp) / "soak.pt",
            checkpoint_every=args.every,
            on_episode=on_episode,
        )
        gc.collect()
        baseline = rss_mib()
        trainer.run()

    reference = next((rss for episode, rss, _ in rows if episode >= 1_000), rows[0][1])
    lines = [
        f"# Soak: {args.episodes} episodes of {args.algorithm} on navigation {args.task} "
        f"({args.max_steps} steps)",
        "",
        machine_description(),
        "",
        f"Baseline (same run, before the first episode): RSS {baseline:.1f} MiB.",
        "",
        "| episodes | RSS (MiB) | growth vs episode 1,000 | wall (s) |",
        "|---|---|---|---|",
    ]
    for episode, rss, seconds in rows:
        lines.append(f"| {episode} | {rss:.1f} | {100 * (rss / reference - 1):+.2f} % | {seconds:.0f} |")
    growth = 100 * (rows[-1][1] / reference - 1)
    verdict = "met" if growth < 5 else "NOT met"
    lines += ["", f"Growth after episode 1,000: {growth:+.2f} % (goal < 5 %: {verdict})."]
    report = "\n".join(lines)
    print(report)
    if args.out:
        Path(args.out).write_text(report + "\n")


if __name__ == "__main__":
    main()
