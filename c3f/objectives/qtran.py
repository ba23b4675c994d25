"""The QTRAN-base loss (Son et al., 2019) on recurrent agents, as pymarl's ``qtran_learner``.

Per valid step, with ``Q_i`` the agents' values, ``h_i`` their histories, ``u`` the taken joint
action and ``u_bar`` the agents' greedy actions (argmax of ``Q_i`` over the available actions):

* ``L_td = (Q_jt(s, h, u) - y)^2`` with ``y`` the value estimator's target (TD(0):
  ``r + gamma (1 - terminated) Q_jt^-(s', h'^-, u*)``, ``u*`` the online agents' greedy next
  actions -- pymarl's ``double_q`` -- and ``h'^-`` the target agents' next histories);
* ``L_opt = (sum_i Q_i(h_i, u_bar_i) - Q_jt(s, h, u_bar) + V_jt(s))^2`` with ``Q_jt`` held constant;
* ``L_nopt = min(0, sum_i Q_i(h_i, u_i) - Q_jt(s, h, u) + V_jt(s))^2`` with ``Q_jt`` held constant;

``loss = L_td + opt_weight * L_opt + nopt_weight * L_nopt`` (pymarl: 1.0 and 0.1), each term a masked
mean over valid steps. ``L_td`` trains ``Q_jt`` (and, through ``h``, the agents), ``L_opt`` and
``L_nopt`` train the agents and ``V_jt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from c3f.modules.agents import AgentNetwork
from c3f.modules.mixers import QTranJointNetwork
from c3f.objectives.common import (
    EpisodeLossKeys,
    EpisodeTDLoss,
    _tuple,
    _unmask_padding,
    masked_td_loss,
    td_summary,
)

__all__ = ["QTranLoss", "QTranNetwork"]


class QTranNetwork(nn.Module):
    """The agents and QTRAN's joint networks as one module (``value_network_params`` keys
    ``("agents", ...)`` and ``("mixer", ...)``)."""

    def __init__(self, agents: AgentNetwork, joint: QTranJointNetwork) -> None:
        super().__init__()
        if not isinstance(agents, AgentNetwork):
            raise ValueError(
                f"agents is a {type(agents).__name__}; expected an AgentNetwork (GRU or UPDeT agents)"
            )
        if not isinstance(joint, QTranJointNetwork):
            raise ValueError(f"joint is a {type(joint).__name__}; expected a QTranJointNetwork")
        self.agents = agents
        self.mixer = joint


class QTranLoss(EpisodeTDLoss):
    """QTRAN-base as a TorchRL ``LossModule`` (see the module docstring); whole episodes ``[B, T]``.

    Args:
        value_network: a :class:`QTranNetwork`.

    Keyword Args:
        opt_weight: the weight of ``L_opt`` (pymarl's ``opt_loss``: 1.0).
        nopt_weight: the weight of ``L_nopt`` (pymarl's ``nopt_min_loss``: 0.1).
        delay_value: keep target parameters.

    Returns (forward):
        ``TensorDict(loss, td_error_abs, q_value, target_value, td_loss, opt_loss, nopt_loss)``;
        ``q_value`` is ``Q_jt`` of the taken actions.
    """

    @dataclass
    class _AcceptedKeys(EpisodeLossKeys):
        """Keys the loss reads; change them with :meth:`set_keys` (and those of
        :class:`~c3f.objectives.common.EpisodeLossKeys`).

        Attributes:
            action_value: per-agent Q-values written by the agent network.
            history: the agents' histories ``h_i`` written by their encoder.
            state: the global state ``Q_jt`` and ``V_jt`` read.
        """

        action_value: NestedKey = ("agents", "action_value")
        history: NestedKey = ("agents", "history")
        state: NestedKey = "state"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [*EpisodeTDLoss.out_keys, "td_loss", "opt_loss", "nopt_loss"]

    value_network: QTranNetwork
    value_network_params: TensorDict
    target_value_network_params: TensorDict

    def __init__(
        self,
        value_network: QTranNetwork,
        *,
        opt_weight: float = 1.0,
        nopt_weight: float = 0.1,
        delay_value: bool = True,
    ) -> None:
        if not isinstance(value_network, QTranNetwork):
            raise ValueError(f"value_network is a {type(value_network).__name__}; expected a QTranNetwork")
        for name, value in (("opt_weight", opt_weight), ("nopt_weight", nopt_weight)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"{name}={value!r}; expected a float >= 0")
        super().__init__()
        self.delay_value, self.opt_weight, self.nopt_weight = (
            delay_value,
            float(opt_weight),
            float(nopt_weight),
        )
        agents = value_network.agents
        self.n_actions = agents.n_actions
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        self._network_in_keys = list(agents.in_keys)
        self.set_keys(
            action_value=agents.action_value_key,
            history=agents.encoder.out_key,
            action=(agents.group, "action"),
            action_mask=(agents.group, "action_mask"),
        )

    def _network(self):
        return self.value_network.agents

    def _set_in_keys(self) -> None:
        state = self.tensor_keys.state
        super()._set_in_keys(state, ("next", *_tuple(state)))

    def parameter_groups(self) -> dict[str, list[tuple[str, ...]]]:
        """``encoder`` and ``utility`` (the agents' Q head), and ``mixer`` (``Q_jt``, ``V_jt``)."""
        groups = {
            group: [("agents", *name.split(".")) for name in names]
            for group, names in self.value_network.agents.parameter_groups().items()
        }
        groups["mixer"] = [
            ("mixer", *name.split(".")) for name, _ in self.value_network.mixer.named_parameters()
        ]
        return groups

    def _joint(self, params: TensorDictBase, state, history, actions: torch.Tensor):
        # Comparison, not F.one_hot: that checks the indices' values, which vmap cannot.
        onehot = (actions.unsqueeze(-1) == torch.arange(self.n_actions, device=actions.device)).long()
        with params.to_module(self.value_network):
            return self.value_network.mixer(state, history, onehot)

    @staticmethod
    def _greedy(q: torch.Tensor, available: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        if available is not None:
            q = q.masked_fill(~available, float("-inf"))
        return q.max(-1)

    def functional_loss(
        self,
        tensordict: TensorDictBase,
        params: TensorDictBase,
        target_params: TensorDictBase | None = None,
    ) -> TensorDict:
        keys = self.tensor_keys
        mask = tensordict.get(keys.mask, None)
        current, online_next = self._sequence_values(tensordict, params)
        q, history = current.get(keys.action_value), current.get(keys.history)  # [B, T, N, A], [B, T, N, H]
        action, state = tensordict.get(keys.action), tensordict.get(keys.state)
        next_td = tensordict.get("next")
        bootstrap = self._bootstrap(tensordict, online_next, params, target_params)
        with torch.no_grad():
            _, next_greedy = self._greedy(bootstrap.online.get(keys.action_value), bootstrap.available)
            next_value, _ = self._joint(
                bootstrap.params, next_td.get(keys.state), bootstrap.target.get(keys.history), next_greedy
            )
            target = self.td_target(tensordict, next_value)

        joint_q, v = self._joint(params, state, history, action)
        td_loss = masked_td_loss(joint_q, target, mask)
        max_q, greedy = self._greedy(q, _unmask_padding(tensordict.get(keys.action_mask, None), mask))
        greedy_joint_q, _ = self._joint(params, state, history, greedy)
        opt_error = max_q.sum(-1) - greedy_joint_q.detach() + v
        chosen = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        nopt_error = (chosen.sum(-1) - joint_q.detach() + v).clamp(max=0)
        zeros = torch.zeros_like(opt_error)
        opt_loss = masked_td_loss(opt_error, zeros, mask)
        nopt_loss = masked_td_loss(nopt_error, zeros, mask)
        loss = td_loss + self.opt_weight * opt_loss + self.nopt_weight * nopt_loss
        out = td_summary(joint_q, target, mask, loss)
        out.update(
            {"td_loss": td_loss.detach(), "opt_loss": opt_loss.detach(), "nopt_loss": nopt_loss.detach()}
        )
        return out
