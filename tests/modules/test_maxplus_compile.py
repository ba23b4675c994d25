"""max_plus(compile=True) computes what the eager path does (slow: compilation takes seconds)."""

import pytest
import torch

from c3f.modules import CoordinationGraph, joint_q, max_plus


@pytest.mark.slow
@pytest.mark.parametrize("masked", [False, True])
def test_compiled_max_plus_matches_eager(masked):
    graph = CoordinationGraph.full(5)
    g = torch.Generator().manual_seed(3)
    u = torch.randn(500, 5, 5, generator=g)
    p = torch.randn(500, graph.n_edges, 5, 5, generator=g)
    mask = None
    if masked:
        mask = torch.rand(500, 5, 5, generator=g) < 0.7
        mask[..., 2] = True
    eager = max_plus(u, p, graph, action_mask=mask)
    compiled = max_plus(u, p, graph, action_mask=mask, compile=True)
    if mask is not None:
        assert mask.gather(-1, compiled.unsqueeze(-1)).all()
    same_value = (joint_q(u, p, graph, eager) - joint_q(u, p, graph, compiled)).abs() < 1e-5
    assert same_value.float().mean() >= 0.99
