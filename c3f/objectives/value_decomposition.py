"""The TD loss of the value-decomposition baselines -- IQL, VDN, QMIX -- on recurrent agents.

pymarl's ``QLearner`` on whole episodes, with double Q (pymarl's ``double_q: True``): the online
agents choose every agent's greedy next action ``a*_i`` (argmax over its available actions), the
target agents evaluate it, and

* **IQL** (no mixer): every agent learns its own ``Q_i`` towards the team reward,
  ``y_t^i = r_t + gamma (1 - terminated_t) Q_i^-(tau_{t+1}^i, a*_i)``;
* **VDN** (:class:`~c3f.modules.mixers.SumMixer`) and **QMIX**
  (:class:`~c3f.modules.mixers.QMixer`): the team learns
  ``Q_tot = mix(Q_1(tau^1, a^1), ..., Q_N(tau^N, a^N); s)`` towards
  ``y_t = r_t + gamma (1 - terminated_t) mix^-(Q_1^-(., a*_1), ...; s_{t+1})``.

The target is the value estimator's (TD(0), n-step, TD(lambda)) on that bootstrap value, as in
:class:`~c3f.objectives.DCGLoss`; padded steps do not count.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from c3f.modules.agents import AgentNetwork
from c3f.objectives.common import (
    LOSS_FUNCTIONS,
    EpisodeLossKeys,
    EpisodeTDLoss,
    _tuple,
    masked_td_loss,
    td_summary,
)

__all__ = ["ValueDecompositionLoss", "ValueDecompositionNetwork"]


class ValueDecompositionNetwork(nn.Module):
    """The agents and (optionally) the mixer as one module, so one parameter tree holds both
    (``value_network_params`` keys ``("agents", ...)`` and ``("mixer", ...)``).

    Args:
        agents: the agents (:class:`~c3f.modules.GRUAgentNetwork`, UPDeT's network).
        mixer: a mixer ``(agent_values [*B, N], state [*B, S] | None) -> [*B]`` with a
            ``needs_state`` attribute, or None (IQL: no mixing).
    """

    def __init__(self, agents: AgentNetwork, mixer: nn.Module | None = None) -> None:
        super().__init__()
        if not isinstance(agents, AgentNetwork):
            raise ValueError(
                f"agents is a {type(agents).__name__}; expected an AgentNetwork (GRU or UPDeT agents)"
            )
        if mixer is not None and not hasattr(mixer, "needs_state"):
            raise ValueError(
                f"mixer is a {type(mixer).__name__}; expected a c3f mixer (with needs_state) or None"
            )
        self.agents = agents
        self.mixer = mixer


class ValueDecompositionLoss(EpisodeTDLoss):
    """IQL / VDN / QMIX TD loss (see the module docstring) as a TorchRL ``LossModule``.

    Expects whole episodes ``[B, T]`` (time last), as :class:`~c3f.objectives.DCGLoss` does.

    Args:
        value_network: a :class:`ValueDecompositionNetwork`.

    Keyword Args:
        delay_value: keep target parameters (update them with ``SoftUpdate``/``HardUpdate``).
        loss_function: ``"l2"``, ``"smooth_l1"`` or ``"l1"``.

    Returns (forward):
        ``TensorDict(loss, td_error_abs, q_value, target_value)``: for IQL over agents and valid
        steps, otherwise over valid steps of ``Q_tot``.

    Examples:
        >>> from c3f.modules.agents import GRUAgentNetwork
        >>> from c3f.modules.mixers import SumMixer
        >>> from torchrl.objectives import SoftUpdate
        >>> B, T, N, F, A = 4, 5, 2, 3, 4
        >>> network = ValueDecompositionNetwork(GRUAgentNetwork(F, A, hidden_size=8), SumMixer())  # VDN
        >>> loss = ValueDecompositionLoss(network)
        >>> updater = SoftUpdate(loss, tau=0.01)
        >>> agents = lambda: TensorDict({"observation": torch.randn(B, T, N, F)}, [B, T, N])
        >>> done = torch.zeros(B, T, 1, dtype=torch.bool)
        >>> td = TensorDict({"agents": agents(), "is_init": done.clone(),
        ...                  "next": TensorDict({"agents": agents(), "reward": torch.randn(B, T, 1),
        ...                                      "done": done, "terminated": done}, [B, T])}, [B, T])
        >>> td["agents", "action"] = torch.randint(A, (B, T, N))
        >>> out = loss(td)
        >>> out["loss"].backward()
        >>> sorted(out.keys())
        ['loss', 'q_value', 'target_value', 'td_error_abs']
    """

    @dataclass
    class _AcceptedKeys(EpisodeLossKeys):
        """Keys the loss reads; change them with :meth:`set_keys` (and those of
        :class:`~c3f.objectives.common.EpisodeLossKeys`).

        Attributes:
            action_value: per-agent Q-values written by the agent network.
            state: the global state the QMIX mixer reads (unread by VDN and IQL).
        """

        action_value: NestedKey = ("agents", "action_value")
        state: NestedKey = "state"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    value_network: ValueDecompositionNetwork
    value_network_params: TensorDict
    target_value_network_params: TensorDict

    def __init__(
        self, value_network: ValueDecompositionNetwork, *, delay_value: bool = True, loss_function: str = "l2"
    ) -> None:
        if not isinstance(value_network, ValueDecompositionNetwork):
            raise ValueError(
                f"value_network is a {type(value_network).__name__}; expected a ValueDecompositionNetwork"
            )
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"loss_function={loss_function!r}; expected one of {LOSS_FUNCTIONS}")
        super().__init__()
        self.delay_value, self.loss_function = delay_value, loss_function
        agents = value_network.agents
        self.mixer_kind = "none" if value_network.mixer is None else type(value_network.mixer).__name__
        self._needs_state = value_network.mixer is not None and value_network.mixer.needs_state
        self._mixes = value_network.mixer is not None
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        self._network_in_keys = list(agents.in_keys)
        self.n_actions = agents.n_actions
        self.set_keys(
            action_value=agents.action_value_key,
            action=(agents.group, "action"),
            action_mask=(agents.group, "action_mask"),
        )

    def _network(self):
        return self.value_network.agents

    def _set_in_keys(self) -> None:
        state = self.tensor_keys.state
        super()._set_in_keys(*((state, ("next", *_tuple(state))) if self._needs_state else ()))

    def parameter_groups(self) -> dict[str, list[tuple[str, ...]]]:
        """``encoder`` and ``utility`` (the agents' Q head) and, for QMIX, ``mixer``."""
        groups = {
            group: [("agents", *name.split(".")) for name in names]
            for group, names in self.value_network.agents.parameter_groups().items()
        }
        mixer = (
            [("mixer", *name.split(".")) for name, _ in self.value_network.mixer.named_parameters()]
            if self._mixes
            else []
        )
        if mixer:
            groups["mixer"] = mixer
        return groups

    def _mix(self, params: TensorDictBase, values: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
        with params.to_module(self.value_network):
            return self.value_network.mixer(values, state)

    def functional_loss(
        self,
        tensordict: TensorDictBase,
        params: TensorDictBase,
        target_params: TensorDictBase | None = None,
    ) -> TensorDict:
        keys = self.tensor_keys
        mask = tensordict.get(keys.mask, None)
        current, online_next = self._sequence_values(tensordict, params)
        action = tensordict.get(keys.action)
        chosen = current.get(keys.action_value).gather(-1, action.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        next_td = tensordict.get("next")
        bootstrap = self._bootstrap(tensordict, online_next, params, target_params)
        with torch.no_grad():
            next_q = bootstrap.online.get(keys.action_value)
            if bootstrap.available is not None:
                next_q = next_q.masked_fill(~bootstrap.available, float("-inf"))
            a_star = next_q.argmax(-1, keepdim=True)
            next_values = bootstrap.target.get(keys.action_value).gather(-1, a_star).squeeze(-1)  # [B, T, N]
        if self._mixes:
            state = tensordict.get(keys.state) if self._needs_state else None
            q_taken = self._mix(params, chosen, state)  # [B, T]
            with torch.no_grad():
                next_state = next_td.get(keys.state) if self._needs_state else None
                next_value = self._mix(bootstrap.params, next_values, next_state)
                target = self.td_target(tensordict, next_value)
            loss = masked_td_loss(q_taken, target, mask, self.loss_function)
            return td_summary(q_taken, target, mask, loss)
        # IQL: the agent dim joins the batch, before time: [*B, N, T], each agent with the team's
        # reward and end flags (as BenchMARL's IQL copies them).
        with torch.no_grad():
            per_agent = tensordict.select(
                *[("next", *_tuple(k)) for k in (keys.reward, keys.done, keys.terminated)]
            )
            t_dim = tensordict.batch_dims - 1
            shape = (*tensordict.shape[:t_dim], chosen.shape[-1], tensordict.shape[t_dim])
            per_agent = per_agent.unsqueeze(t_dim).expand(*shape)
            target = self.td_target(per_agent, next_values.movedim(-1, -2))
        q_taken = chosen.movedim(-1, -2)
        agent_mask = None if mask is None else mask.unsqueeze(-2).expand_as(q_taken)
        loss = masked_td_loss(q_taken, target, agent_mask, self.loss_function)
        return td_summary(q_taken, target, agent_mask, loss)
