"""History encoders over an agent dimension: what a recurrent agent network shares, and DCG's GRU.

:class:`RecurrentAgentEncoder` holds what every recurrent per-agent encoder needs in TorchRL --
the keys, the primer of the recurrent state, and stepping (acting) vs unrolling over a time dim
with episode resets (inside a loss) --; a subclass says only how one step maps its input and the
previous state to its output and next state. :class:`MultiAgentGRUEncoder` is DCG's:
``h_t^i = GRUCell(ReLU(W [o_t^i, onehot(a_{t-1}^i)]), h_{t-1}^i)``, the same weights for every agent,
and no agent-id input by default, so one encoder serves any team size and robot composition.
UPDeT's entity transformer (:mod:`c3f.modules.updet`) is the other subclass.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from c3f._checks import values_checkable

__all__ = ["MultiAgentGRUEncoder", "RecurrentAgentEncoder"]


class RecurrentAgentEncoder(TensorDictModuleBase):
    """Base of the per-agent recurrent encoders: reads the agents' observations ``[*B, N, F]`` (and,
    with ``n_actions``, their previous action one-hot ``[*B, N, A]``), the recurrent state
    ``[*B, N, H]`` and the root ``is_init`` flag ``[*B, 1]`` (from :class:`~torchrl.envs.InitTracker`;
    a missing state or flag counts as zeros / False); writes its output to ``out_key`` and the next
    state to ``("next", hidden_key)``.

    * **Step mode** (acting, the default): one step; the state restarts from zeros where
      ``is_init`` is set.
    * **Sequence mode** (under :func:`torchrl.modules.set_recurrent_mode` ``(True)``, as inside a
      :class:`~torchrl.objectives.LossModule`): the input has a time dim as its last batch dim,
      ``[*B, T]``; the recurrence unrolls from the state stored at ``t = 0`` and restarts where
      ``is_init`` is set, so it reproduces a step-by-step rollout across episode resets.

    Subclasses implement :meth:`_step` (and may implement :meth:`_unroll` faster than a loop).
    """

    def __init__(
        self,
        observation_size: int,
        *,
        hidden_size: int,
        n_actions: int | None = None,
        group: str = "agents",
        observation_key: NestedKey | None = None,
        last_action_key: NestedKey | None = None,
        hidden_key: NestedKey | None = None,
        out_key: NestedKey | None = None,
        is_init_key: NestedKey = "is_init",
    ) -> None:
        super().__init__()
        for name, value in (("observation_size", observation_size), ("hidden_size", hidden_size)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r}; expected an int >= 1")
        if n_actions is not None and (not isinstance(n_actions, int) or n_actions < 1):
            raise ValueError(f"n_actions={n_actions!r}; expected None or an int >= 1")
        self.observation_size, self.hidden_size, self.n_actions = observation_size, hidden_size, n_actions
        self.observation_key = observation_key or (group, "observation")
        self.last_action_key = (last_action_key or (group, "prev_action")) if n_actions else None
        self.hidden_key = hidden_key or (group, "rnn_hidden")
        self.out_key = out_key or (group, "history")
        self.is_init_key = is_init_key
        self.in_keys = [self.observation_key, *([self.last_action_key] if n_actions else [])]
        self.in_keys += [self.hidden_key, self.is_init_key]
        self.out_keys = [self.out_key, ("next", *_as_tuple(self.hidden_key))]

    def make_primer(self, n_agents: int) -> TensorDictPrimer:
        """The env transform that adds the zero recurrent state (and previous action) at reset.

        Append it to the env together with :class:`~torchrl.envs.InitTracker`.
        """
        entries = {self.hidden_key: Unbounded((n_agents, self.hidden_size))}
        if self.n_actions:
            entries[self.last_action_key] = Unbounded((n_agents, self.n_actions))
        # (group, name) keys are per-agent entries of the group's [N]-shaped Composite.
        groups = {_as_tuple(key)[0] for key in entries if len(_as_tuple(key)) == 2}
        spec = Composite({group: Composite(shape=(n_agents,)) for group in groups})
        for key, leaf in entries.items():
            spec[_as_tuple(key)] = leaf
        return TensorDictPrimer(spec, reset_key="_reset", expand_specs=True)

    def _inputs(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The per-step input ``[*B, (T,) N, F (+ A)]``: the observation (and previous action)."""
        obs = tensordict.get(self.observation_key)
        if obs.shape[-1] != self.observation_size:
            raise ValueError(
                f"{self.observation_key} has shape {tuple(obs.shape)}; expected [..., N, {self.observation_size}]"
            )
        if self.n_actions:
            obs = torch.cat([obs, tensordict.get(self.last_action_key).to(obs.dtype)], dim=-1)
        return obs

    def _step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: ``(output, next state)`` from the input ``x [*B, N, ...]`` and state ``h [*B, N, H]``."""
        raise NotImplementedError(f"{type(self).__name__} does not implement _step")

    def _unroll(self, x: torch.Tensor, h: torch.Tensor, t_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The whole sequence ``x [*B, T, N, ...]`` from ``h [*B, N, H]`` with no reset after ``t = 0``:
        ``(outputs, states)`` stacked on ``t_dim``."""
        outs, states = [], []
        for t in range(x.shape[t_dim]):
            out, h = self._step(x.select(t_dim, t), h)
            outs.append(out)
            states.append(h)
        return torch.stack(outs, dim=t_dim), torch.stack(states, dim=t_dim)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = self._inputs(tensordict)  # [*B, (T,) N, ...]
        h0 = tensordict.get(self.hidden_key, None)
        is_init = tensordict.get(self.is_init_key, None)
        if recurrent_mode():
            if tensordict.batch_dims < 1:
                raise ValueError("sequence mode needs a time dim as the last batch dim of the input")
            t_dim = tensordict.batch_dims - 1
            n_dim = t_dim + 1  # the agent dim
            h = x.new_zeros(*x.shape[:t_dim], x.shape[n_dim], self.hidden_size)
            if h0 is not None:
                h = h0.select(t_dim, 0).to(x.dtype)
            if is_init is not None:
                h = h.masked_fill(is_init.select(t_dim, 0).unsqueeze(-1), 0.0)
            # Whether a reset lies inside the sequence is data-dependent: under vmap, step always.
            if is_init is None or (
                values_checkable() and not is_init.narrow(t_dim, 1, is_init.shape[t_dim] - 1).any()
            ):
                out, states = self._unroll(x, h, t_dim)
            else:
                outs, hs = [], []
                for t in range(x.shape[t_dim]):
                    if t and is_init is not None:
                        h = h.masked_fill(is_init.select(t_dim, t).unsqueeze(-1), 0.0)
                    step_out, h = self._step(x.select(t_dim, t), h)
                    outs.append(step_out)
                    hs.append(h)
                out, states = torch.stack(outs, dim=t_dim), torch.stack(hs, dim=t_dim)
        else:
            n_dim = tensordict.batch_dims
            h = x.new_zeros(*x.shape[: n_dim + 1], self.hidden_size) if h0 is None else h0.to(x.dtype)
            if is_init is not None:
                h = h.masked_fill(is_init.unsqueeze(-1), 0.0)
            out, states = self._step(x, h)
        tensordict.set(self.out_key, out)
        tensordict.set(("next", *_as_tuple(self.hidden_key)), states)
        return tensordict


class MultiAgentGRUEncoder(RecurrentAgentEncoder):
    """A GRU history encoder over an agent dimension, with parameters shared across agents: DCG's
    (and the value-decomposition agents') :class:`RecurrentAgentEncoder`, whose output, the history
    ``h_t`` at ``out_key``, is also its next state.

    Args:
        observation_size: F, the per-agent observation size.

    Keyword Args:
        hidden_size: H (the reference uses 64).
        n_actions: if given, the previous action one-hot (``last_action_key``) is part of the input.
        group: the agent group of the default keys.
        observation_key, last_action_key, hidden_key, out_key: keys; default ``(group, "observation")``,
            ``(group, "prev_action")``, ``(group, "rnn_hidden")``, ``(group, "history")``.
        is_init_key: the root reset flag (default ``"is_init"``).

    Examples:
        >>> from tensordict import TensorDict
        >>> enc = MultiAgentGRUEncoder(4, hidden_size=8)
        >>> td = TensorDict({"agents": TensorDict({"observation": torch.randn(3, 5, 4)}, [3, 5])}, [3])
        >>> enc(td)["agents", "history"].shape
        torch.Size([3, 5, 8])
    """

    def __init__(self, observation_size: int, *, hidden_size: int = 64, **kwargs) -> None:
        super().__init__(observation_size, hidden_size=hidden_size, **kwargs)
        self.embed = nn.Linear(observation_size + (self.n_actions or 0), hidden_size)
        self.cell = nn.GRUCell(hidden_size, hidden_size)

    def _inputs(self, tensordict: TensorDictBase) -> torch.Tensor:
        return torch.relu(self.embed(super()._inputs(tensordict)))

    def _step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not values_checkable():
            # vmap has no batching rule for gru_cell (it would loop over the batch): its formula.
            h = _gru_cell(self.cell, x, h)
        else:
            h = self.cell(x.reshape(-1, x.shape[-1]), h.reshape(-1, h.shape[-1])).view(h.shape)
        return h, h

    def _unroll(self, x: torch.Tensor, h: torch.Tensor, t_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        """One fused ``torch.gru`` call over the cell's own weights: the same recurrence as stepping
        :attr:`cell` (same values), about 1.6x faster forward + backward than a Python loop."""
        seq = x.movedim(t_dim, 0)  # [T, *B, N, H]
        shape = seq.shape
        seq = seq.reshape(shape[0], -1, shape[-1])
        cell = self.cell
        params = [cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh]
        # cuDNN's GRU has no double backward (second-order MAML): the native kernel on CUDA too.
        with torch.backends.cudnn.flags(enabled=False):
            out, _ = torch.gru(
                seq, h.reshape(1, -1, h.shape[-1]), params, True, 1, 0.0, self.training, False, False
            )
        out = out.reshape(shape[:-1] + (self.hidden_size,)).movedim(0, t_dim)
        return out, out


def _gru_cell(cell: nn.GRUCell, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``nn.GRUCell``'s update (gates r, z, n in its weights' order) in plain ops."""
    gi = nn.functional.linear(x, cell.weight_ih, cell.bias_ih)
    gh = nn.functional.linear(h, cell.weight_hh, cell.bias_hh)
    i_r, i_z, i_n = gi.chunk(3, -1)
    h_r, h_z, h_n = gh.chunk(3, -1)
    r, z = torch.sigmoid(i_r + h_r), torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    return n + z * (h - n)


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
