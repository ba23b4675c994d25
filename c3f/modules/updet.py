"""UPDeT's agent (Hu et al., 2021): a transformer over an agent's entity tokens and a recurrent
hidden token, with policy decoupling.

Every agent's observation is cut into entity blocks (the env's ``observation_entities()``,
:class:`~c3f.envs.conventions.EntitySlots`): the agent itself, and e.g. its teammates, targets or
enemies. Each block becomes one token of width ``E`` (one linear embedding per entity kind: the
kinds' blocks differ in size, where UPDeT's SMAC blocks share one); the previous step's hidden
token joins them, and ``depth`` transformer blocks mix all tokens. The output at the hidden token
is the next hidden state; the output at the self token gives the Q-values of the basic actions,
and the output at entity ``i``'s token the Q-value of its own action (SMAC's "attack enemy ``i``").
No positional encoding: permuting entities of one kind permutes their outputs and leaves the
self token's, hence the basic actions' Q-values, unchanged.

Tokens of absent entities (``presence`` feature 0: an unseen teammate, a padded target) are
masked out of the attention as keys.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict.utils import NestedKey
from torch import nn

from c3f.envs.conventions import EntitySlots
from c3f.modules.agents import AgentNetwork
from c3f.modules.encoder import RecurrentAgentEncoder

__all__ = ["EntityTransformerEncoder", "UPDeTAgentNetwork", "UPDeTQHead", "WideSelfAttention"]


class WideSelfAttention(nn.Module):
    """Multi-head self-attention where every head has the full width ``E`` (UPDeT's, after
    Bloem's "transformers from scratch"), so ``E`` need not divide by ``heads``.

    ``x [*B, K, E]``, ``key_mask [*B, K]`` (True: the token may be attended to) -> ``[*B, K, E]``.
    """

    def __init__(self, embed_dim: int, heads: int) -> None:
        super().__init__()
        self.embed_dim, self.heads = embed_dim, heads
        # queries, keys and values of every head in one matmul
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim * heads, bias=False)
        self.unify = nn.Linear(embed_dim * heads, embed_dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        e, h = self.embed_dim, self.heads

        def split(t: torch.Tensor) -> torch.Tensor:  # [*B, K, h E] -> [*B, h, K, E]
            return t.unflatten(-1, (h, e)).transpose(-3, -2)

        q, k, v = (split(t) for t in self.qkv(x).chunk(3, dim=-1))
        scores = q @ k.transpose(-1, -2) / math.sqrt(e)  # [*B, h, K, K]
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask.unsqueeze(-2).unsqueeze(-3), float("-inf"))
        out = torch.softmax(scores, dim=-1) @ v  # [*B, h, K, E]
        return self.unify(out.transpose(-3, -2).flatten(-2))


class _TransformerBlock(nn.Module):
    """UPDeT's block (post-norm): ``x = LN(x + attn(x)); x = LN(x + FF(x))``, FF of width ``4 E``."""

    def __init__(self, embed_dim: int, heads: int) -> None:
        super().__init__()
        self.attention = WideSelfAttention(embed_dim, heads)
        self.norm1, self.norm2 = nn.LayerNorm(embed_dim), nn.LayerNorm(embed_dim)
        self.ff = nn.Sequential(
            nn.Linear(embed_dim, 4 * embed_dim), nn.ReLU(), nn.Linear(4 * embed_dim, embed_dim)
        )

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.attention(x, key_mask))
        return self.norm2(x + self.ff(x))


def _check_entities(entities: Mapping[str, EntitySlots], observation_size: int) -> dict[str, EntitySlots]:
    if not isinstance(entities, Mapping) or not entities:
        raise ValueError(f"entities={entities!r}; expected a non-empty mapping kind -> EntitySlots")
    out = {}
    for kind, slots in entities.items():
        if not isinstance(slots, EntitySlots):
            raise ValueError(f"entities[{kind!r}]={slots!r}; expected an EntitySlots")
        if slots.count < 0 or slots.size < 1 or slots.start < 0:
            raise ValueError(f"entities[{kind!r}]={slots!r}; expected start >= 0, count >= 0, size >= 1")
        if slots.start + slots.count * slots.size > observation_size:
            raise ValueError(
                f"entities[{kind!r}]={slots!r} ends at {slots.start + slots.count * slots.size}; "
                f"expected blocks inside the observation of size {observation_size}"
            )
        if slots.presence is not None and not 0 <= slots.presence < slots.size:
            raise ValueError(
                f"entities[{kind!r}].presence={slots.presence!r}; expected None or in [0, {slots.size})"
            )
        if slots.count:
            out[kind] = slots
    self_slots = out.get("self")
    if self_slots is None or self_slots.count != 1 or self_slots.presence is not None:
        raise ValueError(
            f"entities['self']={self_slots!r}; expected one always-present block (the agent itself)"
        )
    # the self token first: the basic actions read its output
    return {"self": self_slots, **{k: v for k, v in out.items() if k != "self"}}


class EntityTransformerEncoder(RecurrentAgentEncoder):
    """UPDeT's transformer as a :class:`~c3f.modules.encoder.RecurrentAgentEncoder`: writes every
    token's output ``[*B, N, K, E]`` to ``out_key`` (K tokens in the order of ``entities``, self
    first) and the hidden token's output, ``[*B, N, E]``, as the next state.

    Args:
        entities: ``{kind: EntitySlots}`` (see :mod:`c3f.envs.conventions`), with a ``"self"`` kind.
        observation_size: F.

    Keyword Args:
        embed_dim: token width E (pymarl's UPDeT: 32), also the recurrent state size.
        heads: attention heads (3), each of width E.
        depth: transformer blocks (2).
        n_actions: if given, the previous action one-hot joins the self token.
        group, observation_key, last_action_key, hidden_key, out_key, is_init_key: keys, as
            :class:`~c3f.modules.MultiAgentGRUEncoder`'s (``out_key`` default ``(group, "tokens")``).
    """

    def __init__(
        self,
        entities: Mapping[str, EntitySlots],
        observation_size: int,
        *,
        embed_dim: int = 32,
        heads: int = 3,
        depth: int = 2,
        group: str = "agents",
        out_key: NestedKey | None = None,
        **kwargs,
    ) -> None:
        for name, value in (("heads", heads), ("depth", depth)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}={value!r}; expected an int >= 1")
        super().__init__(
            observation_size,
            hidden_size=embed_dim,
            group=group,
            out_key=out_key or (group, "tokens"),
            **kwargs,
        )
        self.entities = _check_entities(entities, observation_size)
        extra = {"self": self.n_actions or 0}  # the previous action belongs to the agent itself
        self.embed = nn.ModuleDict(
            {
                kind: nn.Linear(slots.size + extra.get(kind, 0), embed_dim)
                for kind, slots in self.entities.items()
            }
        )
        self.blocks = nn.ModuleList(_TransformerBlock(embed_dim, heads) for _ in range(depth))
        self.out = nn.Linear(embed_dim, embed_dim)  # UPDeT's "toprobs"
        self.n_tokens = sum(slots.count for slots in self.entities.values())

    def _inputs(self, tensordict) -> torch.Tensor:
        """Every step's tokens at once (they do not depend on the recurrent state, so a sequence
        embeds them in one call instead of one per step), packed with their presence flags into
        one tensor ``[*B, (T,) N, K * E + K]`` for :meth:`_step`."""
        tokens, present = self._tokens(super()._inputs(tensordict))
        return torch.cat([tokens.flatten(-2), present.to(tokens.dtype)], dim=-1)

    def _tokens(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [*B, N, F (+ A)]`` -> tokens ``[*B, N, K, E]`` and their presence ``[*B, N, K]``."""
        tokens, present = [], []
        obs = x[..., : self.observation_size]
        for kind, slots in self.entities.items():
            blocks = obs[..., slots.start : slots.start + slots.count * slots.size].unflatten(
                -1, (slots.count, slots.size)
            )
            if kind == "self" and self.n_actions:
                blocks = torch.cat([blocks, x[..., self.observation_size :].unsqueeze(-2)], dim=-1)
            tokens.append(self.embed[kind](blocks))
            if slots.presence is None:
                present.append(torch.ones(blocks.shape[:-1], dtype=torch.bool, device=x.device))
            else:
                present.append(blocks[..., slots.presence] > 0)
        return torch.cat(tokens, dim=-2), torch.cat(present, dim=-1)

    def _step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k, e = self.n_tokens, self.hidden_size
        tokens, present = x[..., : k * e].unflatten(-1, (k, e)), x[..., k * e :] > 0.5
        z = torch.cat([tokens, h.unsqueeze(-2)], dim=-2)  # the hidden token last
        mask = torch.cat([present, present.new_ones(present.shape[:-1] + (1,))], dim=-1)
        for block in self.blocks:
            z = block(z, mask)
        z = self.out(z)
        return z[..., :-1, :], z[..., -1, :]


class UPDeTQHead(nn.Module):
    """Policy decoupling: the basic actions' Q-values from the self token, and each action-owning
    entity's Q-value (its own action) from its token: ``tokens [*B, N, K, E] -> [*B, N, A]``.

    Args:
        entities: the encoder's ``entities`` (self first, in token order).
        embed_dim: E.
        n_actions: A; the basic actions are those no entity owns, and come first.
    """

    def __init__(self, entities: Mapping[str, EntitySlots], embed_dim: int, n_actions: int) -> None:
        super().__init__()
        owned, offset, self._spans = 0, 0, []
        for slots in entities.values():
            if slots.first_action is not None:
                self._spans.append((offset, slots.count, slots.first_action))
                owned += slots.count
            offset += slots.count
        self.n_basic = n_actions - owned
        expected = self.n_basic
        for _, count, first in sorted(self._spans, key=lambda span: span[2]):
            if first != expected:
                raise ValueError(
                    f"entity actions start at {first}; expected {expected} (the basic actions 0..{self.n_basic - 1} "
                    f"first, then every entity kind's actions in a contiguous run, of {n_actions} actions in all)"
                )
            expected += count
        if self.n_basic < 1:
            raise ValueError(f"n_actions={n_actions}; expected more than the {owned} entity actions")
        self._spans.sort(key=lambda span: span[2])
        self.basic = nn.Linear(embed_dim, self.n_basic)
        self.entity = nn.Linear(embed_dim, 1) if self._spans else None

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        q = [self.basic(tokens[..., 0, :])]
        for offset, count, _ in self._spans:
            q.append(self.entity(tokens[..., offset : offset + count, :]).squeeze(-1))
        return torch.cat(q, dim=-1)


class UPDeTAgentNetwork(AgentNetwork):
    """Per-agent Q-values ``(group, "action_value")`` ``[*B, N, A]`` from UPDeT's recurrent entity
    transformer, weights shared by all agents: an :class:`~c3f.modules.agents.AgentNetwork` like
    :class:`~c3f.modules.GRUAgentNetwork`, so the value decomposition loss and mixers take it in the
    GRU agents' place (parameter groups ``encoder``: the transformer, ``utility``: the Q head).

    Args:
        entities: ``{kind: EntitySlots}`` of the observation.
        observation_size: F.
        n_actions: A.

    Keyword Args:
        embed_dim, heads, depth: the transformer's (32, 3, 2: pymarl's UPDeT).
        last_action: feed the previous action one-hot to the self token.
        group, observation_key, action_value_key: keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from c3f.envs.conventions import EntitySlots
        >>> entities = {"self": EntitySlots(0, 1, 2), "others": EntitySlots(2, 3, 2, presence=0)}
        >>> net = UPDeTAgentNetwork(entities, 8, 4, embed_dim=16)
        >>> td = TensorDict({"agents": TensorDict({"observation": torch.randn(2, 4, 8)}, [2, 4])}, [2])
        >>> net(td)["agents", "action_value"].shape
        torch.Size([2, 4, 4])
    """

    def __init__(
        self,
        entities: Mapping[str, EntitySlots],
        observation_size: int,
        n_actions: int,
        *,
        embed_dim: int = 32,
        heads: int = 3,
        depth: int = 2,
        last_action: bool = False,
        group: str = "agents",
        observation_key: NestedKey | None = None,
        action_value_key: NestedKey | None = None,
    ) -> None:
        self.check_n_actions(n_actions)
        encoder = EntityTransformerEncoder(
            entities,
            observation_size,
            embed_dim=embed_dim,
            heads=heads,
            depth=depth,
            n_actions=n_actions if last_action else None,
            group=group,
            observation_key=observation_key,
        )
        super().__init__(
            encoder,
            UPDeTQHead(encoder.entities, embed_dim, n_actions),
            n_actions=n_actions,
            group=group,
            action_value_key=action_value_key,
        )
