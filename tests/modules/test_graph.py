"""CoordinationGraph constructors and validation, and the dynamic edge-mask helpers.

Edge sets are checked against sets written out independently (itertools / explicit lists), the masks
against hand-built cases whose distances are exact in floating point.
"""

import itertools
import re

import pytest
import torch

from c3f.modules import CoordinationGraph, edge_mask_from_adjacency, edge_mask_from_positions


def _expected_edges(kind, n):
    """The undirected edge set of each named graph, written independently of the implementation."""
    if kind == "full":
        return set(itertools.combinations(range(n), 2))
    if kind == "cycle":
        return {tuple(sorted((i, (i + 1) % n))) for i in range(n)}
    if kind == "line":
        return {(i, i + 1) for i in range(n - 1)}
    if kind == "star":
        return {(0, j) for j in range(1, n)}
    if kind == "empty":
        return set()
    raise AssertionError(kind)


def _assert_canonical(graph, n, expected):
    """Edges stored once each, from < to, in lexicographic order, as int64 [E] tensors."""
    assert graph.n_agents == n
    assert graph.edges_from.dtype == torch.long and graph.edges_to.dtype == torch.long
    assert graph.edges_from.shape == graph.edges_to.shape == (len(expected),)
    assert graph.n_edges == len(expected)
    pairs = list(zip(graph.edges_from.tolist(), graph.edges_to.tolist(), strict=True))
    assert pairs == sorted(expected)  # sorted and exactly the expected set (so no duplicates)
    assert all(i < j for i, j in pairs)
    assert graph.pairs() == pairs


@pytest.mark.parametrize(
    ("kind", "n"),
    [
        (kind, n)
        for kind in ["full", "cycle", "line", "star", "empty"]
        for n in [1, 2, 3, 4, 7]
        if kind != "cycle" or n >= 3  # a cycle needs n >= 3 (its error is tested below)
    ],
)
def test_named_constructors_give_the_expected_edge_sets(kind, n):
    graph = getattr(CoordinationGraph, kind)(n)
    _assert_canonical(graph, n, _expected_edges(kind, n))


def test_named_constructors_small_cases_written_out():
    # The sets above are derived by formula; pin a few literally as well.
    assert CoordinationGraph.cycle(4).pairs() == [(0, 1), (0, 3), (1, 2), (2, 3)]
    assert CoordinationGraph.cycle(3).pairs() == [(0, 1), (0, 2), (1, 2)]
    assert CoordinationGraph.full(4).pairs() == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    assert CoordinationGraph.line(4).pairs() == [(0, 1), (1, 2), (2, 3)]
    assert CoordinationGraph.star(4).pairs() == [(0, 1), (0, 2), (0, 3)]
    assert CoordinationGraph.empty(3).pairs() == []
    assert CoordinationGraph.full(3).n_edges == 3
    assert CoordinationGraph.full(6).n_edges == 15


def test_from_pairs_orients_and_sorts_any_input_order():
    graph = CoordinationGraph.from_pairs(5, [(4, 1), (0, 3), (2, 1), (3, 4), (1, 0)])
    _assert_canonical(graph, 5, {(1, 4), (0, 3), (1, 2), (3, 4), (0, 1)})
    # Tensors and generators of pairs are accepted as well.
    from_tensor = CoordinationGraph.from_pairs(5, torch.tensor([[4, 1], [0, 3]]))
    assert from_tensor.pairs() == [(0, 3), (1, 4)]
    assert CoordinationGraph.from_pairs(3, ((i, i + 1) for i in range(2))) == CoordinationGraph.line(3)


def test_equality_and_hash_follow_the_edge_set():
    a = CoordinationGraph.from_pairs(4, [(3, 0), (1, 0), (2, 1), (3, 2)])
    assert a == CoordinationGraph.cycle(4)
    assert hash(a) == hash(CoordinationGraph.cycle(4))
    assert a != CoordinationGraph.line(4)
    assert CoordinationGraph.empty(3) != CoordinationGraph.empty(4)
    assert len({a, CoordinationGraph.cycle(4), CoordinationGraph.full(4)}) == 2


@pytest.mark.parametrize("kind", ["full", "cycle", "line", "star"])
def test_directed_edges_are_both_orientations_with_consistent_reverse(kind):
    graph = getattr(CoordinationGraph, kind)(5)
    senders, receivers, reverse = graph.directed_edges()
    e = graph.n_edges
    assert senders.shape == receivers.shape == reverse.shape == (2 * e,)
    directed = list(zip(senders.tolist(), receivers.tolist(), strict=True))
    assert sorted(directed) == sorted(graph.pairs() + [(j, i) for i, j in graph.pairs()])
    assert directed[:e] == graph.pairs()  # d < E runs from -> to, as documented
    for d, r in enumerate(reverse.tolist()):
        assert directed[r] == directed[d][::-1]
        assert reverse[r] == d


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: CoordinationGraph.from_pairs(3, [(0, 1), (1, 1)]), r"\(1, 1\)"),  # self-loop
        (lambda: CoordinationGraph.from_pairs(3, [(0, 3)]), r"\(0, 3\).*\[0, 3\)"),  # out of range
        (lambda: CoordinationGraph.from_pairs(3, [(-1, 2)]), r"\(-1, 2\)"),  # negative agent
        (lambda: CoordinationGraph.from_pairs(3, [(0, 1), (0, 1)]), r"\(0, 1\) twice"),
        (lambda: CoordinationGraph.from_pairs(3, [(0, 2), (2, 0)]), r"\(0, 2\) twice"),  # same edge
        (lambda: CoordinationGraph(0, []), "n_agents=0"),
        (lambda: CoordinationGraph(-2, []), "n_agents=-2"),
        (lambda: CoordinationGraph(True, []), "n_agents=True"),
        (lambda: CoordinationGraph(2.0, []), "n_agents=2.0"),
        (lambda: CoordinationGraph.full(0), "n_agents=0"),
        (lambda: CoordinationGraph.line(0), "n_agents=0"),
        (lambda: CoordinationGraph.empty(0), "n_agents=0"),
        (lambda: CoordinationGraph.cycle(2), "n=2; a cycle needs n >= 3"),
        (lambda: CoordinationGraph.cycle(1), "n=1; a cycle needs n >= 3"),
    ],
    ids=[
        "self-loop",
        "out-of-range",
        "negative-agent",
        "duplicate",
        "duplicate-reversed",
        "n-zero",
        "n-negative",
        "n-bool",
        "n-float",
        "full-0",
        "line-0",
        "empty-0",
        "cycle-2",
        "cycle-1",
    ],
)
def test_invalid_graphs_raise_value_error_naming_the_problem(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# ---------------------------------------------------------------------------------------------
# edge_mask_from_positions / edge_mask_from_adjacency
# ---------------------------------------------------------------------------------------------

# Four agents; all pairwise distances are exact in float32.
#   sample 0: 0 at (0, 0), 1 at (1, 0), 2 at (0, 3), 3 at (4, 3)
#       d01 = 1, d02 = 3, d03 = 5, d12 = sqrt(10) ~ 3.16, d13 = sqrt(18) ~ 4.24, d23 = 4
#   sample 1: all four agents on one point except agent 3 far away at (10, 0)
_POSITIONS = torch.tensor(
    [
        [[0.0, 0.0], [1.0, 0.0], [0.0, 3.0], [4.0, 3.0]],
        [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [10.0, 0.0]],
    ]
)


def test_edge_mask_from_positions_hand_built_case():
    graph = CoordinationGraph.full(4)  # edges (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)
    mask = edge_mask_from_positions(_POSITIONS, graph, radius=3.0)
    assert mask.dtype == torch.bool and mask.shape == (2, 6)
    # sample 0: d01 = 1 and d02 = 3 (at the radius: kept); the rest are > 3.
    # sample 1: 0, 1, 2 coincide; agent 3 is 10 away from each of them.
    assert mask.tolist() == [
        [True, True, False, False, False, False],
        [True, True, False, True, False, False],
    ]
    mask = edge_mask_from_positions(_POSITIONS, graph, radius=4.0)
    assert mask[0].tolist() == [True, True, False, True, False, True]  # d12 ~ 3.16, d23 = 4
    # On a sparser graph the mask follows that graph's edge order.
    line = CoordinationGraph.line(4)  # (0,1) (1,2) (2,3)
    assert edge_mask_from_positions(_POSITIONS, line, radius=4.0).tolist() == [
        [True, True, True],
        [True, True, False],
    ]


def test_edge_mask_from_positions_alive_removes_edges_of_dead_agents():
    graph = CoordinationGraph.full(4)
    alive = torch.tensor([[True, True, False, True], [True, True, True, True]])
    mask = edge_mask_from_positions(_POSITIONS, graph, radius=5.0, alive=alive)
    # sample 0: every distance is <= 5, but agent 2 is dead, so (0,2) (1,2) (2,3) go.
    # sample 1: only the edges to agent 3 (distance 10) go.
    assert mask.tolist() == [
        [True, False, True, False, True, False],
        [True, True, False, True, False, False],
    ]


def test_edge_mask_from_positions_batched_matches_per_sample_loop():
    gen = torch.Generator().manual_seed(1)
    graph = CoordinationGraph.cycle(5)
    positions = torch.rand(2, 3, 5, 2, generator=gen) * 4
    alive = torch.rand(2, 3, 5, generator=gen) > 0.2
    mask = edge_mask_from_positions(positions, graph, radius=2.0, alive=alive)
    assert mask.shape == (2, 3, graph.n_edges)
    for b in itertools.product(range(2), range(3)):
        pos = positions[b].tolist()
        for e, (i, j) in enumerate(graph.pairs()):
            dist = ((pos[i][0] - pos[j][0]) ** 2 + (pos[i][1] - pos[j][1]) ** 2) ** 0.5
            expected = dist <= 2.0 and bool(alive[b][i]) and bool(alive[b][j])
            assert bool(mask[b][e]) == expected, (b, e)


def test_edge_mask_from_adjacency_hand_built_case():
    adjacency = torch.zeros(2, 4, 4, dtype=torch.bool)
    # sample 0: 0-1 and 2-3 (symmetric); sample 1: 1-3 only, plus a one-sided entry 0 -> 2.
    for b, i, j in [(0, 0, 1), (0, 2, 3), (1, 1, 3)]:
        adjacency[b, i, j] = adjacency[b, j, i] = True
    adjacency[1, 0, 2] = True
    full = CoordinationGraph.full(4)  # (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)
    mask = edge_mask_from_adjacency(adjacency, full)
    assert mask.dtype == torch.bool and mask.shape == (2, 6)
    # The documented convention reads adjacency[from, to] (from < to).
    assert mask.tolist() == [
        [True, False, False, False, False, True],
        [False, True, False, False, True, False],
    ]
    line = CoordinationGraph.line(4)  # (0,1) (1,2) (2,3)
    assert edge_mask_from_adjacency(adjacency, line).tolist() == [[True, False, True], [False, False, False]]
    # Unbatched works too.
    assert edge_mask_from_adjacency(adjacency[0], full).tolist() == mask[0].tolist()


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (
            lambda g: edge_mask_from_positions(torch.zeros(2, 5, 2), g, 1.0),
            r"positions has shape \(2, 5, 2\)",
        ),
        (lambda g: edge_mask_from_positions(torch.zeros(4), g, 1.0), r"positions has shape \(4,\)"),
        (lambda g: edge_mask_from_positions(torch.zeros(4, 2), g, 0.0), "radius=0.0"),
        (lambda g: edge_mask_from_positions(torch.zeros(4, 2), g, -1.0), "radius=-1.0"),
        (lambda g: edge_mask_from_positions(torch.zeros(4, 2), g, float("nan")), "radius=nan"),
        (
            lambda g: edge_mask_from_positions(
                torch.zeros(2, 4, 2), g, 1.0, alive=torch.ones(2, 3, dtype=torch.bool)
            ),
            r"alive has shape \(2, 3\).*expected.*\(2, 4\)",
        ),
        (
            lambda g: edge_mask_from_positions(
                torch.zeros(2, 4, 2), g, 1.0, alive=torch.ones(4, dtype=torch.bool)
            ),
            r"alive has shape \(4,\).*expected.*\(2, 4\)",
        ),
        (
            lambda g: edge_mask_from_adjacency(torch.zeros(3, 3, dtype=torch.bool), g),
            r"adjacency has shape \(3, 3\).*\[\*B, 4, 4\]",
        ),
        (
            lambda g: edge_mask_from_adjacency(torch.zeros(4, dtype=torch.bool), g),
            r"adjacency has shape \(4,\)",
        ),
        (
            lambda g: edge_mask_from_adjacency(torch.zeros(4, 4), g),
            r"adjacency has shape \(4, 4\) and dtype torch.float32",
        ),
        (
            lambda g: edge_mask_from_adjacency(torch.zeros(4, 4, dtype=torch.long), g),
            r"adjacency has shape \(4, 4\) and dtype torch.int64",
        ),
    ],
    ids=[
        "positions-n-disagrees",
        "positions-1d",
        "radius-zero",
        "radius-negative",
        "radius-nan",
        "alive-n-disagrees",
        "alive-no-batch",
        "adjacency-n-disagrees",
        "adjacency-1d",
        "adjacency-float",
        "adjacency-long",
    ],
)
def test_edge_mask_helpers_reject_bad_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call(CoordinationGraph.full(4))


@pytest.mark.parametrize("dtype", [torch.float32, torch.long, torch.uint8])
def test_edge_mask_from_positions_rejects_non_bool_alive(dtype):
    # alive is documented as a bool [*B, n] tensor, like adjacency, whose dtype is checked; a
    # non-bool alive must not silently give a non-bool mask (or an opaque RuntimeError).
    alive = torch.ones(2, 4, dtype=dtype)
    with pytest.raises(ValueError, match=re.escape("alive has shape (2, 4)") + ".*" + re.escape(str(dtype))):
        edge_mask_from_positions(torch.zeros(2, 4, 2), CoordinationGraph.full(4), 1.0, alive=alive)
