"""The DCG actor: greedy max-plus actions, exploration, recurrent state under a Collector."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite
from torchrl.envs import ExplorationType, set_exploration_type

from c3f.envs.matrix_games import CLIMBING_PAYOFF, MatrixGameEnv
from c3f.modules import CoordinationGraph, DCGActor, DCGValueNetwork, edge_mask_from_adjacency, max_plus

N, A, F = 4, 5, 3


def _inputs(b, mask=None, adjacency=None):
    agents = {"observation": torch.randn(b, N, F)}
    agents["action_mask"] = torch.ones(b, N, A, dtype=torch.bool) if mask is None else mask
    if adjacency is not None:
        agents["adjacency"] = adjacency
    return TensorDict(
        {"agents": TensorDict(agents, [b, N]), "is_init": torch.ones(b, 1, dtype=torch.bool)}, [b]
    )


def _spec(b):
    return Composite(agents=Composite(action=Categorical(A, (b, N)), shape=(b, N)), shape=(b,))


def _random_mask(b):
    mask = torch.rand(b, N, A) < 0.4
    mask[..., 0] |= ~mask.any(-1)
    return mask


def test_greedy_action_is_max_plus_of_the_network_outputs():
    net = DCGValueNetwork(F, A, CoordinationGraph.full(N), hidden_size=8)
    actor = DCGActor(net)
    mask = _random_mask(64)
    td = actor(_inputs(64, mask))
    expected = max_plus(td["agents", "utilities"], td["payoffs"], net.graph, action_mask=mask)
    assert torch.equal(td["agents", "action"], expected)


def test_exploration_is_per_agent_over_available_actions_and_off_when_deterministic():
    net = DCGValueNetwork(F, A, CoordinationGraph.full(N), hidden_size=8)
    actor = DCGActor(net, action_spec=_spec(2000), eps_init=1.0, eps_end=1.0)
    mask = _random_mask(2000)
    inputs = _inputs(2000, mask)
    explored = actor(inputs.clone())["agents", "action"]
    assert mask.gather(-1, explored.unsqueeze(-1)).all()  # never an unavailable action
    greedy_actor = DCGActor(net)
    greedy = greedy_actor(inputs.clone())["agents", "action"]
    # With eps = 1 every agent draws uniformly from its available actions, independently.
    agrees = explored == greedy
    n_available = mask.sum(-1).float()
    assert agrees.float().mean().item() == pytest.approx((1 / n_available).mean().item(), abs=0.03)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(actor(inputs.clone())["agents", "action"], greedy)


def test_epsilon_anneals_with_step():
    net = DCGValueNetwork(F, A, CoordinationGraph.full(N), hidden_size=8)
    actor = DCGActor(net, action_spec=_spec(1), eps_init=1.0, eps_end=0.1, annealing_num_steps=100)
    actor.step(50)
    assert actor.egreedy.eps.item() == pytest.approx(0.55)
    actor.step(500)
    assert actor.egreedy.eps.item() == pytest.approx(0.1)


def test_adjacency_switches_coordination_edges_off():
    graph = CoordinationGraph.full(N)
    net = DCGValueNetwork(F, A, graph, hidden_size=8)
    adjacency = torch.rand(32, N, N) < 0.5
    adjacency = adjacency | adjacency.transpose(1, 2)
    td = DCGActor(net, adjacency_key=("agents", "adjacency"))(_inputs(32, adjacency=adjacency))
    expected = max_plus(
        td["agents", "utilities"], td["payoffs"], graph, edge_mask=edge_mask_from_adjacency(adjacency, graph)
    )
    assert torch.equal(td["agents", "action"], expected)


def test_runs_under_a_collector_with_recurrent_state_and_last_action():
    env = MatrixGameEnv(CLIMBING_PAYOFF, batch_size=[3])
    net = DCGValueNetwork(1, 3, CoordinationGraph.full(2), hidden_size=8, last_action=True)
    actor = DCGActor(net, action_spec=env.full_action_spec)
    env = env.append_transform(actor.env_transforms(n_agents=2))
    collector = Collector(
        env, actor, frames_per_batch=12, total_frames=24, auto_register_policy_transforms=False
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    data = batches[0]
    assert data.batch_size == (3, 4)
    assert data["agents", "rnn_hidden"].shape == (3, 4, 2, 8)
    assert data["agents", "action"].shape == (3, 4, 2)
    # Every step of the climbing game is a new episode: the state restarts from zeros.
    assert data["is_init"].all()
    assert (data["agents", "rnn_hidden"] == 0).all()
    # The actor records the action it took as the next step's previous action.
    taken = torch.nn.functional.one_hot(data["agents", "action"], 3).float()
    assert torch.equal(data["next", "agents", "prev_action"], taken)
