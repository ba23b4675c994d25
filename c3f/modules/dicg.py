"""DICG's implicit coordination graph (Li et al., 2021; ``sisl/DICG``'s ``attention_module`` and
``graph_conv_module``) as the Q head of an agent network.

From the agents' embeddings ``e_i`` (here: their GRU histories), a soft adjacency by bilinear
("general") attention, ``M_ij = softmax_j(e_i^T W_a e_j)`` (every agent, itself included), then
``L`` graph convolutions ``E^(l+1) = relu(M E^(l) W_l)``, and per-agent Q-values from the
residual ``e_i + E_i^(L)``. The graph is centralised at execution (every agent's Q-values read every
agent's history), as in DICG-CE and as DCG's max-plus.
"""

from __future__ import annotations

import torch
from torch import nn

from c3f.modules.heads import UtilityHead

__all__ = ["DICGHead"]


class DICGHead(nn.Module):
    """Per-agent Q-values through DICG's attention graph, ``[*, N, H] -> [*, N, A]``.

    Args:
        hidden_size: H, the embedding width.
        n_actions: A.

    Keyword Args:
        gcn_layers: L, graph convolutions (DICG: 2).
        residual: add the embeddings to the last convolution's output (DICG: True).

    Examples:
        >>> head, embeddings = DICGHead(8, 5), torch.randn(2, 3, 8)
        >>> head(embeddings).shape, torch.allclose(head.adjacency(embeddings).sum(-1), torch.ones(2, 3))
        (torch.Size([2, 3, 5]), True)
    """

    def __init__(
        self, hidden_size: int, n_actions: int, *, gcn_layers: int = 2, residual: bool = True
    ) -> None:
        super().__init__()
        if not isinstance(gcn_layers, int) or isinstance(gcn_layers, bool) or gcn_layers < 1:
            raise ValueError(f"gcn_layers={gcn_layers!r}; expected an int >= 1")
        self.attention = nn.Linear(hidden_size, hidden_size, bias=False)  # W_a
        self.convolutions = nn.ModuleList(
            nn.Linear(hidden_size, hidden_size, bias=False) for _ in range(gcn_layers)
        )
        self.residual = bool(residual)
        self.utility = UtilityHead(hidden_size, n_actions)
        self.n_actions = n_actions

    def adjacency(self, embeddings: torch.Tensor) -> torch.Tensor:
        """The soft adjacency ``M`` ``[*, N, N]``, each row a distribution over the agents."""
        scores = self.attention(embeddings) @ embeddings.transpose(-1, -2)  # [*, i, j] = e_i^T W_a e_j
        return scores.softmax(-1)

    def forward(self, embeddings: torch.Tensor) -> torch.Tensor:
        adjacency = self.adjacency(embeddings)
        x = embeddings
        for convolution in self.convolutions:
            x = torch.relu(convolution(adjacency @ x))
        return self.utility(embeddings + x if self.residual else x)
