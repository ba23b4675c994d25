"""The QMIX and VDN mixers, the GRU agent network and the per-agent greedy selector."""

import pytest
import torch
from tensordict import TensorDict

from c3f.modules import GreedyActionSelector, GRUAgentNetwork, QMixer, SumMixer


def test_qmixer_is_monotonic_in_every_agent_value():
    torch.manual_seed(0)
    mixer = QMixer(4, 6)
    values = torch.randn(64, 4, requires_grad=True)
    mixer(values, torch.randn(64, 6)).sum().backward()
    assert (values.grad >= 0).all()


def test_qmixer_two_layer_hypernetworks_have_pymarls_sizes():
    n, s, e, h = 5, 7, 32, 64
    mixer = QMixer(n, s, embed_dim=e, hypernet_embed=h)
    size = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    assert size(mixer.hyper_w_1) == (s * h + h) + (h * e * n + e * n)
    assert size(mixer.hyper_w_final) == (s * h + h) + (h * e + e)
    assert size(mixer.hyper_b_1) == s * e + e
    assert size(mixer.V) == (s * e + e) + (e + 1)
    one_layer = QMixer(n, s, embed_dim=e, hypernet_layers=1)
    assert size(one_layer.hyper_w_1) == s * e * n + e * n


def test_qmixer_equals_the_formula_on_a_hand_set_mixer():
    # One agent, embed 1, linear hypernets with hand-set weights: Q_tot = |w2| * elu(|w1| q + b1) + V.
    mixer = QMixer(1, 1, embed_dim=1, hypernet_layers=1)
    with torch.no_grad():
        mixer.hyper_w_1.weight.fill_(-2.0), mixer.hyper_w_1.bias.fill_(0.0)  # |w1| = 2 s
        mixer.hyper_w_final.weight.fill_(0.0), mixer.hyper_w_final.bias.fill_(-3.0)  # |w2| = 3
        mixer.hyper_b_1.weight.fill_(0.0), mixer.hyper_b_1.bias.fill_(-1.0)  # b1 = -1
        for p in mixer.V.parameters():
            p.zero_()
        mixer.V[2].bias.fill_(0.5)
    q, s = torch.tensor([[0.25], [2.0]]), torch.tensor([[1.0], [1.0]])
    x = 2.0 * q.squeeze(-1) - 1.0
    expected = 3.0 * torch.where(x > 0, x, torch.expm1(x)) + 0.5
    torch.testing.assert_close(mixer(q, s), expected)


def test_qmixer_bad_inputs():
    with pytest.raises(ValueError, match="hypernet_layers=3"):
        QMixer(2, 3, hypernet_layers=3)
    with pytest.raises(ValueError, match="n_agents=0"):
        QMixer(0, 3)
    with pytest.raises(ValueError, match="agent_values has shape"):
        QMixer(2, 3)(torch.zeros(4, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="state has shape"):
        QMixer(2, 3)(torch.zeros(4, 2), torch.zeros(4, 5))


def test_sum_mixer_sums_agents():
    torch.testing.assert_close(SumMixer()(torch.tensor([[1.0, -2.0, 4.0]])), torch.tensor([3.0]))


def test_agent_network_batched_equals_one_agent_at_a_time():
    torch.manual_seed(0)
    net = GRUAgentNetwork(3, 4, hidden_size=8, last_action=True)
    obs, prev = torch.randn(2, 5, 3), torch.nn.functional.one_hot(torch.randint(4, (2, 5)), 4).float()
    td = TensorDict({"agents": TensorDict({"observation": obs, "prev_action": prev}, [2, 5])}, [2])
    batched = net(td)["agents", "action_value"]
    for i in range(5):
        one = TensorDict(
            {
                "agents": TensorDict(
                    {"observation": obs[:, i : i + 1], "prev_action": prev[:, i : i + 1]}, [2, 1]
                )
            },
            [2],
        )
        torch.testing.assert_close(net(one)["agents", "action_value"][:, 0], batched[:, i])


def test_agent_network_parameter_groups():
    net = GRUAgentNetwork(3, 4, hidden_size=8)
    groups = net.parameter_groups()
    assert set(groups) == {"encoder", "utility"}
    assert sorted(n for names in groups.values() for n in names) == sorted(
        n for n, _ in net.named_parameters()
    )


def test_greedy_selector_respects_the_action_mask():
    q = torch.tensor([[5.0, 1.0, 2.0], [5.0, 1.0, 2.0]])
    mask = torch.tensor([[True, True, True], [False, True, True]])
    td = TensorDict({"agents": TensorDict({"action_value": q, "action_mask": mask}, [2])}, [])
    assert GreedyActionSelector()(td)["agents", "action"].tolist() == [0, 2]
    no_mask = TensorDict({"agents": TensorDict({"action_value": q}, [2])}, [])
    assert GreedyActionSelector(action_mask_key=None)(no_mask)["agents", "action"].tolist() == [0, 0]
