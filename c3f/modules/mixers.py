"""Mixing networks of value decomposition: ``Q_tot = mix(Q_1, ..., Q_N; s)``.

* :class:`SumMixer` -- VDN (Sunehag et al., 2018): ``Q_tot = sum_i Q_i``.
* :class:`QMixer` -- QMIX (Rashid et al., 2018) as pymarl configures it: a monotonic two-layer
  mixer whose weights come from hypernetworks of the state, with ``hypernet_layers = 2``
  (``state -> 64 -> weights``; TorchRL's ``QMixer`` has the one-layer hypernetworks of
  ``hypernet_layers = 1``), ``mixing_embed_dim = 32`` and ``abs`` on the weights for monotonicity.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["QMixer", "QTranJointNetwork", "SumMixer"]


class SumMixer(nn.Module):
    """VDN's mixer: ``Q_tot = sum_i Q_i``; no parameters, the state is not read.

    Examples:
        >>> SumMixer()(torch.tensor([[1.0, 2.0, 3.0]]), None)
        tensor([6.])
    """

    needs_state = False

    def forward(self, agent_values: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        return agent_values.sum(-1)


class QMixer(nn.Module):
    """QMIX's monotonic mixer with pymarl's two-layer hypernetworks.

    ``Q_tot = w_2(s) . ELU(Q W_1(s) + b_1(s)) + V(s)`` with ``W_1 = |hyper_w_1(s)|`` ``[N, E]``,
    ``w_2 = |hyper_w_final(s)|`` ``[E]``, ``b_1 = hyper_b_1(s)``, ``V(s) = Linear(ReLU(Linear(s)))``,
    so ``dQ_tot / dQ_i >= 0``.

    Args:
        n_agents: N.
        state_size: S.

    Keyword Args:
        embed_dim: E, pymarl's ``mixing_embed_dim`` (32).
        hypernet_embed: pymarl's ``hypernet_embed`` (64), the hidden width of the weight hypernets.
        hypernet_layers: 1 (linear hypernetworks, TorchRL's ``QMixer``) or 2 (pymarl's default).

    Examples:
        >>> mixer = QMixer(3, 5)
        >>> mixer(torch.randn(4, 7, 3), torch.randn(4, 7, 5)).shape
        torch.Size([4, 7])
    """

    needs_state = True

    def __init__(
        self,
        n_agents: int,
        state_size: int,
        *,
        embed_dim: int = 32,
        hypernet_embed: int = 64,
        hypernet_layers: int = 2,
    ) -> None:
        super().__init__()
        for name, value in (
            ("n_agents", n_agents),
            ("state_size", state_size),
            ("embed_dim", embed_dim),
            ("hypernet_embed", hypernet_embed),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}={value!r}; expected an int >= 1")
        if hypernet_layers not in (1, 2):
            raise ValueError(f"hypernet_layers={hypernet_layers!r}; expected 1 or 2")
        self.n_agents, self.state_size, self.embed_dim = n_agents, state_size, embed_dim

        def hypernet(out: int) -> nn.Module:
            if hypernet_layers == 1:
                return nn.Linear(state_size, out)
            return nn.Sequential(
                nn.Linear(state_size, hypernet_embed), nn.ReLU(), nn.Linear(hypernet_embed, out)
            )

        self.hyper_w_1 = hypernet(embed_dim * n_agents)
        self.hyper_w_final = hypernet(embed_dim)
        self.hyper_b_1 = nn.Linear(state_size, embed_dim)
        self.V = nn.Sequential(nn.Linear(state_size, embed_dim), nn.ReLU(), nn.Linear(embed_dim, 1))

    def forward(self, agent_values: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``agent_values [*B, N]``, ``state [*B, S]`` -> ``Q_tot [*B]``."""
        if agent_values.shape[-1] != self.n_agents:
            raise ValueError(
                f"agent_values has shape {tuple(agent_values.shape)}; expected [..., {self.n_agents}]"
            )
        if state is None or state.shape[-1] != self.state_size:
            shape = None if state is None else tuple(state.shape)
            raise ValueError(f"state has shape {shape}; expected [..., {self.state_size}]")
        batch = agent_values.shape[:-1]
        state = state.to(agent_values.dtype)
        w_1 = self.hyper_w_1(state).abs().view(*batch, self.n_agents, self.embed_dim)
        b_1 = self.hyper_b_1(state).unsqueeze(-2)  # [*B, 1, E]
        hidden = nn.functional.elu(agent_values.unsqueeze(-2) @ w_1 + b_1)  # [*B, 1, E]
        w_final = self.hyper_w_final(state).abs().unsqueeze(-1)  # [*B, E, 1]
        return (hidden @ w_final).squeeze(-1).squeeze(-1) + self.V(state).squeeze(-1)


class QTranJointNetwork(nn.Module):
    """QTRAN-base's joint networks (Son et al., 2019; pymarl's ``QTranBase``, ``qtran_paper``
    architecture, ``network_size: small``): the joint action-value ``Q_jt(s, u)`` and the state
    value ``V_jt(s)``.

    ``Q_jt = MLP([s, sum_i enc([h_i, onehot(u_i)])])`` with ``enc`` a two-layer MLP applied to
    every agent (summing makes it permutation invariant over agents), ``V_jt = MLP(s)``; both MLPs
    have two hidden layers of ``embed_dim`` (pymarl: 64).

    Args:
        hidden_size: H, the agents' history size.
        n_actions: A.
        state_size: S.

    Keyword Args:
        embed_dim: the hidden width of ``Q_jt`` and ``V_jt``.

    Examples:
        >>> net = QTranJointNetwork(8, 4, 5)
        >>> q, v = net(torch.randn(3, 5), torch.randn(3, 2, 8), torch.eye(4)[torch.randint(4, (3, 2))])
        >>> q.shape, v.shape
        (torch.Size([3]), torch.Size([3]))
    """

    def __init__(self, hidden_size: int, n_actions: int, state_size: int, *, embed_dim: int = 64) -> None:
        super().__init__()
        for name, value in (
            ("hidden_size", hidden_size),
            ("n_actions", n_actions),
            ("state_size", state_size),
            ("embed_dim", embed_dim),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}={value!r}; expected an int >= 1")
        self.hidden_size, self.n_actions, self.state_size = hidden_size, n_actions, state_size
        encoding = hidden_size + n_actions

        def mlp(inputs: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Linear(inputs, embed_dim),
                nn.ReLU(),
                nn.Linear(embed_dim, embed_dim),
                nn.ReLU(),
                nn.Linear(embed_dim, 1),
            )

        self.action_encoding = nn.Sequential(
            nn.Linear(encoding, encoding), nn.ReLU(), nn.Linear(encoding, encoding)
        )
        self.Q = mlp(state_size + encoding)
        self.V = mlp(state_size)

    def forward(
        self, state: torch.Tensor, history: torch.Tensor, actions_onehot: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``state [*B, S]``, ``history [*B, N, H]``, ``actions_onehot [*B, N, A]`` ->
        ``(Q_jt [*B], V_jt [*B])``."""
        if state.shape[-1] != self.state_size:
            raise ValueError(f"state has shape {tuple(state.shape)}; expected [..., {self.state_size}]")
        if history.shape[-1] != self.hidden_size or actions_onehot.shape[-1] != self.n_actions:
            raise ValueError(
                f"history {tuple(history.shape)} / actions_onehot {tuple(actions_onehot.shape)}; expected "
                f"[..., N, {self.hidden_size}] / [..., N, {self.n_actions}]"
            )
        state = state.to(history.dtype)
        agents = self.action_encoding(torch.cat([history, actions_onehot.to(history.dtype)], dim=-1)).sum(-2)
        q = self.Q(torch.cat([state, agents], dim=-1)).squeeze(-1)
        return q, self.V(state).squeeze(-1)
