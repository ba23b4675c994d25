"""Diagnose DCG learning on a navigation task, smallest case first: one setting change at a time.

Each variant is a set of ``DCGConfig`` / ``TrainerConfig`` changes on top of the settings the recipe used before the learning
study (``BEFORE``: the reference's use of the budget, eq. (6)'s constant removed and the signal scaled by
0.1). For every variant, the run is trained in chunks of ``--eval-every`` episodes (resuming from its
checkpoint) and, after every chunk, the greedy policy is evaluated on 16 fixed worlds (seed 12345) and
normalised by the stop / scripted reference policies on the same worlds. At the end, the over-estimation
of the greedy policy's values is measured on those worlds: the mean Q of the actions it takes vs their
Monte-Carlo return (TD(1) targets on the same episodes, in the learning signal's units).

Two changes of the data rather than of the learner test exploration and observability:
``--scripted-worlds M`` makes the first ``M`` worlds of every poll act by the scripted team
(``GreedyAssignmentPolicy``), so the replay always holds coordinated episodes (Q-learning is off-policy:
if the learner still does not coordinate, exploration is not what stops it); ``--comm-radius R``
lets every robot see its teammates within ``R`` m (the tasks: 2 m).

The numbers of ``docs/learning.md`` come from this script (seed 0). Run:
    python examples/diagnose_dcg.py --task 1x1 --variants before,target10,target10_shaping,fast [--episodes 200]
    python examples/diagnose_dcg.py --task 2x2 --variants chosen --eval-every 40 --scripted-worlds 3
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import ValueEstimators

from c3f.algorithms import DCG, DCGConfig
from c3f.checkpoint import read_checkpoint
from c3f.console import quiet_third_party_logs
from c3f.envs import make_task
from c3f.envs.navigation.policies import GreedyAssignmentPolicy, reference_returns
from c3f.evaluation import normalised_score
from c3f.meta import SubTaskTrainer, TrainerConfig, greedy_returns
from c3f.meta.training import episode_collector, replay_item

EVAL_WORLDS, EVAL_SEED = 16, 12345
#: The recipe's settings before the study (paper scale).
BEFORE = dict(
    hidden_size=64,
    batch_episodes=32,
    target_update_episodes=200,
    eps_anneal_steps=10_000,
    reward_scale=0.1,  # and reward_loc = -0.1 * R_0 / N_max of the task (main)
)
#: The budget use of the chosen settings (c3f.meta.presets), without its epsilon schedule.
FAST = dict(
    potential_shaping=100.0,
    target_update="polyak",
    polyak_tau=0.01,
    updates_per_episode=4,
    episodes_per_poll=10,
    batch_episodes=16,
    optimizer="adam",
)
CHOSEN = {**FAST, "eps_anneal_steps": 5_000}
VARIANTS: dict[str, dict] = {
    "before": {},
    "target10": {"target_update_episodes": 10},
    "target10_shaping": {"target_update_episodes": 10, "potential_shaping": 100.0},
    "fast": FAST,
    "fast_no_shaping": {**FAST, "potential_shaping": 0.0},
    "fast_nstep5": {**FAST, "value_estimator": "nstep", "n_steps": 5},
    "fast_gamma95": {**FAST, "gamma": 0.95, "potential_shaping": 20.0},
    "fast_lr1e-3_u8_b8": {**FAST, "lr": 1e-3, "updates_per_episode": 8, "batch_episodes": 8},
    "fast_lr1e-3_u16_b4": {**FAST, "lr": 1e-3, "updates_per_episode": 16, "batch_episodes": 4},
    "chosen": CHOSEN,
    "chosen_nstep10": {**CHOSEN, "value_estimator": "nstep", "n_steps": 10},
    "chosen_lambda0.8": {**CHOSEN, "value_estimator": "td_lambda", "td_lambda": 0.8},
    "chosen_rank1": {**CHOSEN, "rank": 1},
    "chosen_hard10": {**CHOSEN, "target_update": "hard", "target_update_episodes": 10},
    "chosen_empty_graph": {**CHOSEN, "graph": "empty"},
    "chosen_u16": {**CHOSEN, "updates_per_episode": 16},
    "chosen_eps_end0": {**CHOSEN, "eps_end": 0.0},
}


def variant_setup(changes: dict) -> tuple[DCG, TrainerConfig]:
    """DCG and the trainer settings of a variant (its changes split by the config they belong to)."""
    trainer_fields = {f.name for f in dataclasses.fields(TrainerConfig)}
    trainer = TrainerConfig(**{k: v for k, v in changes.items() if k in trainer_fields})
    return DCG(DCGConfig(**{k: v for k, v in changes.items() if k not in trainer_fields})), trainer


class ScriptedWorlds(TensorDictModuleBase):
    """Overrides the actions of the first ``worlds`` worlds of a batch by the scripted team's."""

    def __init__(self, config, worlds: int) -> None:
        super().__init__()
        self.scripted, self.worlds = GreedyAssignmentPolicy(config), worlds
        self.in_keys = ["state", ("agents", "action_mask"), ("agents", "action")]
        self.out_keys = [("agents", "action")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(("agents", "action")).clone()
        m = self.worlds
        action[:m] = self.scripted.actions(
            tensordict.get("state")[:m], tensordict.get(("agents", "action_mask"))[:m]
        )
        tensordict.set(("agents", "action"), action)
        return tensordict


class ScriptedWorldsTrainer(SubTaskTrainer):
    """The trainer, collecting with :class:`ScriptedWorlds` after the DCG actor (the actor still
    computes its recurrent state; the env records the actions actually taken). ``scripted_worlds=0``:
    the plain trainer."""

    def __init__(self, *args, scripted_worlds: int = 0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.scripted_worlds = scripted_worlds

    def _collector(self, parts, env, limit):
        if not self.scripted_worlds:
            return super()._collector(parts, env, limit)
        policy = TensorDictSequential(
            parts.policy, ScriptedWorlds(self.tasks[0].config, self.scripted_worlds)
        )
        return episode_collector(parts, env, limit, self.config.episodes_per_poll, policy=policy)


def overestimation(algorithm: DCG, trainer_config: TrainerConfig, state: dict, task) -> tuple[float, float]:
    """(mean Q of the greedy policy's actions, mean Monte-Carlo return of them) on the evaluation worlds."""
    env = task.make_env(batch_size=[EVAL_WORLDS])
    parts = algorithm.build(env)
    parts.loss.value_network_params.data.update_(state["params"])
    parts.loss.target_value_network_params.data.update_(state["target_params"])
    limit = task.config.max_steps
    collector = episode_collector(
        parts, env, limit, EVAL_WORLDS, exploration_type=ExplorationType.DETERMINISTIC
    )
    collector.env.set_seed(EVAL_SEED, static_seed=True)
    data = next(iter(collector))
    collector.shutdown()
    # The episodes as the trainer stores them (the learning signal), then TD(1) targets on them.
    lengths = data.get(("collector", "mask")).sum(-1).tolist()
    gamma = algorithm.config.gamma
    items = torch.stack(
        [replay_item(data[i, :n], parts, trainer_config, gamma, limit) for i, n in enumerate(lengths)]
    )
    parts.loss.make_value_estimator(ValueEstimators.TD1, gamma=algorithm.config.gamma)
    out = parts.loss(items)
    return float(out["q_value"]), float(out["target_value"])


def main() -> None:
    quiet_third_party_logs()
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="1x1")
    parser.add_argument("--variants", default="before,target10,target10_shaping,fast")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--eval-every", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=0, help="episode length override (0: the task's)")
    parser.add_argument("--hidden-size", type=int, default=0, help="GRU size override (0: 64)")
    parser.add_argument(
        "--scripted-worlds", type=int, default=0, help="worlds per poll driven by the scripted team"
    )
    parser.add_argument(
        "--comm-radius", type=float, default=0.0, help="teammate visibility override, m (0: the task's)"
    )
    parser.add_argument("--outdir", default="runs/diagnose_dcg")
    args = parser.parse_args()
    torch.set_num_threads(1)
    names = [v for v in args.variants.split(",") if v]
    if not names or any(v not in VARIANTS for v in names):
        parser.error(f"--variants {args.variants!r}; expected comma-separated names from {list(VARIANTS)}")
    if args.episodes % args.eval_every:
        parser.error(f"--episodes {args.episodes}; expected a multiple of --eval-every {args.eval_every}")
    task = make_task("navigation", args.task)
    if args.max_steps:
        task = task.replace_config(max_steps=args.max_steps)
    if args.comm_radius:
        task = task.replace_config(comm_radius=args.comm_radius)
    suffix = (f"_scripted{args.scripted_worlds}" if args.scripted_worlds else "") + (
        f"_comm{args.comm_radius:g}" if args.comm_radius else ""
    )
    refs = reference_returns(task, episodes=EVAL_WORLDS, seed=EVAL_SEED)
    print(
        f"task {args.task}: stop {refs['stop']:.1f}, random {refs['random']:.1f}, scripted {refs['scripted']:.1f}"
    )
    stops = list(range(args.eval_every, args.episodes + 1, args.eval_every))
    print("| variant | " + " | ".join(f"@ {e}" for e in [0, *stops]) + " | Q(greedy) | MC return |")
    print("|---|" + "---|" * (len(stops) + 3))
    for name in names:
        changes = {
            **BEFORE,
            "reward_loc": -0.1 * task.config.reward_base / task.config.max_steps,
            **VARIANTS[name],
        }
        if args.hidden_size:
            changes["hidden_size"] = args.hidden_size
        algorithm, trainer_config = variant_setup(changes)
        k = trainer_config.episodes_per_poll
        if any(e % k for e in stops):
            parser.error(
                f"--eval-every {args.eval_every}; variant {name} needs a multiple of its episodes per poll"
            )
        if args.scripted_worlds and not (k > 1 and 0 < args.scripted_worlds <= k):
            parser.error(
                f"--scripted-worlds {args.scripted_worlds}; expected 0, or 1 .. the episodes per poll ({k}) "
                f"of variant {name} when it collects several worlds per poll"
            )
        checkpoint = Path(args.outdir) / args.task / f"{name}{suffix}_seed{args.seed}.pt"
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(args.seed)  # the trainer's init
        params = algorithm.build(task.make_env()).get_params()
        scores = []
        for stop in [0, *stops]:
            if stop:
                trainer = ScriptedWorldsTrainer(
                    task,
                    algorithm,
                    trainer_config,
                    episodes=stop,
                    seed=args.seed,
                    checkpoint_path=checkpoint,
                    scripted_worlds=args.scripted_worlds,
                )
                params = trainer.run().params
            returns = greedy_returns(algorithm, params, task, worlds=EVAL_WORLDS, seed=EVAL_SEED)
            scores.append(normalised_score(float(np.mean(returns)), refs["stop"], refs["scripted"]))
        q, mc = overestimation(algorithm, trainer_config, read_checkpoint(checkpoint), task)
        print(f"| {name}{suffix} | " + " | ".join(f"{s:.2f}" for s in scores) + f" | {q:.2f} | {mc:.2f} |")


if __name__ == "__main__":
    main()
