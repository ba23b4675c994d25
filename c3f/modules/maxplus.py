"""The DCG joint value (eq. 2) and its greedy maximisation by max-plus.

Pure tensor functions, usable without TensorDicts:

* :func:`joint_q` -- ``Q(a) = mean_i f^v_i(a_i) + mean_{e in active edges} f^e_e(a_from, a_to)``;
* :func:`max_plus` -- the greedy joint action by synchronous max-sum message passing with the
  anytime extension (Böhmer et al., 2020);
* :func:`brute_force_argmax` -- the exact argmax by enumeration, the test oracle.

Shapes: ``utilities [*B, n, A]``, ``payoffs [*B, E, A, A]`` (row = action of ``edges_from[e]``,
column = action of ``edges_to[e]``), ``actions [*B, n]`` int64, ``action_mask [*B, n, A]`` bool,
``edge_mask [*B, E]`` bool. Payoffs are expected already symmetrised (see
:class:`c3f.modules.PayoffHead`), so eq. (2)'s ``1 / (2|E|) sum (f_ij + f_ji)`` is the edge mean.
"""

from __future__ import annotations

import math

import torch

from c3f._checks import values_checkable
from c3f.modules.graph import CoordinationGraph

__all__ = ["brute_force_argmax", "joint_q", "max_plus"]

# Above this many elements in the [B, 2E, A, A] message tensor, max-plus takes the max over the
# sender's actions in a loop of A small ops instead of materialising the tensor: at a training
# batch (B = 3200) the loop is ~2x faster, at acting size (B = 1) the single op is ~5x faster.
_LOOP_OVER_SENDER_ACTIONS_ABOVE = 1 << 16
# Compiled, the fused add + max is 2x faster than the loop at A = 5 (B = 3200) but 20x slower at
# A = 11 (B = 3840): inductor's reduction over the non-innermost sender dim does not vectorise.
_COMPILED_FUSE_UP_TO_ACTIONS = 8
_BRUTE_FORCE_MAX_JOINT_ACTIONS = 10**6


def _shape(t: torch.Tensor) -> tuple[int, ...]:
    return tuple(t.shape)


def _check_inputs(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    graph: CoordinationGraph,
    action_mask: torch.Tensor | None = None,
    edge_mask: torch.Tensor | None = None,
    actions: torch.Tensor | None = None,
) -> tuple[torch.Size, int, int, int]:
    """Validates types, shapes and dtypes (no pass over the data); returns ``(batch, n, A, E)``."""
    if not isinstance(graph, CoordinationGraph):
        raise ValueError(f"graph is a {type(graph).__name__}; expected a CoordinationGraph")
    for name, value, optional in (
        ("utilities", utilities, False),
        ("payoffs", payoffs, False),
        ("action_mask", action_mask, True),
        ("edge_mask", edge_mask, True),
        ("actions", actions, True),
    ):
        if not isinstance(value, torch.Tensor) and not (optional and value is None):
            raise ValueError(
                f"{name} is a {type(value).__name__}; expected a torch.Tensor{' or None' if optional else ''}"
            )
    n, n_edges = graph.n_agents, graph.n_edges
    if not utilities.is_floating_point() or utilities.ndim < 2 or utilities.shape[-2] != n:
        raise ValueError(
            f"utilities has shape {_shape(utilities)} and dtype {utilities.dtype}; "
            f"expected a floating tensor [*B, n_agents={n}, A]"
        )
    batch, n_actions = utilities.shape[:-2], utilities.shape[-1]
    if n_actions < 1:
        raise ValueError(f"utilities has shape {_shape(utilities)}; expected at least one action")
    expected = (*batch, n_edges, n_actions, n_actions)
    if payoffs.dtype != utilities.dtype or _shape(payoffs) != expected:
        raise ValueError(
            f"payoffs has shape {_shape(payoffs)} and dtype {payoffs.dtype}; expected shape {expected} "
            f"(batch, graph edges, A, A) and the utilities' dtype {utilities.dtype}"
        )
    if action_mask is not None and (
        action_mask.dtype != torch.bool or _shape(action_mask) != _shape(utilities)
    ):
        raise ValueError(
            f"action_mask has shape {_shape(action_mask)} and dtype {action_mask.dtype}; "
            f"expected a bool tensor of shape {_shape(utilities)}"
        )
    if edge_mask is not None and (edge_mask.dtype != torch.bool or _shape(edge_mask) != (*batch, n_edges)):
        raise ValueError(
            f"edge_mask has shape {_shape(edge_mask)} and dtype {edge_mask.dtype}; "
            f"expected a bool tensor of shape {(*batch, n_edges)}"
        )
    if actions is not None and (actions.dtype != torch.long or _shape(actions) != (*batch, n)):
        raise ValueError(
            f"actions has shape {_shape(actions)} and dtype {actions.dtype}; "
            f"expected an int64 tensor of shape {(*batch, n)}"
        )
    return batch, n, n_actions, n_edges


def _first_bad(bad: torch.Tensor) -> list[int]:
    return bad.nonzero()[0].tolist()


def _check_finite(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    action_mask: torch.Tensor | None = None,
) -> None:
    """Utilities finite at the available actions, payoffs finite: a NaN or an infinity would
    otherwise decide the argmax silently (NaN compares false, so argmax returns action 0)."""
    if not values_checkable():
        return
    # A sum is finite only if every summand is (an infinity or a NaN makes it infinite or NaN), so
    # one reduction clears the common case; only a non-finite sum (or an overflow) pays for the
    # elementwise search, about 20x the sum on a training batch's payoffs.
    available = utilities if action_mask is None else utilities.masked_fill(~action_mask, 0.0)
    if bool(torch.isfinite(available.sum() + payoffs.sum())):
        return
    bad = ~torch.isfinite(utilities)
    if action_mask is not None:
        bad &= action_mask
    if bool(bad.any()):
        at = _first_bad(bad)
        raise ValueError(
            f"utilities has the non-finite value {utilities[tuple(at)].item()} at index {at}; "
            "expected finite values (at the available actions)"
        )
    bad = ~torch.isfinite(payoffs)
    if bool(bad.any()):
        at = _first_bad(bad)
        raise ValueError(
            f"payoffs has the non-finite value {payoffs[tuple(at)].item()} at index {at}; expected finite values"
        )


def _check_action_range(actions: torch.Tensor, n_actions: int) -> None:
    if not values_checkable():
        return
    bad = (actions < 0) | (actions >= n_actions)
    if bool(bad.any()):
        at = _first_bad(bad)
        raise ValueError(
            f"actions has the value {actions[tuple(at)].item()} at index {at}; expected action indices "
            f"in [0, {n_actions}) (A = utilities.shape[-1])"
        )


def _check_some_action_available(action_mask: torch.Tensor | None) -> None:
    if not values_checkable():
        return
    if action_mask is not None and not bool(action_mask.any(-1).all()):
        where = (~action_mask.any(-1)).nonzero()[0].tolist()
        raise ValueError(
            f"action_mask leaves no available action for the agent at index {where} "
            f"(of action_mask's shape {_shape(action_mask)[:-1]}); every agent needs at least one"
        )


def _edge_weights(edge_mask: torch.Tensor | None, n_edges: int, like: torch.Tensor) -> torch.Tensor:
    """Per-sample edge weights ``[B, E]``: 1 / |active edges| on active edges, 0 elsewhere."""
    if edge_mask is None:
        return like.new_full((like.shape[0], n_edges), 1.0 / max(n_edges, 1))
    active = edge_mask.to(like.dtype)
    return active / active.sum(-1, keepdim=True).clamp_min(1.0)


def _joint_values(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    edges_from: torch.Tensor,
    edges_to: torch.Tensor,
    actions: torch.Tensor,
    edge_weights: torch.Tensor,
) -> torch.Tensor:
    """Eq. (2) for K joint actions per sample: ``[B, n, A], [B, E, A, A], [B, K, n] -> [B, K]``."""
    b, n, a = utilities.shape
    k = actions.shape[1]
    device = utilities.device
    utility_index = actions + torch.arange(n, device=device) * a
    value = utilities.reshape(b, n * a).gather(1, utility_index.reshape(b, k * n)).view(b, k, n).mean(-1)
    n_edges = edges_from.shape[0]
    if n_edges:
        payoff_index = (
            torch.arange(n_edges, device=device) * (a * a)
            + actions[..., edges_from] * a
            + actions[..., edges_to]
        )
        edge_values = payoffs.reshape(b, n_edges * a * a).gather(1, payoff_index.reshape(b, k * n_edges))
        value = value + (edge_values.view(b, k, n_edges) * edge_weights[:, None, :]).sum(-1)
    return value


def joint_q(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    graph: CoordinationGraph,
    actions: torch.Tensor,
    edge_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The DCG joint value of eq. (2) for given joint actions.

    ``Q(a) = 1/n sum_i utilities[i, a_i] + 1/|E_active| sum_{e active} payoffs[e, a_from(e), a_to(e)]``;
    with no active edge the payoff term is 0. Differentiable in ``utilities`` and ``payoffs``.

    Args:
        utilities: ``[*B, n, A]``.
        payoffs: ``[*B, E, A, A]``, rows indexed by the action of ``graph.edges_from[e]``.
        graph: the coordination graph.
        actions: int64 ``[*B, n]``.
        edge_mask: optional bool ``[*B, E]``; inactive edges are left out of the edge mean.

    Returns:
        ``[*B]`` joint values.

    Raises:
        ValueError: an input that is not a tensor (``graph`` not a CoordinationGraph), shapes or
            dtypes that disagree, or an action index outside ``[0, A)``.

    Examples:
        >>> g = CoordinationGraph.full(2)
        >>> u = torch.tensor([[1.0, 0.0], [0.0, 3.0]])
        >>> p = torch.tensor([[[0.0, 10.0], [0.0, 0.0]]])
        >>> joint_q(u, p, g, torch.tensor([0, 1]))  # (1 + 3) / 2 + 10
        tensor(12.)
    """
    batch, n, a, n_edges = _check_inputs(utilities, payoffs, graph, edge_mask=edge_mask, actions=actions)
    _check_action_range(actions, a)
    b = math.prod(batch)
    u = utilities.reshape(b, n, a)
    p = payoffs.reshape(b, n_edges, a, a)
    weights = _edge_weights(None if edge_mask is None else edge_mask.reshape(b, n_edges), n_edges, u)
    ef, et = graph.edges_from.to(u.device), graph.edges_to.to(u.device)
    return _joint_values(u, p, ef, et, actions.reshape(b, 1, n), weights).reshape(batch)


def _masked_argmax(utilities: torch.Tensor, action_mask: torch.Tensor | None) -> torch.Tensor:
    if action_mask is not None:
        utilities = utilities.masked_fill(~action_mask, -math.inf)
    return utilities.argmax(-1)


def _pass_messages(
    prior: torch.Tensor,
    directed: torch.Tensor,
    senders: torch.Tensor,
    receivers: torch.Tensor,
    reverse: torch.Tensor,
    norm_weights: torch.Tensor | None,
    active: torch.Tensor | None,
    iterations: int,
    normalize: bool,
    loop_over_sender_actions: bool,
) -> torch.Tensor:
    """Synchronous max-sum; returns the beliefs after each iteration, ``[I, B, n, A]``.

    ``prior [B, n, A]`` are the scaled, masked utilities; ``directed`` the scaled payoffs of the
    ``2E`` directed messages, ``[B, 2E, A_sender, A_receiver]`` (or ``[A_sender, B, 2E, A_receiver]``
    when looping over sender actions); ``reverse[d]`` is the message opposite to ``d``.
    """
    b, _, a = prior.shape
    messages = prior.new_zeros(b, senders.shape[0], a)
    belief = prior
    beliefs = []
    for _ in range(iterations):
        # The sender's belief without what the receiver told it.
        sender_belief = belief.index_select(1, senders) - messages.index_select(1, reverse)
        if loop_over_sender_actions:
            new = sender_belief[..., 0, None] + directed[0]
            for k in range(1, a):
                new = torch.maximum(new, sender_belief[..., k, None] + directed[k])
        else:
            new = (sender_belief.unsqueeze(-1) + directed).amax(-2)
        if normalize:
            if norm_weights is None:
                new = new - new.mean(-1, keepdim=True)
            else:
                new = new - (new * norm_weights).sum(-1, keepdim=True)
        if active is not None:
            # Inactive edges carry no message, so beliefs equal those of the smaller graph exactly.
            new = new * active
        messages = new
        belief = prior.index_add(1, receivers, messages)
        beliefs.append(belief)
    return torch.stack(beliefs)


def _solve(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    mask: torch.Tensor | None,
    edges: torch.Tensor | None,
    senders: torch.Tensor,
    receivers: torch.Tensor,
    reverse: torch.Tensor,
    edges_from: torch.Tensor,
    edges_to: torch.Tensor,
    iterations: int,
    anytime: bool,
    normalize: bool,
    compiled: bool,
) -> torch.Tensor:
    """Max-plus on validated, flat inputs ``[B, n, A]``, ``[B, E, A, A]``; returns ``[B, n]``.

    All tensor work of :func:`max_plus` is here, so that ``compile=True`` compiles all of it.
    """
    b, n, a = utilities.shape
    dtype = utilities.dtype
    weights = _edge_weights(edges, edges_from.shape[0], utilities)  # [B, E]

    # Scaled factors of eq. (2); beliefs start as the (masked) utilities.
    prior = utilities / n
    if mask is not None:
        prior = prior.masked_fill(~mask, -math.inf)
    p = payoffs * weights[..., None, None]
    directed = torch.cat([p, p.transpose(-1, -2)], dim=1)  # [B, 2E, A_sender, A_receiver]
    if compiled:  # inductor fuses add + max into one kernel, fast for few actions only
        loop = a > _COMPILED_FUSE_UP_TO_ACTIONS
    else:
        loop = directed.numel() > _LOOP_OVER_SENDER_ACTIONS_ABOVE
    if loop:  # contiguous [A_sender, B, 2E, A_receiver] slices for the loop over sender actions
        directed = directed.permute(2, 0, 1, 3).contiguous()
    norm_weights = None
    if normalize and mask is not None:
        receiver_available = mask.index_select(1, receivers).to(dtype)  # [B, 2E, A]
        norm_weights = receiver_available / receiver_available.sum(-1, keepdim=True)
    active = None if edges is None else torch.cat([edges, edges], dim=1).unsqueeze(-1).to(dtype)

    beliefs = _pass_messages(
        prior, directed, senders, receivers, reverse, norm_weights, active, iterations, normalize, loop
    )
    candidates = beliefs.argmax(-1).transpose(0, 1)  # [B, I, n]
    if not anytime:
        return candidates[:, -1]
    values = _joint_values(utilities, payoffs, edges_from, edges_to, candidates, weights)
    best = values.argmax(1)  # the first best on ties, like a strict ">" running maximum
    return candidates[torch.arange(b, device=utilities.device), best]


_compiled_solve = None


def _get_compiled_solve():
    global _compiled_solve
    if _compiled_solve is None:
        _compiled_solve = torch.compile(_solve, dynamic=False)
    return _compiled_solve


@torch.no_grad()
def max_plus(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    graph: CoordinationGraph,
    action_mask: torch.Tensor | None = None,
    edge_mask: torch.Tensor | None = None,
    iterations: int = 8,
    anytime: bool = True,
    normalize: bool = True,
    compile: bool = False,
) -> torch.Tensor:
    """The greedy joint action of eq. (2) by max-plus (synchronous max-sum message passing).

    Each iteration every agent sends each neighbour, for each of the neighbour's actions, the best
    value it can add through their edge given all its other incoming messages; beliefs are the
    utilities plus incoming messages, and each agent's candidate action is its belief's argmax.
    Utilities are scaled by ``1/n`` and payoffs by ``1/|E_active|`` first, so the messages
    maximise eq. (2) itself. On trees max-plus is exact after ``diameter`` iterations; on loopy
    graphs it is a heuristic, and the *anytime* extension returns the candidate joint action with
    the highest :func:`joint_q` over all iterations (iteration 1 onwards, as the reference does;
    ties go to the earliest).

    Unavailable actions get belief ``-inf`` and are never chosen; message normalisation (subtract
    the mean over the receiver's *available* actions) keeps messages bounded, so float32 is safe.
    Inactive edges (``edge_mask``) carry no messages: the result equals that of the smaller static
    graph without them.

    Args:
        utilities: ``[*B, n, A]``.
        payoffs: ``[*B, E, A, A]`` (symmetrised; rows = action of ``graph.edges_from[e]``).
        graph: the coordination graph.
        action_mask: optional bool ``[*B, n, A]`` of available actions; each agent needs one.
        edge_mask: optional bool ``[*B, E]`` of active edges.
        iterations: number of message-passing iterations (>= 0; 0 gives the utility argmax).
        anytime: keep the best joint action seen instead of the last iteration's.
        normalize: normalise messages after each iteration.
        compile: run it through ``torch.compile`` (one compilation per graph size, number of
            actions and mask combination, seconds each, for any number of states above one, and
            one more for a single state; then several times faster). The result is the same up
            to float rounding.

    Returns:
        int64 ``[*B, n]`` joint actions.

    Raises:
        ValueError: an input that is not a tensor (``graph`` not a CoordinationGraph), shapes or
            dtypes that disagree with each other or with ``graph``, an agent
            without an available action, or a NaN / infinity in ``payoffs`` or at an available
            action of ``utilities``.

    Examples:
        >>> g = CoordinationGraph.full(2)
        >>> climbing = torch.tensor([[[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]]])
        >>> max_plus(torch.zeros(2, 3), climbing, g).tolist()
        [0, 0]
        >>> mask = torch.tensor([[False, True, True], [True, True, True]])
        >>> max_plus(torch.zeros(2, 3), climbing, g, action_mask=mask).tolist()
        [1, 1]
    """
    batch, n, a, n_edges = _check_inputs(utilities, payoffs, graph, action_mask, edge_mask)
    if not isinstance(iterations, int) or isinstance(iterations, bool) or iterations < 0:
        raise ValueError(f"iterations={iterations!r}; expected an int >= 0")
    _check_some_action_available(action_mask)
    _check_finite(utilities, payoffs, action_mask)
    if n_edges == 0 or iterations == 0:
        return _masked_argmax(utilities, action_mask)

    b = math.prod(batch)
    device = utilities.device
    senders, receivers, reverse = graph.directed_edges(device)
    flat = [
        utilities.reshape(b, n, a),
        payoffs.reshape(b, n_edges, a, a),
        None if action_mask is None else action_mask.reshape(b, n, a),
        None if edge_mask is None else edge_mask.reshape(b, n_edges),
    ]
    solve = _solve
    if compile:
        solve = _get_compiled_solve()
        if b > 1:  # one graph for every number of states (dynamo specialises sizes 0 and 1)
            for x in flat:
                if x is not None:
                    torch._dynamo.mark_dynamic(x, 0)
    actions = solve(
        *flat,
        senders,
        receivers,
        reverse,
        senders[:n_edges],  # = graph.edges_from on the device
        receivers[:n_edges],  # = graph.edges_to
        iterations,
        anytime,
        normalize,
        compile,
    )
    return actions.reshape(*batch, n)


@torch.no_grad()
def brute_force_argmax(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    graph: CoordinationGraph,
    action_mask: torch.Tensor | None = None,
    edge_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The exact argmax of eq. (2) over all available joint actions (the test oracle).

    Builds the full table ``Q[b, a_0, ..., a_{n-1}]`` by broadcasting each utility and payoff
    along its agents' axes (independent of :func:`joint_q`'s gathers) and takes its argmax.

    Args:
        utilities, payoffs, graph, action_mask, edge_mask: as for :func:`max_plus`.

    Returns:
        int64 ``[*B, n]`` optimal joint actions.

    Raises:
        ValueError: as for :func:`max_plus`, and for more than 10**6 joint actions.

    Examples:
        >>> g = CoordinationGraph.full(2)
        >>> climbing = torch.tensor([[[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]]])
        >>> brute_force_argmax(torch.zeros(2, 3), climbing, g).tolist()
        [0, 0]
    """
    batch, n, a, n_edges = _check_inputs(utilities, payoffs, graph, action_mask, edge_mask)
    if a**n > _BRUTE_FORCE_MAX_JOINT_ACTIONS:
        raise ValueError(
            f"utilities has shape {_shape(utilities)}: A**n = {a}**{n} joint actions; "
            f"expected at most {_BRUTE_FORCE_MAX_JOINT_ACTIONS} for enumeration"
        )
    _check_some_action_available(action_mask)
    _check_finite(utilities, payoffs, action_mask)
    b = math.prod(batch)
    u = utilities.reshape(b, n, a)
    if action_mask is not None:
        u = u.masked_fill(~action_mask.reshape(b, n, a), -math.inf)
    p = payoffs.reshape(b, n_edges, a, a)
    weights = _edge_weights(None if edge_mask is None else edge_mask.reshape(b, n_edges), n_edges, u)
    pairs = graph.pairs()
    chunk = max(1, (1 << 22) // a**n)  # samples per table, to bound memory
    out = []
    for start in range(0, b, chunk):
        rows = slice(start, start + chunk)
        table = u.new_zeros((u[rows].shape[0], *([a] * n)))
        for i in range(n):
            shape = [table.shape[0]] + [a if k == i else 1 for k in range(n)]
            table = table + u[rows, i].reshape(shape) / n
        for e, (i, j) in enumerate(pairs):
            shape = [table.shape[0]] + [a if k in (i, j) else 1 for k in range(n)]
            table = table + (p[rows, e] * weights[rows, e, None, None]).reshape(shape)
        flat = table.reshape(table.shape[0], -1).argmax(-1)
        out.append(torch.stack(torch.unravel_index(flat, (a,) * n), dim=-1))
    return torch.cat(out).reshape(*batch, n)
