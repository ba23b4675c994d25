"""Does it learn on the skirmish battles? The learning check that comes before any Fig. 6 comparison.

For each algorithm (``--algorithms``, default QMIX, DCG and DICG) and seed, one training run on one
skirmish setting (``--task``, default 2s3z_vs_2s3z, the easiest), its greedy policy evaluated
every ``--eval-every`` episodes on the same ``--eval-battles`` fixed battles (seeds 10000, 10001,
...): the win rate and the allied health lost (the paper's "alliance loss"). The references
on the same battles are the untrained network (episode 0) and the scripted policies of
``c3f.envs.skirmish.policies`` (random, attack-nearest, focus fire).

Settings: Adam 5e-4, Polyak targets (tau 0.005), gradient clip 10, epsilon 1 -> 0.05 over
``--eps-anneal-steps``, whole episodes in the replay, the learning reward divided by 5 (as the
TorchRL anchor of issue 12 does); four gradient steps per collected battle on batches of 8 whole
battles (``c3f.meta.presets.skirmish_trainer_config``, which says why). Reruns resume: every run
is checkpointed, and every evaluation is saved as it is made.

Outputs under ``--outdir``: ``learning_check.csv`` (one row per algorithm, seed and evaluation) and
``learning_check.md`` (the win rate per evaluation, mean over seeds, with the references).

Run:
    python examples/skirmish_learning_check.py [--algorithms qmix,dcg,dicg] [--seeds 0,1] [--episodes 1600]
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from c3f.algorithms import ALGORITHMS, make_algorithm
from c3f.console import quiet_third_party_logs
from c3f.envs import make_task
from c3f.envs.skirmish.policies import scripted_references
from c3f.meta import SubTaskTrainer, greedy_episodes
from c3f.meta.presets import skirmish_q_learning_settings, skirmish_trainer_config
from c3f.recipes import parse_recipe_config

EVAL_SEED = 10_000
#: The chosen trainer settings, whose values are the defaults of the flags below.
TRAINER = skirmish_trainer_config()


@dataclass
class Config:
    """Every setting; each field is also a ``--flag``."""

    task: str = "2s3z_vs_2s3z"  # the skirmish setting trained and evaluated on
    algorithms: str = "qmix,dcg,dicg"  # comma-separated names of c3f.algorithms.ALGORITHMS
    seeds: str = "0"  # comma-separated run seeds
    episodes: int = 1600  # training battles per run
    eval_every: int = 200  # training battles between greedy evaluations
    eval_battles: int = 32  # fixed battles per evaluation (seeded 10000, 10001, ...)
    hidden_size: int = 64  # GRU size of every algorithm's agents
    batch_episodes: int = TRAINER.batch_episodes  # battles per gradient step
    buffer_episodes: int = TRAINER.buffer_episodes  # replay capacity in battles
    episodes_per_poll: int = TRAINER.episodes_per_poll  # battles collected at once (one batched env)
    updates_per_episode: int = TRAINER.updates_per_episode  # gradient steps per collected battle
    # env steps of the linear epsilon schedule, 1 -> 0.05
    eps_anneal_steps: int = skirmish_q_learning_settings()["eps_anneal_steps"]
    # Episodes between a run's checkpoints (0: at every evaluation). A checkpoint holds the replay
    # (about 0.9 GB for 2000 battles of 2s3z): the trainer's default, every 10 episodes, cost
    # more time than the training once the replay had filled.
    checkpoint_every: int = 0
    threads: int = 1  # torch intra-op threads
    outdir: str = "runs/skirmish_learning_check"


def parse_config(argv: list[str] | None = None) -> Config:
    parser, cfg = parse_recipe_config(Config, {}, argv, description=__doc__.split("\n")[0])
    unknown = [a for a in cfg.algorithms.split(",") if a not in ALGORITHMS]
    if unknown:
        parser.error(f"--algorithms {cfg.algorithms!r}; expected names of {list(ALGORITHMS)}")
    for name in ("episodes", "eval_every", "eval_battles", "episodes_per_poll", "threads"):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(cfg, name)}; expected an int >= 1")
    if cfg.checkpoint_every < 0:
        parser.error(
            f"--checkpoint-every {cfg.checkpoint_every}; expected an int >= 0 (0: at every evaluation)"
        )
    if cfg.eval_every % cfg.episodes_per_poll or cfg.episodes % cfg.eval_every:
        parser.error(
            f"--eval-every {cfg.eval_every} must be a multiple of --episodes-per-poll "
            f"{cfg.episodes_per_poll} and divide --episodes {cfg.episodes}"
        )
    return cfg


def run_dir(cfg: Config) -> Path:
    """``outdir/runs/<hash of the training settings>``: a rerun resumes (with more ``--episodes`` it
    trains on from the last checkpoint), changed settings start afresh. (How often a run is
    checkpointed does not change it: resuming is exact.)"""
    skip = ("algorithms", "seeds", "outdir", "threads", "episodes", "checkpoint_every")
    keep = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in skip}
    return (
        Path(cfg.outdir) / "runs" / hashlib.sha1(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:10]
    )


def references(cfg: Config) -> dict[str, float]:
    """The scripted policies' win rates on the evaluation battles."""
    scenario = make_task("skirmish", cfg.task).config
    refs = scripted_references(scenario, battles=cfg.eval_battles, seed=EVAL_SEED)
    return {name: ref["win"] for name, ref in refs.items()}


def train_and_evaluate(cfg: Config, algorithm_name: str, seed: int, rundir: Path) -> list[dict]:
    """One run, evaluated greedily at episode 0 and every ``eval_every`` episodes; resumable."""
    task = make_task("skirmish", cfg.task)
    algorithm = make_algorithm(
        algorithm_name,
        **{
            **skirmish_q_learning_settings(),
            "hidden_size": cfg.hidden_size,
            "eps_anneal_steps": cfg.eps_anneal_steps,
        },
    )
    trainer = skirmish_trainer_config(
        batch_episodes=cfg.batch_episodes,
        buffer_episodes=cfg.buffer_episodes,
        episodes_per_poll=cfg.episodes_per_poll,
        updates_per_episode=cfg.updates_per_episode,
    )
    rundir.mkdir(parents=True, exist_ok=True)
    evals_path = rundir / "evals.json"
    evals = json.loads(evals_path.read_text()) if evals_path.exists() else []
    done = {row["episode"] for row in evals}
    for stop in range(0, cfg.episodes + 1, cfg.eval_every):
        if stop in done:
            continue
        result = SubTaskTrainer(
            task,
            algorithm,
            trainer,
            episodes=stop,
            seed=seed,
            checkpoint_path=rundir / "run.pt",
            checkpoint_every=cfg.checkpoint_every or cfg.eval_every,
        ).run()
        out = greedy_episodes(
            algorithm,
            result.params,
            task,
            worlds=cfg.eval_battles,
            seed=EVAL_SEED,
            final_keys=[("next", "win"), ("next", "ally_hp_loss")],
        )
        evals.append(
            {
                "algorithm": algorithm_name,
                "seed": seed,
                "episode": stop,
                "win_rate": float(np.mean(out[("next", "win")])),
                "ally_hp_loss": float(np.mean(out[("next", "ally_hp_loss")])),
                "return": float(np.mean(out["return"])),
                # the epsilon-greedy training returns of the chunk before this evaluation
                "train_return": float(
                    np.mean([m["return"] for m in result.episode_metrics[-cfg.eval_every :]])
                )
                if stop
                else float("nan"),
            }
        )
        tmp = evals_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(evals, indent=1))
        tmp.replace(evals_path)  # atomic: a killed run keeps the evaluations so far
        print(
            f"{algorithm_name} seed {seed} episode {stop}: greedy win rate {evals[-1]['win_rate']:.2f}, "
            f"allied hp lost {evals[-1]['ally_hp_loss']:.2f}",
            flush=True,
        )
    return evals


def write_outputs(cfg: Config, rows: list[dict], refs: dict[str, float], outdir: Path) -> str:
    with open(outdir / "learning_check.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    stops = sorted({r["episode"] for r in rows})
    lines = [
        f"# Learning check: {cfg.task}, greedy win rate on {cfg.eval_battles} fixed battles",
        "",
        "References on the same battles: " + ", ".join(f"{k} {v:.2f}" for k, v in refs.items()) + ".",
        "",
        "| algorithm | seeds | " + " | ".join(f"episode {s}" for s in stops) + " |",
        "|---|---|" + "---|" * len(stops),
    ]
    for name in cfg.algorithms.split(","):
        mine = [r for r in rows if r["algorithm"] == name]
        seeds = sorted({r["seed"] for r in mine})
        cells = []
        for s in stops:
            wins = [r["win_rate"] for r in mine if r["episode"] == s]
            cells.append(
                f"{np.mean(wins):.2f}" + (f" ({min(wins):.2f}-{max(wins):.2f})" if len(wins) > 1 else "")
            )
        lines.append(f"| {name} | {len(seeds)} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    (outdir / "learning_check.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> None:
    quiet_third_party_logs()
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    outdir = Path(cfg.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    refs = references(cfg)
    print(f"{cfg.task}: scripted win rates on the evaluation battles {refs}", flush=True)
    rows = []
    for name in cfg.algorithms.split(","):
        for seed in (int(s) for s in cfg.seeds.split(",")):
            rows += train_and_evaluate(cfg, name, seed, run_dir(cfg) / name / f"seed{seed}")
    print(write_outputs(cfg, rows, refs, outdir))


if __name__ == "__main__":
    main(sys.argv[1:])
