"""DICG's implicit coordination graph against a loop-by-loop restatement of the paper's equations,
and its symmetries; the shared algorithm contract is in ``test_conformance.py``."""

import numpy as np
import pytest
import torch

from c3f.algorithms import DICG, DICGConfig
from c3f.envs import make_task
from c3f.modules import DICGHead


def oracle(head: DICGHead, e: np.ndarray) -> np.ndarray:
    """``[N, H] -> [N, A]`` with explicit loops: M_ij = exp(e_i W_a e_j) / sum_k exp(e_i W_a e_k),
    E' = relu(M E W_l) per layer, Q_i = utility(e_i + E_i^(L))."""
    w_a = head.attention.weight.detach().double().numpy()  # Linear: x @ W^T
    n = e.shape[0]
    scores = np.array([[e[i] @ w_a.T @ e[j] for j in range(n)] for i in range(n)])
    m = np.exp(scores - scores.max(1, keepdims=True))
    m /= m.sum(1, keepdims=True)
    x = e
    for conv in head.convolutions:
        w = conv.weight.detach().double().numpy()
        mixed = np.array([sum(m[i, j] * x[j] for j in range(n)) for i in range(n)])
        x = np.maximum(mixed @ w.T, 0.0)
    out = e + x if head.residual else x
    (util,) = head.utility.net  # one linear layer (no hidden layers)
    return (
        torch.from_numpy(out).to(torch.float64) @ util.weight.detach().double().T
        + util.bias.detach().double()
    ).numpy()


@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("layers", [1, 2, 3])
def test_the_head_against_the_loop_oracle(layers, residual):
    torch.manual_seed(layers)
    head = DICGHead(6, 4, gcn_layers=layers, residual=residual).double()
    e = torch.randn(5, 6, dtype=torch.float64)
    np.testing.assert_allclose(head(e).detach().numpy(), oracle(head, e.numpy()), rtol=1e-10, atol=1e-10)
    # batched == one by one
    batch = torch.randn(3, 2, 5, 6, dtype=torch.float64)
    one_by_one = torch.stack([torch.stack([head(b) for b in row]) for row in batch])
    torch.testing.assert_close(head(batch), one_by_one)


def test_permuting_the_agents_permutes_their_q_values():
    torch.manual_seed(0)
    head = DICGHead(8, 3)
    e = torch.randn(4, 8)
    perm = torch.tensor([2, 0, 3, 1])
    torch.testing.assert_close(head(e[perm]), head(e)[perm])
    m = head.adjacency(e)
    torch.testing.assert_close(head.adjacency(e[perm]), m[perm][:, perm])


def test_every_agent_reads_every_other_through_the_graph():
    torch.manual_seed(0)
    head = DICGHead(8, 3)
    e = torch.randn(4, 8, requires_grad=True)
    q = head(e)
    grad = torch.autograd.grad(q[0].sum(), e)[0]
    assert (grad.abs().sum(-1) > 0).all(), "agent 0's Q-values depend on every agent's embedding"


def test_the_algorithm_builds_the_graph_and_its_mixer():
    env = make_task("navigation", "2x2").make_env()
    vdn = DICG(DICGConfig(hidden_size=8)).build(env)
    assert vdn.loss.mixer_kind == "SumMixer"
    qmix = DICG(DICGConfig(hidden_size=8, mixer="qmix", gcn_layers=1)).build(env)
    assert qmix.loss.mixer_kind == "QMixer" and sorted(qmix.loss.parameter_groups()) == [
        "encoder",
        "mixer",
        "utility",
    ]
    names = dict(qmix.loss.named_parameters())
    assert any("convolutions.0" in k for k in names) and not any("convolutions.1" in k for k in names)
    assert any("attention" in k for k in names)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gcn_layers": 0}, "gcn_layers=0"),
        ({"residual": "yes"}, "residual='yes'"),
        ({"mixer": "qtran"}, "mixer='qtran'; expected 'vdn' or 'qmix'"),
    ],
)
def test_bad_settings_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DICGConfig(**kwargs)
    with pytest.raises(ValueError, match="gcn_layers=0"):
        DICGHead(4, 2, gcn_layers=0)
