"""Generated batches through every algorithm's loss (the registry's), and through ``dcg_loss``.

A valid batch gives a finite loss; a batch corrupted in one place (an action outside [0, A), a
float action, a NaN or infinite reward, float end flags, a missing entry, a batch without time)
must raise ``ValueError`` / ``TypeError`` naming what is wrong, never a NaN loss or an indexing
error from deep inside.
"""

from __future__ import annotations

import math

import pytest
import torch
from bad_input_rules import EXAMPLES, expect_error_naming
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from c3f.algorithms import ALGORITHMS, make_algorithm
from c3f.envs import make_task
from c3f.meta import SubTaskTrainer, TrainerConfig
from c3f.meta.training import make_target_updater
from c3f.modules import CoordinationGraph
from c3f.objectives import dcg_loss

TASK = make_task("navigation", "2x2").replace_config(max_steps=4)
#: corruption -> the word the error must name
CORRUPTIONS = {
    "action_high": "action",
    "action_negative": "action",
    "action_float": "action",
    "reward_nan": "reward",
    "reward_inf": "reward",
    "terminated_float": "terminated",
    "missing_reward": "reward",
    "missing_action": "action",
    "no_time_dim": "batch",
}
_LOSSES: dict = {}
TRAINER = TrainerConfig(batch_episodes=2, buffer_episodes=8, episodes_per_poll=2, target_update="polyak")


def _loss(name):
    """The algorithm's loss and three stored episodes of it, as the trainer stores them."""
    if name not in _LOSSES:
        algorithm = make_algorithm(name, hidden_size=8)
        result = SubTaskTrainer(TASK, algorithm, TRAINER, episodes=4, seed=3).run()
        torch.manual_seed(0)
        parts = algorithm.build(TASK.make_env())
        make_target_updater(parts.loss, TRAINER)
        n_actions = int(result.replay_buffer[:1]["agents", "action_mask"].shape[-1])
        _LOSSES[name] = parts.loss, result.replay_buffer[:3], n_actions
    return _LOSSES[name]


def _batch(name, data):
    loss, episodes, n_actions = _loss(name)
    b = data.draw(st.integers(1, 3))
    t = data.draw(st.integers(1, episodes.shape[1]))
    return loss, episodes[:b, :t].clone(), n_actions


def _corrupt(td, corruption, n_actions, data):
    td = td.clone()
    b, t = td.batch_size
    # an index at a valid (unpadded) step, so that the corruption counts
    i, j = data.draw(st.integers(0, b - 1)), 0
    k = data.draw(st.integers(0, td["agents", "action"].shape[-1] - 1))
    if corruption == "action_high":
        td["agents", "action"][i, j, k] = n_actions + data.draw(st.integers(0, 3))
    elif corruption == "action_negative":
        td["agents", "action"][i, j, k] = -data.draw(st.integers(1, 3))
    elif corruption == "action_float":
        td["agents", "action"] = td["agents", "action"].float()
    elif corruption in ("reward_nan", "reward_inf"):
        td["next", "reward"][i, data.draw(st.integers(0, t - 1))] = (
            math.nan if corruption == "reward_nan" else math.inf
        )
    elif corruption == "terminated_float":
        td["next", "terminated"] = td["next", "terminated"].float()
    elif corruption == "missing_reward":
        del td["next", "reward"]
    elif corruption == "missing_action":
        del td["agents", "action"]
    elif corruption == "no_time_dim":
        td = td[:, 0]
    return td


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
@pytest.mark.parametrize("corruption", [None, *CORRUPTIONS])
@settings(max_examples=EXAMPLES // 25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_algorithms_loss_on_generated_batches(name, corruption, data):
    loss, td, n_actions = _batch(name, data)
    if corruption is None:
        out = loss(td)
        assert bool(torch.isfinite(out["loss"]))
        return
    bad = _corrupt(td, corruption, n_actions, data)
    expect_error_naming(CORRUPTIONS[corruption], lambda: loss(bad))


@settings(max_examples=EXAMPLES // 2, deadline=None)
@given(
    data=st.data(),
    corruption=st.sampled_from(
        [None, "actions_range", "rewards_nan", "gamma", "terminated_float", "utilities_nan"]
    ),
)
def test_plain_tensor_dcg_loss_on_generated_inputs(data, corruption):
    n, a, b = data.draw(st.integers(2, 4)), data.draw(st.integers(1, 4)), data.draw(st.integers(1, 5))
    graph = CoordinationGraph.full(n)
    g = torch.Generator().manual_seed(data.draw(st.integers(0, 2**31 - 1)))

    def heads():
        return torch.randn(b, n, a, generator=g), torch.randn(b, graph.n_edges, a, a, generator=g)

    (u, p), (nu, np_), (tu, tp) = heads(), heads(), heads()
    actions = torch.randint(a, (b, n), generator=g)
    rewards, terminated = torch.randn(b, generator=g), torch.rand(b, generator=g) < 0.3
    gamma = 0.99
    if corruption == "actions_range":
        actions[data.draw(st.integers(0, b - 1)), 0] = a + data.draw(st.integers(0, 3))
    elif corruption == "rewards_nan":
        rewards[data.draw(st.integers(0, b - 1))] = math.nan
    elif corruption == "gamma":
        gamma = data.draw(st.sampled_from([-0.1, 1.5, math.nan, "0.9"]))
    elif corruption == "terminated_float":
        terminated = terminated.float()
    elif corruption == "utilities_nan":
        nu[data.draw(st.integers(0, b - 1)), 0, 0] = math.nan

    def call():
        return dcg_loss(u, p, actions, rewards, terminated, nu, np_, tu, tp, graph, gamma=gamma)

    if corruption is None:
        assert bool(torch.isfinite(call()))
    else:
        name = {"actions_range": "actions", "rewards_nan": "rewards", "terminated_float": "terminated"}
        expect_error_naming(name.get(corruption, corruption.split("_")[0]), call)
