"""ValueDecompositionLoss (IQL / VDN / QMIX) against an oracle written step by step from the
definitions: the agents run one GRU step at a time (acting mode), the double-Q bootstrap and the
mixers are computed by hand, the TD target by the textbook formula."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import SoftUpdate

from c3f.modules.agents import GRUAgentNetwork
from c3f.modules.mixers import QMixer, SumMixer
from c3f.objectives import ValueDecompositionLoss, ValueDecompositionNetwork

B, T, N, F, A, S = 3, 5, 3, 4, 4, 6
GAMMA = 0.9


def episodes(seed: int = 0, pad_from: int | None = None) -> TensorDict:
    """[B, T] episodes with random observations, state, rewards and available actions; episode 0
    terminates at its last step, the others are cut by the time limit. ``pad_from``: steps from
    there on are padding (mask False)."""
    g = torch.Generator().manual_seed(seed)

    def agents():
        mask = torch.rand(B, T, N, A, generator=g) > 0.3
        mask[..., 0] = True  # one action always available
        return TensorDict(
            {"observation": torch.randn(B, T, N, F, generator=g), "action_mask": mask}, [B, T, N]
        )

    now, nxt = agents(), agents()
    action = torch.stack(
        [torch.multinomial(m.float().view(-1, A), 1, generator=g).view(B, T, N) for m in [now["action_mask"]]]
    )[0]
    now["action"] = action
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    done[:, -1] = True
    terminated = torch.zeros(B, T, 1, dtype=torch.bool)
    terminated[0, -1] = True
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    mask = torch.ones(B, T, dtype=torch.bool)
    if pad_from is not None:
        mask[:, pad_from:] = False
    return TensorDict(
        {
            "agents": now,
            "state": torch.randn(B, T, S, generator=g),
            "is_init": is_init,
            "collector": TensorDict({"mask": mask}, [B, T]),
            "next": TensorDict(
                {
                    "agents": nxt,
                    "state": torch.randn(B, T, S, generator=g),
                    "reward": torch.randn(B, T, 1, generator=g),
                    "done": done,
                    "terminated": terminated,
                },
                [B, T],
            ),
        },
        [B, T],
    )


def make_loss(mixer: str, seed: int = 0) -> ValueDecompositionLoss:
    torch.manual_seed(seed)
    agents = GRUAgentNetwork(F, A, hidden_size=8)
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
    agents = loss.value_network.agents
    q_now, q_next = [], []
    with params.to_module(loss.value_network), torch.no_grad(), set_recurrent_mode(False):
        h = torch.zeros(B, N, 8)
        for t in range(T):
            step = TensorDict(
                {
                    "agents": TensorDict(
                        {"observation": td["agents", "observation"][:, t], "rnn_hidden": h}, [B, N]
                    )
                },
                [B],
            )
            out = agents(step)
            h = out["next", "agents", "rnn_hidden"]
            q_now.append(out["agents", "action_value"])
            nxt = TensorDict(
                {
                    "agents": TensorDict(
                        {"observation": td["next", "agents", "observation"][:, t], "rnn_hidden": h}, [B, N]
                    )
                },
                [B],
            )
            q_next.append(agents(nxt)["agents", "action_value"])
    return torch.stack(q_now, 1), torch.stack(q_next, 1)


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


@pytest.mark.parametrize("mixer", ["iql", "vdn", "qmix"])
@pytest.mark.parametrize("pad_from", [None, 3])
def test_loss_equals_stepwise_oracle(mixer, pad_from):
    loss = make_loss(mixer)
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
