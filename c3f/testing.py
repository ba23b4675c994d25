"""Reference implementations that tests and benchmarks compare c3f against.

:func:`reference_max_plus` is a straightforward port of the max-plus of the DCG reference
implementation (``wendelinboehmer/dcg``, ``DeepCoordinationGraphMAC.greedy``; see
``reference/dcg.md`` section 2): float64 messages of shape ``(2, B, E, A)``, two directions
computed separately from the previous messages, normalisation by the mean over *all* receiver
actions, beliefs rebuilt with ``index_add_``, and the anytime joint action re-scored with the
float32 joint value after every iteration. It is written for clarity of comparison, not speed.
"""

from __future__ import annotations

import torch

__all__ = ["reference_joint_q", "reference_max_plus"]


def reference_joint_q(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    edges_from: torch.Tensor,
    edges_to: torch.Tensor,
    actions: torch.Tensor,
) -> torch.Tensor:
    """The reference's ``q_values``: ``[B, n, A], [B, E, A, A], [B, n] -> [B]``."""
    value = utilities.gather(-1, actions.unsqueeze(-1)).squeeze(-1).mean(-1)
    if edges_from.numel() == 0:
        return value
    a = payoffs.shape[-1]
    rows = actions[:, edges_from].unsqueeze(-1).unsqueeze(-1).expand(-1, -1, 1, a)
    picked_rows = payoffs.gather(-2, rows).squeeze(-2)  # [B, E, A_to]
    picked = picked_rows.gather(-1, actions[:, edges_to].unsqueeze(-1)).squeeze(-1)
    return value + picked.mean(-1)


def reference_max_plus(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    edges_from: torch.Tensor,
    edges_to: torch.Tensor,
    action_mask: torch.Tensor | None = None,
    iterations: int = 8,
    normalize: bool = True,
) -> torch.Tensor:
    """The reference's anytime max-plus: ``[B, n, A], [B, E, A, A] -> [B, n]`` int64."""
    b, n, a = utilities.shape
    n_edges = edges_from.numel()
    f_i = utilities.double() / n
    if n_edges == 0 or iterations == 0:
        if action_mask is not None:
            f_i = f_i.masked_fill(~action_mask, float("-inf"))
        return f_i.argmax(-1)
    f_ij = payoffs.double() / n_edges
    if action_mask is not None:
        f_i = f_i.masked_fill(~action_mask, float("-inf"))
    messages = f_i.new_zeros(2, b, n_edges, a)
    beliefs = f_i.clone()
    best_value = utilities.new_full((b,), float("-inf"))
    best_actions = utilities.new_zeros(b, n, dtype=torch.long)
    for _ in range(iterations):
        joint0 = (beliefs[:, edges_from] - messages[1]).unsqueeze(-1) + f_ij
        joint1 = (beliefs[:, edges_to] - messages[0]).unsqueeze(-1) + f_ij.transpose(-1, -2)
        messages = torch.stack([joint0.max(dim=-2)[0], joint1.max(dim=-2)[0]])
        if normalize:
            messages = messages - messages.mean(dim=-1, keepdim=True)
        beliefs = f_i.clone()
        beliefs.index_add_(1, edges_to, messages[0])
        beliefs.index_add_(1, edges_from, messages[1])
        actions = beliefs.argmax(-1)
        value = reference_joint_q(utilities, payoffs, edges_from, edges_to, actions)
        change = value > best_value
        best_value = torch.where(change, value, best_value)
        best_actions[change] = actions[change]
    return best_actions
