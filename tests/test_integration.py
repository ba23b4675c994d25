"""The DCG actor and loss on every env family: collect with a Collector, take a gradient step."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.objectives import SoftUpdate

from c3f.envs import make_task
from c3f.modules import CoordinationGraph, DCGActor, DCGValueNetwork
from c3f.objectives import DCGLoss


@pytest.mark.parametrize(
    ("family", "task", "dynamic_graph"),
    [("navigation", "I", True), ("skirmish", "2s3z_vs_2s3z", True), ("matrix", "climbing", False)],
)
def test_dcg_collects_and_learns_on_every_env_family(family, task, dynamic_graph):
    env = make_task(family, task).make_env(batch_size=[2])
    obs_spec = env.observation_spec["agents", "observation"]
    n_agents, obs_size = obs_spec.shape[-2:]
    n_actions = env.full_action_spec["agents", "action"].space.n
    state_size = env.observation_spec["state"].shape[-1]
    net = DCGValueNetwork(
        obs_size,
        n_actions,
        CoordinationGraph.full(n_agents),
        hidden_size=8,
        last_action=True,
        state_size=state_size,
    )
    adjacency = ("agents", "adjacency") if dynamic_graph else None
    actor = DCGActor(net, action_spec=env.full_action_spec, adjacency_key=adjacency)
    env = env.append_transform(actor.env_transforms(n_agents))
    collector = Collector(
        env, actor, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=False
    )
    data = next(iter(collector))
    collector.shutdown()
    assert data.batch_size == (2, 8)
    taken = data["agents", "action"].unsqueeze(-1)
    assert data["agents", "action_mask"].gather(-1, taken).all()  # only available actions were played

    loss = DCGLoss(net, use_edge_mask=dynamic_graph)
    SoftUpdate(loss, tau=0.1)
    before = [p.detach().clone() for p in loss.parameters()]
    out = loss(data)
    out["loss"].backward()
    torch.optim.SGD(loss.parameters(), lr=0.01).step()
    assert torch.isfinite(out["loss"])
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, loss.parameters(), strict=True))
