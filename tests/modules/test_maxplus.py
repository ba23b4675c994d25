"""joint_q, max_plus and brute_force_argmax against independent oracles.

Oracles: hand arithmetic, pure-Python loops over ``.tolist()`` values, ``itertools.product``
enumeration, the brute-force search (itself checked against the enumeration), smaller static graphs
for edge masks, per-sample calls for batching, and the port of the DCG reference max-plus.

Max-plus can in principle tie, so solutions are compared on their joint VALUE (eq. 2) and only the
vast majority of the actions are required to match.
"""

import itertools
import math
import re

import pytest
import torch

import c3f.modules.maxplus as maxplus_module
from c3f.modules import CoordinationGraph, brute_force_argmax, joint_q, max_plus
from c3f.testing import reference_max_plus

# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def _instance(gen, batch, graph, a, dtype=torch.float32, mask_p=None, edge_p=None):
    """N(0,1) utilities and payoffs; optionally a random action mask (each agent keeps >= 1 action,
    chosen at random) and a random edge mask (each edge kept with probability ``edge_p``)."""
    n, e = graph.n_agents, graph.n_edges
    u = torch.randn(*batch, n, a, generator=gen, dtype=dtype)
    p = torch.randn(*batch, e, a, a, generator=gen, dtype=dtype)
    mask = None
    if mask_p is not None:
        mask = torch.rand(*batch, n, a, generator=gen) >= mask_p
        keep = torch.randint(a, (*batch, n, 1), generator=gen)
        mask.scatter_(-1, keep, True)
    edge_mask = None if edge_p is None else torch.rand(*batch, e, generator=gen) < edge_p
    return u, p, mask, edge_mask


def _py_joint_q(u, p, pairs, actions, edge_mask=None):
    """Eq. (2) for one sample, on nested Python lists."""
    n = len(u)
    value = sum(u[i][actions[i]] for i in range(n)) / n
    active = [e for e in range(len(pairs)) if edge_mask is None or edge_mask[e]]
    if active:
        value += sum(p[e][actions[pairs[e][0]]][actions[pairs[e][1]]] for e in active) / len(active)
    return value


def _py_argmax(u, p, pairs, mask=None, edge_mask=None):
    """Exhaustive search over the available joint actions of one sample: (value, actions)."""
    n, a = len(u), len(u[0])
    choices = [[k for k in range(a) if mask is None or mask[i][k]] for i in range(n)]
    best = max(itertools.product(*choices), key=lambda acts: _py_joint_q(u, p, pairs, acts, edge_mask))
    return _py_joint_q(u, p, pairs, best, edge_mask), list(best)


def _masked_argmax_oracle(u, mask):
    """Per-agent argmax over available actions, by a Python loop."""
    out = []
    for i, row in enumerate(u.tolist()):
        avail = [k for k in range(len(row)) if mask is None or bool(mask[i][k])]
        out.append(max(avail, key=lambda k, row=row: row[k]))
    return out


def _assert_never_masked(actions, mask):
    assert actions.dtype == torch.long
    assert bool(mask.gather(-1, actions.unsqueeze(-1)).all()), "a masked action was chosen"


_GRAPHS = {
    "full": CoordinationGraph.full,
    "cycle": CoordinationGraph.cycle,
    "line": CoordinationGraph.line,
    "star": CoordinationGraph.star,
}

# ---------------------------------------------------------------------------------------------
# joint_q
# ---------------------------------------------------------------------------------------------

# Three agents on a line: edges e0 = (0, 1), e1 = (1, 2); A = 2. Payoffs are asymmetric so that the
# row/column convention (row = action of edges_from) is pinned down.
_U = torch.tensor([[1.0, 2.0], [3.0, -1.0], [0.5, 4.0]])
_P = torch.tensor(
    [
        [[0.0, 6.0], [-2.0, 1.0]],  # e0: rows a_0, columns a_1
        [[10.0, 3.0], [7.0, -5.0]],  # e1: rows a_1, columns a_2
    ]
)
_LINE3 = CoordinationGraph.line(3)


@pytest.mark.parametrize(
    ("actions", "edge_mask", "expected"),
    [
        # a = (0, 1, 1): utilities (1 + -1 + 4) / 3 = 4/3; payoffs (P0[0, 1] + P1[1, 1]) / 2 = (6 - 5) / 2
        ([0, 1, 1], None, 4 / 3 + 0.5),
        # a = (1, 0, 0): utilities (2 + 3 + 0.5) / 3 = 11/6; payoffs (P0[1, 0] + P1[0, 0]) / 2 = (-2 + 10) / 2
        ([1, 0, 0], None, 11 / 6 + 4.0),
        # a = (1, 0, 1): utilities (2 + 3 + 4) / 3 = 3; payoffs (P0[1, 0] + P1[0, 1]) / 2 = (-2 + 3) / 2
        ([1, 0, 1], None, 3.0 + 0.5),
        # only e1 active: mean over ONE edge: (2 + 3 + 0.5) / 3 + P1[0, 0] = 11/6 + 10
        ([1, 0, 0], [False, True], 11 / 6 + 10.0),
        # only e0 active: (1 + -1 + 4) / 3 + P0[0, 1] = 4/3 + 6
        ([0, 1, 1], [True, False], 4 / 3 + 6.0),
        # no active edge: the payoff term is 0, not nan: (1 + -1 + 4) / 3
        ([0, 1, 1], [False, False], 4 / 3),
    ],
    ids=["all-edges-a011", "all-edges-a100", "all-edges-a101", "only-e1", "only-e0", "no-edge"],
)
def test_joint_q_hand_computed(actions, edge_mask, expected):
    mask = None if edge_mask is None else torch.tensor(edge_mask)
    value = joint_q(_U, _P, _LINE3, torch.tensor(actions), edge_mask=mask)
    assert value.shape == ()
    assert value.item() == pytest.approx(expected, abs=1e-6)


def test_joint_q_payoff_orientation_row_is_edges_from():
    # Edge (0, 1) with payoff 10 at [a_0 = 0, a_1 = 1] only; utilities zero.
    graph = CoordinationGraph.full(2)
    p = torch.tensor([[[0.0, 10.0], [0.0, 0.0]]])
    u = torch.zeros(2, 2)
    assert joint_q(u, p, graph, torch.tensor([0, 1])).item() == 10.0
    assert joint_q(u, p, graph, torch.tensor([1, 0])).item() == 0.0


@pytest.mark.parametrize("kind", ["full", "cycle", "star"])
@pytest.mark.parametrize("with_edge_mask", [False, True])
def test_joint_q_matches_python_loop_on_random_batches(kind, with_edge_mask):
    gen = torch.Generator().manual_seed(2)
    graph, a = _GRAPHS[kind](5), 4
    u, p, _, edge_mask = _instance(gen, (2, 3), graph, a, edge_p=0.5 if with_edge_mask else None)
    if with_edge_mask:
        edge_mask[0, 0] = False  # at least one sample without any active edge
    actions = torch.randint(a, (2, 3, 5), generator=gen)
    value = joint_q(u, p, graph, actions, edge_mask=edge_mask)
    assert value.shape == (2, 3) and value.dtype == torch.float32
    for b in itertools.product(range(2), range(3)):
        em = None if edge_mask is None else edge_mask[b].tolist()
        expected = _py_joint_q(u[b].tolist(), p[b].tolist(), graph.pairs(), actions[b].tolist(), em)
        assert value[b].item() == pytest.approx(expected, abs=1e-5), b


def test_joint_q_gradients_are_the_eq2_weights():
    gen = torch.Generator().manual_seed(3)
    graph, a = CoordinationGraph.full(4), 3  # 6 edges
    u, p, _, _ = _instance(gen, (2,), graph, a)
    u.requires_grad_(True)
    p.requires_grad_(True)
    actions = torch.randint(a, (2, 4), generator=gen)
    edge_mask = torch.tensor([[True, False, True, True, False, False], [True] * 6])
    joint_q(u, p, graph, actions, edge_mask=edge_mask).sum().backward()
    # d Q / d u[i, a_i] = 1/n, zero elsewhere.
    expected_u = torch.zeros(2, 4, a)
    expected_u.scatter_(-1, actions.unsqueeze(-1), 1 / 4)
    torch.testing.assert_close(u.grad, expected_u)
    # d Q / d p[e, a_from, a_to] = 1 / |active edges| on active edges, zero elsewhere.
    expected_p = torch.zeros(2, 6, a, a)
    for b in range(2):
        n_active = int(edge_mask[b].sum())
        for e, (i, j) in enumerate(graph.pairs()):
            if edge_mask[b, e]:
                expected_p[b, e, actions[b, i], actions[b, j]] = 1 / n_active
    torch.testing.assert_close(p.grad, expected_p)


# ---------------------------------------------------------------------------------------------
# brute_force_argmax (the oracle) against itertools.product enumeration
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "n", "a", "mask_p", "edge_p"),
    [
        ("full", 3, 3, None, None),
        ("full", 3, 3, 0.4, None),
        ("cycle", 4, 2, None, 0.6),
        ("full", 4, 3, 0.3, 0.5),
        ("line", 2, 4, None, None),
    ],
)
def test_brute_force_matches_itertools_enumeration(kind, n, a, mask_p, edge_p):
    gen = torch.Generator().manual_seed(4)
    graph = _GRAPHS[kind](n)
    u, p, mask, edge_mask = _instance(gen, (6,), graph, a, mask_p=mask_p, edge_p=edge_p)
    result = brute_force_argmax(u, p, graph, action_mask=mask, edge_mask=edge_mask)
    assert result.shape == (6, n) and result.dtype == torch.long
    for b in range(6):
        m = None if mask is None else mask[b].tolist()
        em = None if edge_mask is None else edge_mask[b].tolist()
        best_value, best_actions = _py_argmax(u[b].tolist(), p[b].tolist(), graph.pairs(), m, em)
        got = _py_joint_q(u[b].tolist(), p[b].tolist(), graph.pairs(), result[b].tolist(), em)
        assert got == pytest.approx(best_value, abs=1e-5), b
        assert result[b].tolist() == best_actions, b  # continuous random values: a unique optimum


def test_brute_force_limit_on_joint_actions():
    graph = CoordinationGraph.empty(7)
    with pytest.raises(ValueError, match=r"utilities has shape \(7, 8\).*8\*\*7.*at most 1000000"):
        brute_force_argmax(torch.zeros(7, 8), torch.zeros(0, 8, 8), graph)
    # Exactly 10**6 joint actions is still allowed ("above 10**6" raises).
    u = torch.randn(6, 10)
    result = brute_force_argmax(u, torch.zeros(0, 10, 10), CoordinationGraph.empty(6))
    assert result.tolist() == u.argmax(-1).tolist()


# ---------------------------------------------------------------------------------------------
# max_plus against brute force
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "n", "a"),
    [("line", 2, 6), ("line", 5, 4), ("line", 8, 3), ("star", 3, 5), ("star", 6, 4)],
)
@pytest.mark.parametrize("masked", [False, True])
def test_max_plus_is_exact_on_trees(kind, n, a, masked):
    gen = torch.Generator().manual_seed(5)
    graph = _GRAPHS[kind](n)
    u, p, mask, _ = _instance(gen, (300,), graph, a, mask_p=0.4 if masked else None)
    exact = brute_force_argmax(u, p, graph, action_mask=mask)
    best = joint_q(u, p, graph, exact)
    # A tree's diameter is at most 7 here, below the default 8 iterations: both the anytime
    # result and the last iteration's beliefs are exact.
    for anytime in (True, False):
        result = max_plus(u, p, graph, action_mask=mask, anytime=anytime)
        assert result.shape == (300, n) and result.dtype == torch.long
        torch.testing.assert_close(joint_q(u, p, graph, result), best, atol=1e-5, rtol=0)
        agree = (result == exact).all(-1).float().mean().item()
        assert agree >= 0.99, (anytime, agree)
        if mask is not None:
            _assert_never_masked(result, mask)


def test_max_plus_full_graph_n6_a6_optimality_rate():
    gen = torch.Generator().manual_seed(6)
    graph = CoordinationGraph.full(6)
    u, p, _, _ = _instance(gen, (1000,), graph, 6)
    best = joint_q(u, p, graph, brute_force_argmax(u, p, graph))
    anytime = joint_q(u, p, graph, max_plus(u, p, graph))
    last = joint_q(u, p, graph, max_plus(u, p, graph, anytime=False))
    assert bool((anytime <= best + 1e-5).all()) and bool((last <= best + 1e-5).all())
    rate_anytime = (anytime >= best - 1e-5).float().mean().item()
    rate_last = (last >= best - 1e-5).float().mean().item()
    gap_anytime = (best - anytime).mean().item()
    summary = f"anytime optimal {rate_anytime:.1%} (gap {gap_anytime:.3f}); last iteration {rate_last:.1%}"
    print(summary)  # reference/dcg.md section 2: anytime 80 % (gap 0.027), last iteration 64 %
    assert rate_anytime >= 0.75, summary
    # Anytime keeps the best candidate of all iterations, the last one included.
    assert bool((anytime >= last - 1e-6).all()), summary
    assert rate_anytime >= rate_last, summary


def test_max_plus_matches_reference_port_quality():
    gen = torch.Generator().manual_seed(7)
    graph = CoordinationGraph.full(5)
    u, p, _, _ = _instance(gen, (1000,), graph, 5)
    best = joint_q(u, p, graph, brute_force_argmax(u, p, graph))
    ours = joint_q(u, p, graph, max_plus(u, p, graph))
    ref_actions = reference_max_plus(u, p, graph.edges_from, graph.edges_to)
    ref = joint_q(u, p, graph, ref_actions)
    same_value = ((ours - ref).abs() <= 1e-5).float().mean().item()
    rate_ours = (ours >= best - 1e-5).float().mean().item()
    rate_ref = (ref >= best - 1e-5).float().mean().item()
    summary = f"same value {same_value:.1%}; optimal: c3f {rate_ours:.1%}, reference port {rate_ref:.1%}"
    print(summary)  # issue 2: the published reference is optimal on 87.5 % of these instances
    assert same_value >= 0.99, summary
    assert abs(rate_ours - rate_ref) <= 0.02, summary


@pytest.mark.parametrize("kind", ["full", "line"])
def test_masked_actions_are_never_chosen(kind):
    gen = torch.Generator().manual_seed(8)
    graph = _GRAPHS[kind](5)
    u, p, mask, _ = _instance(gen, (400,), graph, 5, mask_p=0.6)
    # Make the masked actions the most attractive ones, so that ignoring the mask would show.
    u = torch.where(mask, u, u + 50.0)
    bonus = (~mask[:, graph.edges_from, :, None]) | (~mask[:, graph.edges_to, None, :])
    p = torch.where(bonus, p + 50.0, p)
    for iterations, anytime, normalize in [
        (8, True, True),
        (8, False, True),
        (3, True, False),
        (0, True, True),
    ]:
        result = max_plus(
            u, p, graph, action_mask=mask, iterations=iterations, anytime=anytime, normalize=normalize
        )
        _assert_never_masked(result, mask)
    exact = brute_force_argmax(u, p, graph, action_mask=mask)
    _assert_never_masked(exact, mask)
    # And the masked problem is still solved well: exact on the line, near-optimal on the full graph.
    values = joint_q(u, p, graph, max_plus(u, p, graph, action_mask=mask))
    optimal = (values >= joint_q(u, p, graph, exact) - 1e-5).float().mean().item()
    assert optimal >= (0.99 if kind == "line" else 0.75), optimal


def test_single_available_action_is_forced():
    gen = torch.Generator().manual_seed(9)
    graph = CoordinationGraph.full(4)
    u, p, _, _ = _instance(gen, (50,), graph, 5)
    forced = torch.randint(5, (50, 4), generator=gen)
    mask = torch.zeros(50, 4, 5, dtype=torch.bool).scatter_(-1, forced.unsqueeze(-1), True)
    assert max_plus(u, p, graph, action_mask=mask).tolist() == forced.tolist()
    assert brute_force_argmax(u, p, graph, action_mask=mask).tolist() == forced.tolist()


@pytest.mark.parametrize(
    ("fn", "graph", "kwargs"),
    [
        (max_plus, CoordinationGraph.full(3), {}),
        (max_plus, CoordinationGraph.full(3), {"iterations": 0}),
        (max_plus, CoordinationGraph.empty(3), {}),
        (brute_force_argmax, CoordinationGraph.full(3), {}),
    ],
)
def test_agent_without_available_action_raises(fn, graph, kwargs):
    u, p = torch.randn(2, 3, 4), torch.randn(2, graph.n_edges, 4, 4)
    mask = torch.ones(2, 3, 4, dtype=torch.bool)
    mask[1, 2] = False
    with pytest.raises(ValueError, match=r"action_mask leaves no available action.*\[1, 2\]"):
        fn(u, p, graph, action_mask=mask, **kwargs)


# ---------------------------------------------------------------------------------------------
# edge masks == the smaller static graph
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("masked", [False, True])
def test_edge_mask_equals_smaller_static_graph(dtype, masked):
    gen = torch.Generator().manual_seed(10)
    graph, a, b = CoordinationGraph.full(5), 4, 60
    u, p, mask, edge_mask = _instance(
        gen, (b,), graph, a, dtype=dtype, mask_p=0.3 if masked else None, edge_p=0.5
    )
    edge_mask[0] = False  # no edge at all
    edge_mask[1] = True  # every edge
    edge_mask[2] = False
    edge_mask[2, 3] = True  # a single edge
    result = max_plus(u, p, graph, action_mask=mask, edge_mask=edge_mask)
    exact = brute_force_argmax(u, p, graph, action_mask=mask, edge_mask=edge_mask)
    values = joint_q(u, p, graph, result, edge_mask=edge_mask)
    same_actions = 0
    for s in range(b):
        active = edge_mask[s].nonzero().squeeze(-1)
        small = CoordinationGraph.from_pairs(5, [graph.pairs()[e] for e in active.tolist()])
        m = None if mask is None else mask[s]
        small_p = p[s, active]  # the active edges, in the same (sorted) order
        small_result = max_plus(u[s], small_p, small, action_mask=m)
        small_value = joint_q(u[s], small_p, small, small_result)
        # Same joint value, in the masked big graph's and the small graph's own terms.
        assert values[s].item() == pytest.approx(small_value.item(), abs=1e-5), s
        assert joint_q(u[s], small_p, small, result[s]).item() == pytest.approx(values[s].item(), abs=1e-5)
        same_actions += result[s].tolist() == small_result.tolist()
        # The oracle and joint_q honour the edge mask the same way.
        small_exact = brute_force_argmax(u[s], small_p, small, action_mask=m)
        assert joint_q(u[s], small_p, small, small_exact).item() == pytest.approx(
            joint_q(u[s : s + 1], p[s : s + 1], graph, exact[s : s + 1], edge_mask[s : s + 1]).item(),
            abs=1e-5,
        )
    assert same_actions >= (b if dtype == torch.float64 else b - 1), same_actions


# ---------------------------------------------------------------------------------------------
# no edges / zero iterations
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("case", ["empty_graph", "zero_iterations", "all_edges_masked"])
def test_no_edges_or_no_iterations_is_the_per_agent_argmax(case, masked):
    gen = torch.Generator().manual_seed(11)
    graph = CoordinationGraph.empty(4) if case == "empty_graph" else CoordinationGraph.full(4)
    u, p, mask, _ = _instance(gen, (3, 7), graph, 5, mask_p=0.5 if masked else None)
    kwargs = {"action_mask": mask}
    if case == "zero_iterations":
        kwargs["iterations"] = 0
    if case == "all_edges_masked":
        kwargs["edge_mask"] = torch.zeros(3, 7, graph.n_edges, dtype=torch.bool)
    result = max_plus(u, p, graph, **kwargs)
    assert result.shape == (3, 7, 4) and result.dtype == torch.long
    for s in itertools.product(range(3), range(7)):
        assert result[s].tolist() == _masked_argmax_oracle(u[s], None if mask is None else mask[s]), s
    if case != "zero_iterations":  # then brute force is the per-agent argmax too
        assert brute_force_argmax(u, p, graph, **kwargs).tolist() == result.tolist()


# ---------------------------------------------------------------------------------------------
# batching, code paths, dtypes
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["full", "cycle"])
@pytest.mark.parametrize("masks", [False, True])
@pytest.mark.parametrize("anytime", [True, False])
def test_batched_equals_unbatched(kind, masks, anytime):
    gen = torch.Generator().manual_seed(12)
    graph, n, a = _GRAPHS[kind](5), 5, 4
    u, p, mask, edge_mask = _instance(
        gen, (4, 5), graph, a, mask_p=0.3 if masks else None, edge_p=0.7 if masks else None
    )
    inputs = [t.clone() for t in (u, p, mask, edge_mask) if t is not None]
    result = max_plus(u, p, graph, action_mask=mask, edge_mask=edge_mask, anytime=anytime)
    assert result.shape == (4, 5, n)
    for s in itertools.product(range(4), range(5)):
        single = max_plus(
            u[s],
            p[s],
            graph,
            action_mask=None if mask is None else mask[s],
            edge_mask=None if edge_mask is None else edge_mask[s],
            anytime=anytime,
        )
        assert single.shape == (n,)
        assert single.tolist() == result[s].tolist(), s
    # Inputs are left untouched.
    for before, after in zip(inputs, [t for t in (u, p, mask, edge_mask) if t is not None], strict=True):
        assert torch.equal(before, after)


@pytest.mark.parametrize("threshold", [0, 1 << 40])
def test_loop_and_vectorised_message_paths_agree(monkeypatch, threshold):
    # max_plus switches to a loop over sender actions above a tensor size; both must give the
    # same result as the default choice on both sides of the switch.
    gen = torch.Generator().manual_seed(13)
    graph = CoordinationGraph.full(5)
    small = _instance(gen, (8,), graph, 5, mask_p=0.3, edge_p=0.7)  # 8 * 20 * 25 elements: one op
    large = _instance(gen, (200,), graph, 5, mask_p=0.3, edge_p=0.7)  # 200 * 20 * 25: the loop
    default = [max_plus(u, p, graph, action_mask=m, edge_mask=em) for u, p, m, em in (small, large)]
    monkeypatch.setattr(maxplus_module, "_LOOP_OVER_SENDER_ACTIONS_ABOVE", threshold)
    forced = [max_plus(u, p, graph, action_mask=m, edge_mask=em) for u, p, m, em in (small, large)]
    for d, f in zip(default, forced, strict=True):
        assert torch.equal(d, f)


def test_float64_inputs_on_trees_and_full_graphs():
    gen = torch.Generator().manual_seed(14)
    for graph in (CoordinationGraph.line(6), CoordinationGraph.full(5)):
        u, p, mask, edge_mask = _instance(gen, (200,), graph, 4, dtype=torch.float64, mask_p=0.3, edge_p=0.8)
        result = max_plus(u, p, graph, action_mask=mask, edge_mask=edge_mask)
        exact = brute_force_argmax(u, p, graph, action_mask=mask, edge_mask=edge_mask)
        assert result.dtype == exact.dtype == torch.long
        values = joint_q(u, p, graph, result, edge_mask=edge_mask)
        assert values.dtype == torch.float64
        best = joint_q(u, p, graph, exact, edge_mask=edge_mask)
        optimal = (values >= best - 1e-9).float().mean().item()
        assert optimal >= (1.0 if graph.n_edges == 5 else 0.85), (graph, optimal)


@pytest.mark.parametrize("kind", ["full", "line", "cycle"])
def test_float32_and_float64_agree_on_well_separated_instances(kind):
    # Plant a joint action whose utilities and payoffs carry a large bonus: its value is
    # separated from every other joint action by far more than float32 rounding.
    gen = torch.Generator().manual_seed(15)
    graph, a, b = _GRAPHS[kind](5), 5, 200
    u, p, _, _ = _instance(gen, (b,), graph, a, dtype=torch.float64)
    planted = torch.randint(a, (b, 5), generator=gen)
    u = u + 10.0 * torch.nn.functional.one_hot(planted, a)
    rows = torch.nn.functional.one_hot(planted[:, graph.edges_from], a)
    cols = torch.nn.functional.one_hot(planted[:, graph.edges_to], a)
    p = p + 10.0 * rows.unsqueeze(-1) * cols.unsqueeze(-2)
    r64 = max_plus(u, p, graph)
    r32 = max_plus(u.float(), p.float(), graph)
    assert r64.tolist() == r32.tolist()
    assert r64.tolist() == planted.tolist()
    assert brute_force_argmax(u.float(), p.float(), graph).tolist() == planted.tolist()


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------

_G = CoordinationGraph.full(3)  # E = 3
_B, _A = 2, 4


def _good(**overrides):
    args = {
        "utilities": torch.zeros(_B, 3, _A),
        "payoffs": torch.zeros(_B, 3, _A, _A),
        "graph": _G,
        "action_mask": torch.ones(_B, 3, _A, dtype=torch.bool),
        "edge_mask": torch.ones(_B, 3, dtype=torch.bool),
    }
    args.update(overrides)
    return args


_BAD_INPUTS = [
    # (id, overrides, tensor name, its shape, part of the expected one)
    (
        "int utilities",
        {"utilities": torch.zeros(_B, 3, _A, dtype=torch.long)},
        "utilities",
        (_B, 3, _A),
        "floating",
    ),
    ("utilities 1-d", {"utilities": torch.zeros(_A)}, "utilities", (_A,), "n_agents=3"),
    ("n disagrees", {"utilities": torch.zeros(_B, 4, _A)}, "utilities", (_B, 4, _A), "n_agents=3"),
    (
        "no actions",
        {"utilities": torch.zeros(_B, 3, 0), "payoffs": torch.zeros(_B, 3, 0, 0)},
        "utilities",
        (_B, 3, 0),
        "at least one action",
    ),
    (
        "A disagrees",
        {"payoffs": torch.zeros(_B, 3, 5, 5)},
        "payoffs",
        (_B, 3, 5, 5),
        f"({_B}, 3, {_A}, {_A})",
    ),
    (
        "E disagrees",
        {"payoffs": torch.zeros(_B, 2, _A, _A)},
        "payoffs",
        (_B, 2, _A, _A),
        f"({_B}, 3, {_A}, {_A})",
    ),
    (
        "payoff batch",
        {"payoffs": torch.zeros(3, 3, _A, _A)},
        "payoffs",
        (3, 3, _A, _A),
        f"({_B}, 3, {_A}, {_A})",
    ),
    (
        "payoff not square",
        {"payoffs": torch.zeros(_B, 3, _A, 3)},
        "payoffs",
        (_B, 3, _A, 3),
        f"({_B}, 3, {_A}, {_A})",
    ),
    (
        "payoff dtype",
        {"payoffs": torch.zeros(_B, 3, _A, _A, dtype=torch.float64)},
        "payoffs",
        (_B, 3, _A, _A),
        "torch.float32",
    ),
    (
        "mask dtype",
        {"action_mask": torch.ones(_B, 3, _A)},
        "action_mask",
        (_B, 3, _A),
        f"bool tensor of shape ({_B}, 3, {_A})",
    ),
    (
        "mask shape",
        {"action_mask": torch.ones(_B, 3, 5, dtype=torch.bool)},
        "action_mask",
        (_B, 3, 5),
        f"({_B}, 3, {_A})",
    ),
    (
        "mask no batch",
        {"action_mask": torch.ones(3, _A, dtype=torch.bool)},
        "action_mask",
        (3, _A),
        f"({_B}, 3, {_A})",
    ),
    (
        "edge mask dtype",
        {"edge_mask": torch.ones(_B, 3, dtype=torch.long)},
        "edge_mask",
        (_B, 3),
        f"bool tensor of shape ({_B}, 3)",
    ),
    (
        "edge mask shape",
        {"edge_mask": torch.ones(_B, 2, dtype=torch.bool)},
        "edge_mask",
        (_B, 2),
        f"({_B}, 3)",
    ),
    ("edge mask batch", {"edge_mask": torch.ones(1, 3, dtype=torch.bool)}, "edge_mask", (1, 3), f"({_B}, 3)"),
]


@pytest.mark.parametrize(
    ("fn", "overrides", "name", "shape", "expected"),
    [
        pytest.param(fn, *case[1:], id=f"{fn.__name__}-{case[0]}")
        for fn in (max_plus, brute_force_argmax, joint_q)
        for case in _BAD_INPUTS
        if fn is not joint_q or case[2] != "action_mask"  # joint_q takes no action mask
    ],
)
def test_bad_inputs_raise_value_error_naming_tensor_shape_and_expectation(
    fn, overrides, name, shape, expected
):
    args = _good(**overrides)
    if fn is joint_q:
        del args["action_mask"]
        args["actions"] = torch.zeros(_B, 3, dtype=torch.long)
    with pytest.raises(ValueError, match=re.escape(f"{name} has shape {shape}")) as info:
        fn(**args)
    assert expected in str(info.value), str(info.value)


@pytest.mark.parametrize(
    ("actions", "shape", "expected"),
    [
        (torch.zeros(_B, 3), (_B, 3), f"int64 tensor of shape ({_B}, 3)"),  # float actions
        (torch.zeros(_B, 3, dtype=torch.int32), (_B, 3), "int64"),
        (torch.zeros(_B, 4, dtype=torch.long), (_B, 4), f"({_B}, 3)"),
        (torch.zeros(3, dtype=torch.long), (3,), f"({_B}, 3)"),
    ],
)
def test_joint_q_rejects_bad_actions(actions, shape, expected):
    args = _good()
    del args["action_mask"]
    with pytest.raises(ValueError, match=re.escape(f"actions has shape {shape}")) as info:
        joint_q(actions=actions, **args)
    assert expected in str(info.value)


@pytest.mark.parametrize("fn", [max_plus, brute_force_argmax], ids=lambda f: f.__name__)
def test_graph_argument_must_be_a_coordination_graph(fn):
    with pytest.raises(ValueError, match="graph is a list"):
        fn(torch.zeros(2, 2), torch.zeros(1, 2, 2), [(0, 1)])


@pytest.mark.parametrize("iterations", [-1, 1.5, None])
def test_max_plus_rejects_bad_iterations(iterations):
    with pytest.raises(ValueError, match=re.escape(f"iterations={iterations!r}")):
        max_plus(torch.zeros(3, 2), torch.zeros(3, 2, 2), _G, iterations=iterations)


def test_public_doc_examples_climbing_game():
    # The climbing game (Claus & Boutilier 1998) as a 2-agent graph: optimum (0, 0) worth 11.
    graph = CoordinationGraph.full(2)
    climbing = torch.tensor([[[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]]])
    for fn in (max_plus, brute_force_argmax):
        assert fn(torch.zeros(2, 3), climbing, graph).tolist() == [0, 0]
        mask = torch.tensor([[False, True, True], [True, True, True]])
        assert fn(torch.zeros(2, 3), climbing, graph, action_mask=mask).tolist() == [1, 1]
    assert joint_q(torch.zeros(2, 3), climbing, graph, torch.tensor([0, 0])).item() == 11.0
    assert not math.isnan(joint_q(torch.zeros(2, 3), climbing, graph, torch.tensor([2, 2])).item())


@pytest.mark.parametrize("fn", [max_plus, brute_force_argmax], ids=lambda f: f.__name__)
@pytest.mark.parametrize(
    ("tensor", "index", "value"),
    [
        ("payoffs", (3, 1, 0, 1), math.nan),
        ("payoffs", (0, 0, 1, 1), -math.inf),
        ("utilities", (2, 1, 1), math.inf),
        ("utilities", (5, 2, 0), math.nan),
    ],
)
def test_non_finite_inputs_raise_naming_the_tensor_value_and_index(fn, tensor, index, value):
    gen = torch.Generator().manual_seed(21)
    graph = CoordinationGraph.full(3)
    u, p, _, _ = _instance(gen, (6,), graph, 2)
    inputs = {"utilities": u, "payoffs": p}
    inputs[tensor][index] = value
    with pytest.raises(
        ValueError, match=re.escape(f"{tensor} has the non-finite value {value} at index {list(index)}")
    ):
        fn(u, p, graph)


def test_an_unavailable_action_may_carry_minus_infinity():
    gen = torch.Generator().manual_seed(22)
    graph = CoordinationGraph.full(3)
    u, p, mask, _ = _instance(gen, (16,), graph, 4, mask_p=0.4)
    result = max_plus(u.masked_fill(~mask, -math.inf), p, graph, action_mask=mask)
    assert torch.equal(result, max_plus(u, p, graph, action_mask=mask))


def test_finite_inputs_whose_sum_overflows_are_accepted_and_solved_as_scaled_down():
    # The finiteness check sums the inputs first; finite values whose sum overflows float32 must
    # still pass. Scaling by a power of two is exact in every step of max-plus (no overflow here:
    # each message is a few payoffs), so the actions are those of the unscaled instance.
    gen = torch.Generator().manual_seed(23)
    graph = CoordinationGraph.full(5)
    u, p, mask, _ = _instance(gen, (64,), graph, 5, mask_p=0.3)
    p = p.abs()
    scale = 2.0**120
    assert math.isinf((p * scale).sum().item())  # the check's sum does overflow
    assert torch.equal(
        max_plus(u * scale, p * scale, graph, action_mask=mask), max_plus(u, p, graph, action_mask=mask)
    )
