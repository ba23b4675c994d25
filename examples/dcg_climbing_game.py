"""DCG on the climbing game: a coordination graph finds the optimum that value factorisation misses.

The climbing game (Claus & Boutilier, 1998) pays the team ``PAYOFF[a_0][a_1]``:

        a_1=0  a_1=1  a_1=2
    a_0=0  11    -30     0
    a_0=1 -30      7     6
    a_0=2   0      0     5

Trained from uniformly random joint actions, DCG with one payoff edge between the two agents learns
the whole table and acts (0, 0); the same recipe on the empty graph (VDN-like: the mean of per-agent
utilities) settles on the safe (2, 2), the known failure of value factorisation.

The recipe is the TorchRL loop: env -> actor (+ exploration) -> collector -> replay buffer ->
loss + target updater -> optimiser, then a greedy evaluation.

Run:
    python examples/dcg_climbing_game.py [--frames 6400] [--seed 0] [--lr 0.01]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.objectives import HardUpdate

from c3f.console import quiet_third_party_logs
from c3f.envs import make_task
from c3f.modules import CoordinationGraph, DCGActor, DCGValueNetwork, joint_q
from c3f.objectives import DCGLoss


@dataclass
class Config:
    """Every setting of the recipe; each field is also a ``--flag``."""

    seed: int = 0
    threads: int = 1  # torch intra-op threads; tiny networks run fastest on one
    n_envs: int = 32  # games played in parallel by the collector
    frames: int = 6400  # env steps in total (each step is a whole one-step episode)
    frames_per_batch: int = 320
    buffer_size: int = 2000
    batch_size: int = 256  # one-step episodes per gradient step
    updates_per_batch: int = 8
    lr: float = 0.01
    hidden_size: int = 16
    target_update_interval: int = 20  # gradient steps between hard target updates


def parse_config() -> Config:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for field in dataclasses.fields(Config):
        parser.add_argument(
            f"--{field.name.replace('_', '-')}", type=type(field.default), default=field.default
        )
    return Config(**vars(parser.parse_args()))


def train(cfg: Config, graph: CoordinationGraph) -> tuple[tuple[int, ...], float]:
    """Trains DCG on ``graph``; returns the greedy joint action and its learned value."""
    torch.manual_seed(cfg.seed)
    task = make_task("matrix", "climbing", batch_size=[cfg.n_envs])

    # Env and actor: uniformly random joint actions (eps = 1), the classic protocol of the game.
    env = task.make_env()
    env.set_seed(cfg.seed)
    value_network = DCGValueNetwork(1, env.n_actions, graph, hidden_size=cfg.hidden_size)
    actor = DCGActor(value_network, action_spec=env.full_action_spec, eps_init=1.0, eps_end=1.0)
    env = env.append_transform(actor.env_transforms(n_agents=env.n_agents))

    collector = Collector(
        env,
        actor,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.frames,
        auto_register_policy_transforms=False,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.buffer_size),
        sampler=SamplerWithoutReplacement(),
        batch_size=cfg.batch_size,
    )

    # Loss, target updater, optimiser.
    loss = DCGLoss(value_network)
    loss.make_value_estimator(gamma=0.99)
    target_updater = HardUpdate(loss, value_network_update_interval=cfg.target_update_interval)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr)

    for data in collector:
        buffer.extend(data.reshape(-1))
        for _ in range(cfg.updates_per_batch):
            # Every step is a whole episode, so a sample of steps is a batch of length-1 sequences.
            batch = buffer.sample().unsqueeze(-1)
            loss_value = loss(batch)["loss"]
            optimizer.zero_grad()
            loss_value.backward()
            optimizer.step()
            target_updater.step()
        actor.step(data.numel())
    collector.shutdown()

    # Greedy evaluation.
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = actor(env.reset())
    action = td["agents", "action"][0]
    value = joint_q(td["agents", "utilities"][0], td["payoffs"][0], graph, action)
    return tuple(action.tolist()), value.item()


def main() -> None:
    quiet_third_party_logs()
    cfg = parse_config()
    torch.set_num_threads(cfg.threads)
    payoff = make_task("matrix", "climbing").config.payoff
    print(
        f"c3f DCG demo: the climbing game, 2 agents x 3 actions, {cfg.frames} uniformly random joint actions"
    )
    print(f"{'graph':<18}{'greedy joint action':<22}{'learned Q':>10}{'true payoff':>13}{'time (s)':>10}")
    for name, graph in [
        ("full (DCG)", CoordinationGraph.full(2)),
        ("empty (VDN-like)", CoordinationGraph.empty(2)),
    ]:
        start = time.perf_counter()
        action, value = train(cfg, graph)
        elapsed = time.perf_counter() - start
        print(
            f"{name:<18}{str(action):<22}{value:>10.2f}{payoff[action[0]][action[1]]:>13.0f}{elapsed:>10.1f}"
        )
    print("optimum: (0, 0) with payoff 11")


if __name__ == "__main__":
    main()
