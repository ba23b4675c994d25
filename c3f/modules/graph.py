"""Coordination graphs: which pairs of agents share a payoff function.

A :class:`CoordinationGraph` is a static undirected edge list over ``n`` agents. Dynamic graphs
(robots that move in and out of communication range, robots that crash) are a static graph plus a
boolean ``edge_mask [*B, E]`` that switches edges off per sample; :func:`edge_mask_from_positions`
and :func:`edge_mask_from_adjacency` build that mask.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

from c3f._checks import is_int

__all__ = ["CoordinationGraph", "edge_mask_from_adjacency", "edge_mask_from_positions"]


class CoordinationGraph:
    """A static undirected coordination graph over ``n_agents`` agents.

    Edges are stored once each as ``(edges_from[e], edges_to[e])`` with ``edges_from < edges_to``,
    in lexicographic order; payoff tensors ``[*B, E, A, A]`` follow that order, with rows indexed
    by the action of ``edges_from[e]`` and columns by the action of ``edges_to[e]``.

    Args:
        n_agents: number of agents (vertices), at least 1.
        pairs: the undirected edges as ``(i, j)`` pairs, ``i != j``; each pair at most once.

    Examples:
        >>> g = CoordinationGraph.cycle(4)
        >>> g.edges_from.tolist(), g.edges_to.tolist()
        ([0, 0, 1, 2], [1, 3, 2, 3])
        >>> CoordinationGraph.full(3).n_edges
        3
    """

    def __init__(self, n_agents: int, pairs: Iterable[tuple[int, int]]) -> None:
        if not isinstance(n_agents, int) or isinstance(n_agents, bool) or n_agents < 1:
            raise ValueError(f"n_agents={n_agents!r}; expected an int >= 1")
        try:
            pairs = list(pairs)
        except TypeError:
            raise ValueError(f"pairs={pairs!r}; expected an iterable of (i, j) agent pairs") from None
        edges = set()
        for pair in pairs:
            pair = pair.tolist() if hasattr(pair, "tolist") else pair  # a tensor or array row
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2 and all(is_int(v) for v in pair)):
                raise ValueError(f"pairs contains {pair!r}; expected (i, j) pairs of int agent indices")
            i, j = (int(v) for v in pair)
            if not (0 <= i < n_agents and 0 <= j < n_agents) or i == j:
                raise ValueError(
                    f"pairs contains {tuple(pair)}; expected two different agents in [0, {n_agents})"
                )
            edge = (min(i, j), max(i, j))
            if edge in edges:
                raise ValueError(f"pairs contains the edge {edge} twice")
            edges.add(edge)
        ordered = sorted(edges)
        self.n_agents = n_agents
        self.edges_from = torch.tensor([i for i, _ in ordered], dtype=torch.long)
        self.edges_to = torch.tensor([j for _, j in ordered], dtype=torch.long)
        self._directed_cache: dict[torch.device, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    @property
    def n_edges(self) -> int:
        """Number of (undirected) edges E."""
        return self.edges_from.numel()

    def directed_edges(
        self, device: torch.device | str = "cpu"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ``2E`` directed edges used for message passing, as ``(senders, receivers, reverse)``.

        Directed edge ``d < E`` goes from ``edges_from[d]`` to ``edges_to[d]``, ``d >= E`` the other
        way round; ``reverse[d]`` is the opposite directed edge. Cached per device, since max-plus
        asks for them on every call.
        """
        device = torch.device(device)
        if device not in self._directed_cache:
            e = self.n_edges
            ef, et = self.edges_from.to(device), self.edges_to.to(device)
            reverse = torch.cat([torch.arange(e, 2 * e), torch.arange(e)]).to(device)
            self._directed_cache[device] = (torch.cat([ef, et]), torch.cat([et, ef]), reverse)
        return self._directed_cache[device]

    def pairs(self) -> list[tuple[int, int]]:
        """The edges as a list of ``(from, to)`` pairs."""
        return list(zip(self.edges_from.tolist(), self.edges_to.tolist(), strict=True))

    @classmethod
    def full(cls, n: int) -> CoordinationGraph:
        """Every pair of agents (DCG's default)."""
        return cls(n, [(i, j) for i in range(n) for j in range(i + 1, n)])

    @classmethod
    def cycle(cls, n: int) -> CoordinationGraph:
        """Agent ``i`` is linked to ``i + 1`` and the last to the first (n >= 3)."""
        if n < 3:
            raise ValueError(f"n={n}; a cycle needs n >= 3")
        return cls(n, [(i, (i + 1) % n) for i in range(n)])

    @classmethod
    def line(cls, n: int) -> CoordinationGraph:
        """A chain ``0 - 1 - ... - n-1``."""
        return cls(n, [(i, i + 1) for i in range(n - 1)])

    @classmethod
    def star(cls, n: int) -> CoordinationGraph:
        """Agent 0 is the hub, linked to every other agent."""
        return cls(n, [(0, j) for j in range(1, n)])

    @classmethod
    def empty(cls, n: int) -> CoordinationGraph:
        """No edges: the joint value is the mean of the utilities (VDN-like)."""
        return cls(n, [])

    @classmethod
    def from_pairs(cls, n: int, pairs: Iterable[tuple[int, int]]) -> CoordinationGraph:
        """An explicit edge list."""
        return cls(n, pairs)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CoordinationGraph) and (self.n_agents, self.pairs()) == (
            other.n_agents,
            other.pairs(),
        )

    def __hash__(self) -> int:
        return hash((self.n_agents, tuple(self.pairs())))

    def __repr__(self) -> str:
        return f"CoordinationGraph(n_agents={self.n_agents}, n_edges={self.n_edges})"


def edge_mask_from_adjacency(adjacency: torch.Tensor, graph: CoordinationGraph) -> torch.Tensor:
    """The edge mask ``[*B, E]`` of ``graph`` that keeps the edges whose agents are adjacent.

    Args:
        adjacency: bool ``[*B, n, n]``, e.g. an env's ``("agents", "adjacency")`` entry
            (robots within communication range, both alive).
        graph: the coordination graph whose edges are masked.

    Examples:
        >>> adj = torch.tensor([[False, True, False], [True, False, False], [False, False, False]])
        >>> edge_mask_from_adjacency(adj, CoordinationGraph.full(3)).tolist()
        [True, False, False]
    """
    n = graph.n_agents
    if adjacency.dtype != torch.bool or adjacency.ndim < 2 or adjacency.shape[-2:] != (n, n):
        raise ValueError(
            f"adjacency has shape {tuple(adjacency.shape)} and dtype {adjacency.dtype}; "
            f"expected a bool tensor [*B, {n}, {n}]"
        )
    ef, et = graph.edges_from.to(adjacency.device), graph.edges_to.to(adjacency.device)
    return adjacency[..., ef, et]


def edge_mask_from_positions(
    positions: torch.Tensor, graph: CoordinationGraph, radius: float, alive: torch.Tensor | None = None
) -> torch.Tensor:
    """The edge mask ``[*B, E]`` keeping edges between agents at most ``radius`` apart.

    Args:
        positions: ``[*B, n, D]`` agent positions.
        graph: the coordination graph whose edges are masked.
        radius: communication radius, > 0, in the units of ``positions``.
        alive: optional bool ``[*B, n]``; edges touching a dead agent are masked out.

    Examples:
        >>> pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]])
        >>> edge_mask_from_positions(pos, CoordinationGraph.full(3), radius=2.0).tolist()
        [True, False, False]
    """
    n = graph.n_agents
    if positions.ndim < 2 or positions.shape[-2] != n:
        raise ValueError(f"positions has shape {tuple(positions.shape)}; expected [*B, {n}, D]")
    if not radius > 0:
        raise ValueError(f"radius={radius!r}; expected a positive distance")
    if not positions.is_floating_point():  # integer grid positions
        positions = positions.float()
    ef, et = graph.edges_from.to(positions.device), graph.edges_to.to(positions.device)
    dist = (positions[..., ef, :] - positions[..., et, :]).norm(dim=-1)
    mask = dist <= radius
    if alive is not None:
        if alive.dtype != torch.bool or alive.shape != positions.shape[:-1]:
            raise ValueError(
                f"alive has shape {tuple(alive.shape)} and dtype {alive.dtype}; "
                f"expected a bool tensor of shape {tuple(positions.shape[:-1])}"
            )
        mask = mask & alive[..., ef] & alive[..., et]
    return mask
