"""QTRAN-base's three terms against an oracle from the definitions (pymarl's qtran_learner): the
agents run one acting step at a time, Q_jt and V_jt are evaluated on hand-built one-hot actions."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from c3f.modules import GRUAgentNetwork, QTranJointNetwork
from c3f.objectives import QTranLoss, QTranNetwork
from c3f.testing import fake_episodes, stepwise_agent_outputs

B, T, N, F, A, S, H = 3, 5, 3, 4, 4, 6, 8
GAMMA = 0.9


def make_loss(opt_weight: float = 1.0, nopt_weight: float = 0.1) -> QTranLoss:
    torch.manual_seed(0)
    network = QTranNetwork(GRUAgentNetwork(F, A, hidden_size=H), QTranJointNetwork(H, A, S, embed_dim=16))
    loss = QTranLoss(network, opt_weight=opt_weight, nopt_weight=nopt_weight)
    loss.make_value_estimator(gamma=GAMMA)
    SoftUpdate(loss, tau=0.5)
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    return loss


def oracle(loss: QTranLoss, td: TensorDict) -> dict[str, torch.Tensor]:
    online, target = loss.value_network_params.data, loss.target_value_network_params.data
    net = loss.value_network

    def run(params):
        with params.to_module(net):
            return stepwise_agent_outputs(net.agents, td)

    def joint(params, state, history, actions):
        with params.to_module(net), torch.no_grad():
            return net.mixer(state, history, torch.eye(A)[actions])

    now, nxt_target = run(online), run(target)
    mask = td["collector", "mask"].float()
    avail, next_avail = td["agents", "action_mask"], td["next", "agents", "action_mask"]
    a_star = now["next_q"].masked_fill(~next_avail, -1e9).argmax(-1)  # online choice (double Q)
    next_q_jt, _ = joint(target, td["next", "state"], nxt_target["next_history"], a_star)
    r, alive = td["next", "reward"].squeeze(-1), (~td["next", "terminated"].squeeze(-1)).float()
    y = r + GAMMA * alive * next_q_jt
    q_jt, v = joint(online, td["state"], now["history"], td["agents", "action"])
    greedy = now["q"].masked_fill(~avail, -1e9).argmax(-1)
    max_q = now["q"].gather(-1, greedy.unsqueeze(-1)).squeeze(-1).sum(-1)
    greedy_q_jt, _ = joint(online, td["state"], now["history"], greedy)
    chosen = now["q"].gather(-1, td["agents", "action"].unsqueeze(-1)).squeeze(-1).sum(-1)

    def mean(x):
        return (x * mask).sum() / mask.sum()

    return {
        "td_loss": mean((q_jt - y) ** 2),
        "opt_loss": mean((max_q - greedy_q_jt + v) ** 2),
        "nopt_loss": mean((chosen - q_jt + v).clamp(max=0) ** 2),
        "nopt_values": chosen - q_jt + v,
    }


@pytest.mark.parametrize("pad_from", [None, 3])
def test_three_terms_equal_the_oracle(pad_from):
    loss = make_loss()
    td = fake_episodes(B, T, N, A, F, S, pad_from=pad_from)
    # Shift V_jt so that about half of the L_nopt values are negative: both sides of the clamp count.
    with torch.no_grad():
        loss.value_network_params["mixer", "V", "4", "bias"] -= oracle(loss, td)["nopt_values"].median()
    out = loss(td)
    expected = oracle(loss, td)
    values = expected.pop("nopt_values")
    assert (values < 0).any() and (values > 0).any(), "the case must exercise both sides of the clamp"
    for key, value in expected.items():
        torch.testing.assert_close(out[key], value, rtol=1e-5, atol=1e-6, msg=key)
    total = expected["td_loss"] + 1.0 * expected["opt_loss"] + 0.1 * expected["nopt_loss"]
    torch.testing.assert_close(out["loss"], total, rtol=1e-5, atol=1e-6)


def test_weights_scale_the_terms():
    td = fake_episodes(B, T, N, A, F, S)
    out = make_loss(opt_weight=0.0, nopt_weight=2.0)(td)
    torch.testing.assert_close(out["loss"], out["td_loss"] + 2.0 * out["nopt_loss"])


def test_only_the_td_term_trains_q_jt():
    # L_opt and L_nopt hold Q_jt constant (pymarl's .detach()): their gradient reaches the agents
    # and V_jt, never Q_jt's networks.
    td = fake_episodes(B, T, N, A, F, S)
    loss = make_loss()
    with torch.no_grad():  # half of the L_nopt values negative, so that L_nopt has a gradient
        loss.value_network_params["mixer", "V", "4", "bias"] -= oracle(loss, td)["nopt_values"].median()
    full = loss(td)["loss"]
    loss.opt_weight = loss.nopt_weight = 0.0
    td_only = loss(td)["loss"]
    keys = list(loss.value_network_params.keys(True, True))
    grads = torch.autograd.grad(
        full - td_only, [loss.value_network_params[k] for k in keys], allow_unused=True
    )
    grads = {k: torch.zeros(()) if g is None else g.abs().max() for k, g in zip(keys, grads, strict=True)}
    joint_q = [k for k in keys if k[:2] in (("mixer", "Q"), ("mixer", "action_encoding"))]
    assert joint_q and all(grads[k] < 1e-6 for k in joint_q)
    assert all(grads[k] > 0 for k in keys if k[:2] == ("mixer", "V"))
    assert all(grads[k] > 0 for k in keys if k[0] == "agents")


def test_bad_inputs_name_the_argument():
    agents, joint = GRUAgentNetwork(F, A, hidden_size=H), QTranJointNetwork(H, A, S)
    with pytest.raises(ValueError, match="value_network is a GRUAgentNetwork"):
        QTranLoss(agents)
    with pytest.raises(ValueError, match="opt_weight=-1"):
        QTranLoss(QTranNetwork(agents, joint), opt_weight=-1)
    with pytest.raises(ValueError, match="joint is a GRUAgentNetwork"):
        QTranNetwork(agents, agents)
    with pytest.raises(ValueError, match="state has shape"):
        joint(torch.zeros(2, S + 1), torch.zeros(2, N, H), torch.zeros(2, N, A))
