"""Generated inputs to max-plus, the brute-force argmax, ``joint_q`` and the coordination graph.

Every case is either valid (then the result is checked: shapes, dtypes, available actions,
max-plus never above the exact optimum, and on a tree equal to it) or corrupted in one place
(then a ``ValueError`` or ``TypeError`` must name the corrupted argument). Nothing else may
happen: no other exception type, no silent NaN, no action 0 chosen because a NaN compared false.
"""

from __future__ import annotations

import math

import pytest
import torch
from bad_input_rules import EXAMPLES, expect_error_naming
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from c3f.modules import CoordinationGraph, brute_force_argmax, joint_q, max_plus

GRAPHS = {
    "full": CoordinationGraph.full,
    "cycle": CoordinationGraph.cycle,
    "line": CoordinationGraph.line,
    "star": CoordinationGraph.star,
    "empty": CoordinationGraph.empty,
}
TREES = ("line", "star")

#: One corruption per case: its name -> the argument the error must name.
CORRUPTIONS = {
    "utilities_nan": "utilities",
    "utilities_inf": "utilities",
    "utilities_int": "utilities",
    "utilities_list": "utilities",
    "utilities_agents": "utilities",
    "payoffs_nan": "payoffs",
    "payoffs_inf": "payoffs",
    "payoffs_shape": "payoffs",
    "payoffs_dtype": "payoffs",
    "action_mask_float": "action_mask",
    "action_mask_shape": "action_mask",
    "action_mask_empty_row": "action_mask",
    "edge_mask_shape": "edge_mask",
    "edge_mask_int": "edge_mask",
    "actions_range": "actions",
    "actions_float": "actions",
    "actions_shape": "actions",
    "graph_type": "graph",
    "iterations": "iterations",
}


@st.composite
def graph_problems(draw):
    """A valid max-plus problem: a graph of 1-4 agents, 1-4 actions, 0-2 batch dims, optional
    action and edge masks, utilities at three scales."""
    kind = draw(st.sampled_from(sorted(GRAPHS)))
    n = draw(st.integers(1 if kind in ("empty", "line", "star", "full") else 3, 4))
    if kind == "cycle":
        n = max(n, 3)
    graph = GRAPHS[kind](n)
    a = draw(st.integers(1, 4))
    batch = tuple(draw(st.lists(st.integers(1, 3), max_size=2)))
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    utilities = torch.randn(*batch, n, a, generator=gen) * draw(st.sampled_from([1e-3, 1.0, 1e3]))
    payoffs = torch.randn(*batch, graph.n_edges, a, a, generator=gen)
    mask = None
    if draw(st.booleans()):
        mask = torch.rand(*batch, n, a, generator=gen) < 0.7
        mask[..., draw(st.integers(0, a - 1))] = True  # every agent keeps one action
    edge_mask = (torch.rand(*batch, graph.n_edges, generator=gen) < 0.5) if draw(st.booleans()) else None
    actions = torch.randint(a, (*batch, n), generator=gen)
    iterations = draw(st.integers(0, 6))
    problem = dict(
        utilities=utilities,
        payoffs=payoffs,
        graph=graph,
        action_mask=mask,
        edge_mask=edge_mask,
        actions=actions,
        iterations=iterations,
        kind=kind,
    )
    return problem


@st.composite
def corrupted(draw, corruption: str | None):
    """A problem with ``corruption`` applied (None: left valid)."""
    return _corrupt(draw(graph_problems()), corruption, draw), corruption


def _corrupt(p: dict, corruption: str | None, draw) -> dict:
    p = dict(p)
    u, pay = p["utilities"], p["payoffs"]
    if corruption is None:
        return p
    if corruption in ("utilities_nan", "utilities_inf"):
        u = u.clone()
        index = tuple(draw(st.integers(0, s - 1)) for s in u.shape)
        u[index] = math.nan if corruption == "utilities_nan" else draw(st.sampled_from([math.inf, -math.inf]))
        p["utilities"] = u
        if p["action_mask"] is not None:
            p["action_mask"] = p["action_mask"].clone()
            p["action_mask"][index] = True  # the bad value sits at an available action
    elif corruption == "utilities_int":
        p["utilities"] = u.round().long()
    elif corruption == "utilities_list":
        p["utilities"] = u.tolist()
    elif corruption == "utilities_agents":
        p["utilities"] = torch.cat([u, u[..., :1, :]], dim=-2)
    elif corruption in ("payoffs_nan", "payoffs_inf"):
        if pay.numel() == 0:
            return _corrupt(p, "payoffs_shape", draw)
        pay = pay.clone()
        index = tuple(draw(st.integers(0, s - 1)) for s in pay.shape)
        pay[index] = math.nan if corruption == "payoffs_nan" else math.inf
        p["payoffs"] = pay
    elif corruption == "payoffs_shape":
        p["payoffs"] = torch.zeros(*pay.shape[:-1], pay.shape[-1] + 1)
    elif corruption == "payoffs_dtype":
        p["payoffs"] = pay.double()
    elif corruption == "action_mask_float":
        p["action_mask"] = torch.ones_like(u)
    elif corruption == "action_mask_shape":
        p["action_mask"] = torch.ones(*u.shape[:-1], u.shape[-1] + 1, dtype=torch.bool)
    elif corruption == "action_mask_empty_row":
        mask = torch.ones(u.shape, dtype=torch.bool)
        mask[(0,) * (u.ndim - 2) + (draw(st.integers(0, u.shape[-2] - 1)),)] = False
        p["action_mask"] = mask
    elif corruption == "edge_mask_shape":
        p["edge_mask"] = torch.ones(*u.shape[:-2], p["graph"].n_edges + 1, dtype=torch.bool)
    elif corruption == "edge_mask_int":
        p["edge_mask"] = torch.ones(*u.shape[:-2], p["graph"].n_edges, dtype=torch.long)
    elif corruption == "actions_range":
        actions = p["actions"].clone()
        index = tuple(draw(st.integers(0, s - 1)) for s in actions.shape)
        actions[index] = draw(st.sampled_from([-1, u.shape[-1], u.shape[-1] + 7, -(2**40)]))
        p["actions"] = actions
    elif corruption == "actions_float":
        p["actions"] = p["actions"].float()
    elif corruption == "actions_shape":
        p["actions"] = p["actions"][..., :-1]
    elif corruption == "graph_type":
        p["graph"] = draw(st.sampled_from([p["graph"].pairs(), None, "full"]))
    elif corruption == "iterations":
        p["iterations"] = draw(st.sampled_from([-1, 1.5, True, None, "8"]))
    return p


def _relevant(fn, corruption):
    """Whether ``fn`` reads the corrupted argument (max_plus takes no actions, joint_q no masks or
    iterations, the brute force no iterations)."""
    if corruption is None:
        return False
    name = CORRUPTIONS[corruption]
    return {
        "max_plus": name != "actions",
        "brute_force_argmax": name not in ("actions", "iterations"),
        "joint_q": name not in ("action_mask", "iterations")
        and corruption not in ("utilities_nan", "utilities_inf", "payoffs_nan", "payoffs_inf"),
    }[fn]


def _call(fn, p):
    args = (p["utilities"], p["payoffs"], p["graph"])
    if fn == "max_plus":
        return max_plus(
            *args, action_mask=p["action_mask"], edge_mask=p["edge_mask"], iterations=p["iterations"]
        )
    if fn == "brute_force_argmax":
        return brute_force_argmax(*args, action_mask=p["action_mask"], edge_mask=p["edge_mask"])
    return joint_q(*args, p["actions"], edge_mask=p["edge_mask"])


def _check_case(case):
    p, corruption = case
    results = {}
    for fn in ("max_plus", "brute_force_argmax", "joint_q"):
        if _relevant(fn, corruption):
            expect_error_naming(CORRUPTIONS[corruption], lambda fn=fn: _call(fn, p))
        elif corruption is None:
            results[fn] = _call(fn, p)
    if corruption is not None:
        return
    u, graph, mask = p["utilities"], p["graph"], p["action_mask"]
    batch, n = u.shape[:-2], graph.n_agents
    for fn in ("max_plus", "brute_force_argmax"):
        actions = results[fn]
        assert actions.dtype == torch.long and actions.shape == (*batch, n)
        assert bool(((actions >= 0) & (actions < u.shape[-1])).all())
        if mask is not None:
            assert bool(mask.gather(-1, actions.unsqueeze(-1)).all()), "an unavailable action was chosen"
    q = results["joint_q"]
    assert q.shape == batch and bool(torch.isfinite(q).all())
    value = {
        fn: joint_q(u, p["payoffs"], graph, results[fn], p["edge_mask"])
        for fn in ("max_plus", "brute_force_argmax")
    }
    scale = 1 + float(u.abs().max()) + (float(p["payoffs"].abs().max()) if p["payoffs"].numel() else 0.0)
    assert bool((value["max_plus"] <= value["brute_force_argmax"] + 1e-5 * scale).all())
    if p["kind"] in TREES and p["iterations"] >= n:  # exact on trees after diameter iterations
        assert torch.allclose(value["max_plus"], value["brute_force_argmax"], atol=1e-4 * scale)


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(corrupted(None))
def test_max_plus_brute_force_and_joint_q_on_generated_valid_inputs(case):
    _check_case(case)


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
@settings(max_examples=EXAMPLES // 4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_max_plus_brute_force_and_joint_q_on_generated_bad_inputs(corruption, data):
    _check_case(data.draw(corrupted(corruption)))


@settings(max_examples=EXAMPLES // 2, deadline=None)
@given(
    n=st.one_of(st.integers(-2, 6), st.sampled_from([True, 2.0, "3", None])),
    pairs=st.lists(
        st.one_of(
            st.tuples(st.integers(-1, 6), st.integers(-1, 6)),
            st.sampled_from([(0,), (0, 1, 2), ("a", 1), 3, None, (0.5, 1)]),
        ),
        max_size=6,
    ),
)
def test_coordination_graph_on_generated_pairs(n, pairs):
    valid_n = isinstance(n, int) and not isinstance(n, bool) and n >= 1
    valid_pairs = all(
        isinstance(pair, tuple) and len(pair) == 2 and all(isinstance(v, int) for v in pair) for pair in pairs
    )
    edges = [tuple(sorted(pair)) for pair in pairs] if valid_pairs else []
    valid = (
        valid_n
        and valid_pairs
        and all(0 <= i < n and 0 <= j < n and i != j for i, j in edges)
        and len(set(edges)) == len(edges)
    )
    if not valid:
        expect_error_naming("n_agents" if not valid_n else "pairs", lambda: CoordinationGraph(n, pairs))
        return
    graph = CoordinationGraph(n, pairs)
    assert graph.n_agents == n and sorted(graph.pairs()) == sorted(set(edges))


@pytest.mark.slow
@pytest.mark.parametrize("corruption", [None, *sorted(CORRUPTIONS)])
@settings(max_examples=5 * EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_max_plus_family_on_many_more_generated_inputs(corruption, data):
    _check_case(data.draw(corrupted(corruption)))
