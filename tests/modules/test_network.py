"""The encoder, the heads and the value network."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from c3f.modules import CoordinationGraph, DCGValueNetwork, MultiAgentGRUEncoder, PayoffHead


def _sequence(b, t, n, f, a=None, resets=()):
    agents = {"observation": torch.randn(b, t, n, f)}
    if a is not None:
        agents["prev_action"] = torch.nn.functional.one_hot(torch.randint(a, (b, t, n)), a).float()
    is_init = torch.zeros(b, t, 1, dtype=torch.bool)
    is_init[:, 0] = True
    for batch_index, step in resets:
        is_init[batch_index, step] = True
    return TensorDict({"agents": TensorDict(agents, [b, t, n]), "is_init": is_init}, [b, t])


@pytest.mark.parametrize("n_actions", [None, 3])
def test_sequence_mode_equals_step_by_step_rollout_across_resets(n_actions):
    b, t, n, f = 3, 9, 4, 5
    enc = MultiAgentGRUEncoder(f, hidden_size=6, n_actions=n_actions)
    seq = _sequence(b, t, n, f, n_actions, resets=[(0, 4), (2, 1), (2, 7)])
    with set_recurrent_mode(True):
        seq_out = enc(seq.clone())["agents", "history"]

    hidden = torch.randn(b, n, 6)  # stale state: must be wiped by is_init at t = 0
    steps = []
    for k in range(t):
        td = seq[:, k].clone()
        td["agents", "rnn_hidden"] = hidden
        out = enc(td)
        hidden = out["next", "agents", "rnn_hidden"]
        assert torch.equal(hidden, out["agents", "history"])
        steps.append(out["agents", "history"])
    torch.testing.assert_close(seq_out, torch.stack(steps, 1), rtol=0, atol=1e-6)
    # The resets really matter: without them the sequence differs after the reset step.
    no_reset = seq.clone()
    no_reset["is_init"][0, 4] = False
    with set_recurrent_mode(True):
        other = enc(no_reset)["agents", "history"]
    assert torch.equal(other[0, :4], seq_out[0, :4]) and not torch.allclose(other[0, 4:], seq_out[0, 4:])


def test_fused_unroll_without_resets_equals_stepping_the_cell_values_and_gradients():
    # No reset after t = 0: the encoder takes its fused torch.gru path; the oracle steps the GRUCell.
    b, t, n, f = 2, 7, 3, 4
    enc = MultiAgentGRUEncoder(f, hidden_size=5, n_actions=2)
    seq = _sequence(b, t, n, f, 2)
    with set_recurrent_mode(True):
        fused = enc(seq.clone())["agents", "history"]
    x = torch.relu(enc.embed(torch.cat([seq["agents", "observation"], seq["agents", "prev_action"]], -1)))
    h, steps = torch.zeros(b, n, 5), []
    for k in range(t):
        h = enc.cell(x[:, k].reshape(-1, 5), h.reshape(-1, 5)).view(b, n, 5)
        steps.append(h)
    stepped = torch.stack(steps, 1)
    torch.testing.assert_close(fused, stepped, rtol=0, atol=1e-6)
    weights = torch.randn_like(fused)
    grads_fused = torch.autograd.grad((fused * weights).sum(), list(enc.parameters()))
    grads_step = torch.autograd.grad((stepped * weights).sum(), list(enc.parameters()))
    for g_fused, g_step in zip(grads_fused, grads_step, strict=True):
        torch.testing.assert_close(g_fused, g_step, rtol=1e-5, atol=1e-6)


def test_sequence_mode_starts_from_the_stored_state():
    enc = MultiAgentGRUEncoder(2, hidden_size=3)
    seq = _sequence(2, 4, 3, 2)
    seq["is_init"][:] = False
    seq["agents", "rnn_hidden"] = torch.randn(2, 4, 3, 3)
    with set_recurrent_mode(True):
        out = enc(seq.clone())["agents", "history"]
    first = enc(seq[:, 0].clone())["agents", "history"]
    torch.testing.assert_close(out[:, 0], first)


def test_encoder_shares_parameters_across_agents_and_team_sizes():
    enc = MultiAgentGRUEncoder(4, hidden_size=5)
    obs = torch.randn(4)
    td = TensorDict({"agents": TensorDict({"observation": obs.expand(3, 7, 4)}, [3, 7])}, [3])
    out = enc(td)["agents", "history"]
    # same observation, same (zero) state -> same history for every agent and every batch entry
    assert torch.allclose(out, out[:1, :1].expand_as(out))
    big = TensorDict({"agents": TensorDict({"observation": torch.randn(2, 11, 4)}, [2, 11])}, [2])
    assert enc(big)["agents", "history"].shape == (2, 11, 5)


def test_encoder_rejects_wrong_observation_size():
    enc = MultiAgentGRUEncoder(4)
    td = TensorDict({"agents": TensorDict({"observation": torch.randn(2, 3, 5)}, [2, 3])}, [2])
    with pytest.raises(ValueError, match=r"observation.*\(2, 3, 5\).*4"):
        enc(td)


@pytest.mark.parametrize("graph", [CoordinationGraph.full(3), CoordinationGraph(4, [(2, 0), (1, 3), (3, 0)])])
@pytest.mark.parametrize("hidden_layers", [(), (7,)])
@pytest.mark.parametrize("rank", [None, 2])
def test_payoffs_are_the_symmetrised_head_outputs(rank, hidden_layers, graph):
    head = PayoffHead(4, 3, graph, rank=rank, hidden_layers=hidden_layers)
    h = torch.randn(2, graph.n_agents, 4, requires_grad=True)
    p = head(h)
    expected = []
    for i, j in graph.pairs():
        f_ij = head.net(torch.cat([h[:, i], h[:, j]], -1))
        f_ji = head.net(torch.cat([h[:, j], h[:, i]], -1))
        if rank is None:
            f_ij, f_ji = f_ij.view(2, 3, 3), f_ji.view(2, 3, 3)
        else:
            lr_ij, lr_ji = f_ij.view(2, rank, 2, 3), f_ji.view(2, rank, 2, 3)
            f_ij = torch.einsum("bki,bkj->bij", lr_ij[:, :, 0], lr_ij[:, :, 1])
            f_ji = torch.einsum("bki,bkj->bij", lr_ji[:, :, 0], lr_ji[:, :, 1])
        # rows = action of edges_from (i), columns = action of edges_to (j)
        expected.append(0.5 * (f_ij + f_ji.transpose(-1, -2)))
    expected = torch.stack(expected, 1)
    torch.testing.assert_close(p, expected)
    # ... with the same gradients (the head's fast paths are only rearrangements of the sum)
    weights = torch.randn_like(p)
    got = torch.autograd.grad((p * weights).sum(), [h, *head.parameters()])
    want = torch.autograd.grad((expected * weights).sum(), [h, *head.parameters()])
    for g_got, g_want in zip(got, want, strict=True):
        torch.testing.assert_close(g_got, g_want)
    # Swapping the two agents' histories of an edge transposes its payoff matrix.
    i, j = graph.pairs()[0]
    order = list(range(graph.n_agents))
    order[i], order[j] = j, i
    torch.testing.assert_close(head(h[:, order])[:, 0], p[:, 0].transpose(-1, -2))


def test_payoff_head_rejects_bad_rank():
    with pytest.raises(ValueError, match="rank=0"):
        PayoffHead(4, 3, CoordinationGraph.full(2), rank=0)


def test_value_network_state_dict_is_graph_independent_and_groups_cover_all_parameters():
    net5 = DCGValueNetwork(6, 4, CoordinationGraph.full(5), hidden_size=8, state_size=7, last_action=True)
    net8 = DCGValueNetwork(6, 4, CoordinationGraph.cycle(8), hidden_size=8, state_size=7, last_action=True)
    net8.load_state_dict(net5.state_dict())
    groups = net5.parameter_groups()
    assert set(groups) == {"encoder", "utility", "payoff", "state_value"}
    names = [n for n, _ in net5.named_parameters()]
    assert sorted(sum(groups.values(), [])) == sorted(names)
    assert all(".embed." in n or ".cell." in n for n in groups["encoder"])


def test_value_network_writes_documented_keys_and_shapes():
    net = DCGValueNetwork(6, 4, CoordinationGraph.star(5), hidden_size=8, state_size=3)
    td = TensorDict(
        {"agents": TensorDict({"observation": torch.randn(2, 5, 6)}, [2, 5]), "state": torch.randn(2, 3)}, [2]
    )
    out = net(td)
    assert out["agents", "utilities"].shape == (2, 5, 4)
    assert out["payoffs"].shape == (2, 4, 4, 4)
    assert out["state_value"].shape == (2, 1)
    assert out["next", "agents", "rnn_hidden"].shape == (2, 5, 8)


def test_value_network_rejects_bad_arguments():
    with pytest.raises(ValueError, match="graph"):
        DCGValueNetwork(6, 4, [(0, 1)])
    with pytest.raises(ValueError, match="n_actions=0"):
        DCGValueNetwork(6, 0, CoordinationGraph.full(2))
    with pytest.raises(ValueError, match="hidden_size=0"):
        DCGValueNetwork(6, 3, CoordinationGraph.full(2), hidden_size=0)
