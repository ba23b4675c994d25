"""ValueDecompositionLoss (IQL / VDN / QMIX; GRU and UPDeT agents) against an oracle written step by
step from the definitions: the agents run one step at a time (acting mode), the double-Q bootstrap and the
mixers are computed by hand, the TD target by the textbook formula."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from c3f.envs.conventions import EntitySlots
from c3f.modules.agents import GRUAgentNetwork
from c3f.modules.mixers import QMixer, SumMixer
from c3f.modules.updet import UPDeTAgentNetwork
from c3f.objectives import ValueDecompositionLoss, ValueDecompositionNetwork
from c3f.testing import fake_episodes, stepwise_agent_outputs

B, T, N, F, A, S = 3, 5, 3, 4, 4, 6
GAMMA = 0.9


def episodes(seed: int = 0, pad_from: int | None = None) -> TensorDict:
    return fake_episodes(B, T, N, A, F, S, seed=seed, pad_from=pad_from)


def make_agents(kind: str):
    if kind == "updet":  # two entity kinds in F = 4 features: the agent itself and one other
        entities = {"self": EntitySlots(0, 1, 2), "other": EntitySlots(2, 1, 2, presence=0)}
        return UPDeTAgentNetwork(entities, F, A, embed_dim=8, heads=2, depth=1)
    return GRUAgentNetwork(F, A, hidden_size=8)


def make_loss(mixer: str, seed: int = 0, agents: str = "gru") -> ValueDecompositionLoss:
    torch.manual_seed(seed)
    agents = make_agents(agents)
    module = {"iql": None, "vdn": SumMixer(), "qmix": QMixer(N, S, embed_dim=5, hypernet_embed=7)}[mixer]
    loss = ValueDecompositionLoss(ValueDecompositionNetwork(agents, module))
    loss.make_value_estimator(gamma=GAMMA)
    SoftUpdate(loss, tau=0.5)
    # Target parameters away from the online ones, so that double Q is visible.
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    return loss


def stepwise_q(loss: ValueDecompositionLoss, td: TensorDict, params) -> tuple[torch.Tensor, torch.Tensor]:
    """Q_t [B, T, N, A] and Q at the next observation [B, T, N, A], one acting step at a time."""
    with params.to_module(loss.value_network):
        out = stepwise_agent_outputs(loss.value_network.agents, td)
    return out["q"], out["next_q"]


def oracle(loss: ValueDecompositionLoss, td: TensorDict, mixer: str) -> torch.Tensor:
    online, target = loss.value_network_params.data, loss.target_value_network_params.data
    q, q_next_online = stepwise_q(loss, td, online)
    _, q_next_target = stepwise_q(loss, td, target)
    chosen = q.gather(-1, td["agents", "action"].unsqueeze(-1)).squeeze(-1)  # [B, T, N]
    available = td["next", "agents", "action_mask"]
    a_star = q_next_online.masked_fill(~available, -1e9).argmax(-1, keepdim=True)
    boot = q_next_target.gather(-1, a_star).squeeze(-1)  # [B, T, N]
    r = td["next", "reward"].squeeze(-1)
    alive = (~td["next", "terminated"].squeeze(-1)).float()
    mask = td["collector", "mask"].float()

    def qmix(params, values, state):  # the mixer's formula, written out
        with params.to_module(loss.value_network), torch.no_grad():
            m = loss.value_network.mixer
            w1 = m.hyper_w_1(state).abs().view(*values.shape[:-1], N, 5)
            b1 = m.hyper_b_1(state)
            hidden = torch.nn.functional.elu(torch.einsum("...n,...ne->...e", values, w1) + b1)
            w2 = m.hyper_w_final(state).abs()
            return (hidden * w2).sum(-1) + m.V(state).squeeze(-1)

    if mixer == "iql":
        y = r.unsqueeze(-1) + GAMMA * alive.unsqueeze(-1) * boot
        err = (chosen - y) ** 2 * mask.unsqueeze(-1)
        return err.sum() / (mask.sum() * N)
    if mixer == "vdn":
        q_tot, next_tot = chosen.sum(-1), boot.sum(-1)
    else:
        q_tot, next_tot = qmix(online, chosen, td["state"]), qmix(target, boot, td["next", "state"])
    y = r + GAMMA * alive * next_tot
    return (((q_tot - y) ** 2) * mask).sum() / mask.sum()


@pytest.mark.parametrize("agents", ["gru", "updet"])
@pytest.mark.parametrize("mixer", ["iql", "vdn", "qmix"])
@pytest.mark.parametrize("pad_from", [None, 3])
def test_loss_equals_stepwise_oracle(mixer, pad_from, agents):
    loss = make_loss(mixer, agents=agents)
    td = episodes(pad_from=pad_from)
    out = loss(td)
    torch.testing.assert_close(out["loss"], oracle(loss, td, mixer), rtol=1e-5, atol=1e-6)


def test_double_q_uses_online_choice_and_target_value():
    # With online == target the bootstrap is max_a Q(s', a); with them apart, it is not
    # max_a Q_target (the oracle picks a* online): the test above would fail for a target argmax.
    loss = make_loss("vdn")
    td = episodes()
    online = loss.value_network_params.data
    target = loss.target_value_network_params.data
    _, next_online = stepwise_q(loss, td, online)
    _, next_target = stepwise_q(loss, td, target)
    available = td["next", "agents", "action_mask"]
    online_choice = next_online.masked_fill(~available, -1e9).argmax(-1)
    target_choice = next_target.masked_fill(~available, -1e9).argmax(-1)
    assert (online_choice != target_choice).any(), "the case must tell the two bootstraps apart"


def test_unavailable_next_actions_are_not_bootstrapped():
    loss = make_loss("iql")
    td = episodes()
    base = loss(td)["loss"]
    # Make every next action but 0 unavailable: the bootstrap must be Q_target(s', 0).
    td["next", "agents", "action_mask"][..., 1:] = False
    restricted = loss(td)["loss"]
    assert not torch.isclose(base, restricted)
    torch.testing.assert_close(restricted, oracle(loss, td, "iql"), rtol=1e-5, atol=1e-6)


def test_gradient_reaches_agents_and_mixer_not_target():
    loss = make_loss("qmix")
    loss(episodes())["loss"].backward()
    for key, p in loss.value_network_params.items(True, True):
        assert p.grad is not None and p.grad.abs().sum() > 0, key
    for p in loss.target_value_network_params.values(True, True):
        assert p.grad is None


def test_parameter_groups_cover_every_parameter_once():
    loss = make_loss("qmix")
    groups = loss.parameter_groups()
    keys = [k for ks in groups.values() for k in ks]
    assert sorted(keys) == sorted(loss.value_network_params.keys(True, True))
    assert set(groups) == {"encoder", "utility", "mixer"}
    assert all(k[0] == "mixer" for k in groups["mixer"])


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="value_network is a GRUAgentNetwork"):
        ValueDecompositionLoss(GRUAgentNetwork(F, A))
    with pytest.raises(ValueError, match="loss_function='huber'"):
        ValueDecompositionLoss(ValueDecompositionNetwork(GRUAgentNetwork(F, A)), loss_function="huber")
    with pytest.raises(ValueError, match="expected sequences"):
        make_loss("vdn")(episodes()[:, 0])
