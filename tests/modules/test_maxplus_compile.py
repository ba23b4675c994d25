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


@pytest.mark.slow
def test_the_compiled_max_plus_compiles_once_for_every_number_of_states():
    """The loss solves the bootstrap at a batch's real steps alone, a different number every
    update: one compilation serves them all (a recompilation per count would cost seconds each)."""
    graph = CoordinationGraph.full(4)
    g = torch.Generator().manual_seed(5)

    def states(b):
        mask = torch.rand(b, 4, 6, generator=g) < 0.7
        mask[..., 0] = True
        return torch.randn(b, 4, 6, generator=g), torch.randn(b, graph.n_edges, 6, 6, generator=g), mask

    u, p, mask = states(11)
    max_plus(u, p, graph, action_mask=mask, compile=True)  # compiles (or reuses) the graph
    with torch._dynamo.config.patch(error_on_recompile=True):
        for b in (12, 37, 2, 300):
            u, p, mask = states(b)
            compiled = max_plus(u, p, graph, action_mask=mask, compile=True)
            eager = max_plus(u, p, graph, action_mask=mask)
            same_value = (joint_q(u, p, graph, eager) - joint_q(u, p, graph, compiled)).abs() < 1e-5
            assert same_value.float().mean() >= 0.99, b
