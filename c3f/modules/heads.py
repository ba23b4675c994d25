"""The DCG value heads: utilities f^v, pairwise payoffs f^e and the optional state value (DCG-S)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from c3f.modules.graph import CoordinationGraph

__all__ = ["PayoffHead", "StateValueHead", "UtilityHead", "mlp"]


def mlp(in_features: int, hidden: Sequence[int], out_features: int) -> nn.Sequential:
    """``Linear -> ReLU -> ... -> Linear``; with no hidden layer a single ``Linear`` (the reference's default)."""
    sizes = [in_features, *hidden, out_features]
    layers: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        if i:
            layers.append(nn.ReLU())
        layers.append(nn.Linear(fan_in, fan_out))
    return nn.Sequential(*layers)


class UtilityHead(nn.Module):
    """f^v: per-agent action utilities from the history, ``[*, N, H] -> [*, N, A]``, shared by agents.

    Examples:
        >>> UtilityHead(8, 5)(torch.randn(2, 3, 8)).shape
        torch.Size([2, 3, 5])
    """

    def __init__(self, hidden_size: int, n_actions: int, hidden_layers: Sequence[int] = ()) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.net = mlp(hidden_size, hidden_layers, n_actions)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        return self.net(history)


class PayoffHead(nn.Module):
    """f^e: symmetrised pairwise payoffs for the edges of a coordination graph, ``[*, N, H] -> [*, E, A, A]``.

    For edge ``e = (i, j)`` the head evaluates one network on both orders and averages (eq. 2):
    ``payoffs[e, a_i, a_j] = 1/2 [f(a_i, a_j | h_i, h_j) + f(a_j, a_i | h_j, h_i)]``. The second term is
    transposed out of place: the reference's in-place ``transpose`` write aliases its own input
    (reference/dcg.md, section 6).

    With ``rank=K`` the network outputs ``K`` pairs of ``A``-vectors and
    ``f(a_i, a_j) = sum_k left_k[a_i] * right_k[a_j]`` (low-rank DCG); otherwise all ``A * A`` values.

    Args:
        hidden_size: H.
        n_actions: A.
        graph: whose edges get payoffs; :attr:`graph` may be replaced by another graph (another
            team size), since the parameters do not depend on it.
        rank: None for full rank, else K >= 1.
        hidden_layers: hidden sizes of the payoff MLP (reference: none).

    Examples:
        >>> head = PayoffHead(8, 5, CoordinationGraph.full(3))
        >>> p = head(torch.randn(2, 3, 8))
        >>> p.shape
        torch.Size([2, 3, 5, 5])
    """

    def __init__(
        self,
        hidden_size: int,
        n_actions: int,
        graph: CoordinationGraph,
        rank: int | None = None,
        hidden_layers: Sequence[int] = (),
    ) -> None:
        super().__init__()
        if rank is not None and (not isinstance(rank, int) or rank < 1):
            raise ValueError(f"rank={rank!r}; expected None (full rank) or an int >= 1")
        self.n_actions, self.rank, self.graph = n_actions, rank, graph
        out = n_actions * n_actions if rank is None else 2 * rank * n_actions
        self.net = mlp(2 * hidden_size, hidden_layers, out)

    def forward(self, history: torch.Tensor) -> torch.Tensor:
        if len(self.net) == 1 and self.rank is None:
            return self._linear_full_rank(history)
        first = self.net[0]
        hidden = history.shape[-1]
        # Directed edge d < E is (i, j), d >= E is (j, i): both orders of every edge.
        senders, receivers, _ = self.graph.directed_edges(history.device)
        # The first layer is linear in [h_i, h_j]: W [h_i; h_j] + b = W_1 h_i + W_2 h_j + b, so it is
        # applied to the N agents and gathered per directed edge, not to 2E concatenated pairs.
        z = nn.functional.linear(history, first.weight[:, :hidden])[..., senders, :]
        z = z + nn.functional.linear(history, first.weight[:, hidden:], first.bias)[..., receivers, :]
        out = self.net[1:](z) if len(self.net) > 1 else z  # [*, 2E, out]
        a = self.n_actions
        if self.rank is None:
            f = out.unflatten(-1, (a, a))
        else:
            factors = out.unflatten(-1, (self.rank, 2, a))
            f = torch.einsum("...ki,...kj->...ij", factors[..., 0, :], factors[..., 1, :])
        e = self.graph.n_edges
        return 0.5 * (f[..., :e, :, :] + f[..., e:, :, :].transpose(-1, -2))

    def _linear_full_rank(self, history: torch.Tensor) -> torch.Tensor:
        """The reference's head (one linear layer, all ``A * A`` values), per agent, not per edge.

        With ``P_i = W_1 h_i`` and ``Q_i = W_2 h_i`` as ``A x A`` matrices, ``f(h_i, h_j) = P_i + Q_j + b``
        and the symmetrised payoff is ``1/2 [P_i + Q_j + b + (P_j + Q_i + b)^T] = L_i + R_j`` with
        ``L = 1/2 (P + Q^T + b + b^T)`` and ``R = 1/2 (Q + P^T)``: N agents' matrices, then one
        gather and one add per edge, where the general path gathers 2E directed pairs, adds,
        transposes and adds again (about 0.6x the time forward + backward at [8, 121], 5 agents,
        11 actions). The same values up to float rounding.
        """
        first, a = self.net[0], self.n_actions
        hidden = history.shape[-1]
        p = nn.functional.linear(history, first.weight[:, :hidden]).unflatten(-1, (a, a))
        q = nn.functional.linear(history, first.weight[:, hidden:]).unflatten(-1, (a, a))
        bias = first.bias.view(a, a)
        left = 0.5 * (p + q.transpose(-1, -2) + (bias + bias.t()))
        right = 0.5 * (q + p.transpose(-1, -2))
        senders, receivers, _ = self.graph.directed_edges(history.device)
        e = self.graph.n_edges  # directed edge d < E is edge d, from its lower agent to its higher
        return left.index_select(-3, senders[:e]) + right.index_select(-3, receivers[:e])


class StateValueHead(nn.Module):
    """V(s) of DCG-S: a state-dependent bias added to the joint value, ``[*, S] -> [*, 1]``.

    Examples:
        >>> StateValueHead(6)(torch.randn(4, 6)).shape
        torch.Size([4, 1])
    """

    def __init__(self, state_size: int, hidden_size: int = 32) -> None:
        super().__init__()
        self.net = mlp(state_size, [hidden_size], 1)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state)
