"""RODE's losses (``TonghanWang/RODE`` ``rode_learner.py``) on whole episodes, and the role clustering.

Three terms, one backward pass:

* **actions**: QMIX's TD loss on the action values of the role each agent acted under,
  ``Q_tot = mix(Q_{rho_1}(tau^1, a^1), ...; s)``, towards ``r + gamma mix^-(Q^-_{rho'_i}(tau'^i,
  a*_i); s')`` with double Q (``a*_i`` the online argmax over the available actions, as RODE's
  target, which does not restrict it to the role) and ``rho'_i`` the role held at the next step;
* **roles**: a second QMIX mixer on the role values at the steps a role was chosen,
  ``Q^beta_tot = mix^beta(Q^beta(tau^i_t, rho^i_t); s_t)``, towards the c-step return
  ``sum_{j < n} gamma^j r_{t+j} + gamma^n (1 - terminated) mix^beta-(Q^beta-(tau_{t+n}, rho*); s_{t+n})``
  (``n = min(c, steps left)``, double Q over the existing roles). RODE sums the c rewards
  undiscounted and bootstraps with a single gamma; the discounted semi-MDP return is used here;
* **action representations** (until the roles are clustered): ``||o'_pred - o'||_2 + 10 (r_pred - r)^2``
  (RODE's ``pred_obs_loss + 10 * pred_r_loss``). RODE steps it with its own optimiser and clip;
  here it joins the one optimiser and clip (its parameters touch no other term).

:meth:`RODELoss.update_roles` is the clustering: after ``role_update_steps`` env steps the
representations are clustered (:func:`~c3f.modules.rode.kmeans`) into the role action spaces and
latents, once, and copied into the target network (RODE updates its targets then too).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from c3f.modules.mixers import QMixer
from c3f.modules.rode import ActionModel, RODEAgents, kmeans, role_action_spaces
from c3f.objectives.common import (
    LOSS_FUNCTIONS,
    EpisodeLossKeys,
    EpisodeTDLoss,
    _tuple,
    masked_td_loss,
    td_summary,
)

__all__ = ["RODELoss", "RODENetwork"]


class RODENetwork(nn.Module):
    """RODE's modules in one parameter tree: the agents, the action and role mixers, the action
    model, and the clustering's bookkeeping (``("clustering", "frames_seen")``, ``("clustering",
    "clustered")``, 0/1).

    Args:
        agents: the :class:`~c3f.modules.rode.RODEAgents`.
        mixer, role_mixer: the two :class:`~c3f.modules.mixers.QMixer`.
        action_model: the :class:`~c3f.modules.rode.ActionModel`.
    """

    def __init__(
        self, agents: RODEAgents, mixer: QMixer, role_mixer: QMixer, action_model: ActionModel
    ) -> None:
        super().__init__()
        self.agents, self.mixer, self.role_mixer, self.action_model = agents, mixer, role_mixer, action_model
        self.clustering = _ClusteringState()


class _ClusteringState(nn.Module):
    """The env steps seen and whether the roles were clustered (0/1), as buffers: float, since
    target updates lerp every leaf of the parameters."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("frames_seen", torch.zeros((), dtype=torch.float64))
        self.register_buffer("clustered", torch.zeros(()))


class RODELoss(EpisodeTDLoss):
    """RODE's loss (see the module docstring) as a TorchRL ``LossModule`` on episodes ``[B, T]``.

    Args:
        value_network: a :class:`RODENetwork`.

    Keyword Args:
        role_interval: c, the steps between role choices.
        n_role_clusters: the k of k-means.
        role_space_rule: ``"smac"`` or ``"clusters"`` (:func:`~c3f.modules.rode.role_action_spaces`).
        role_update_steps: env steps before the clustering.
        gamma: the discount of the role term's c-step return (the action term's is the value
            estimator's).
        delay_value: keep target parameters.
        loss_function: ``"l2"``, ``"smooth_l1"`` or ``"l1"`` (both TD terms).

    Returns (forward):
        ``TensorDict(loss, td_error_abs, q_value, target_value, loss_role, loss_action_model)``;
        the TD statistics are the action term's.
    """

    @dataclass
    class _AcceptedKeys(EpisodeLossKeys):
        """Keys the loss reads (and those of :class:`~c3f.objectives.common.EpisodeLossKeys`).

        Attributes:
            state: the global state both mixers read.
            role: the role each agent acted under ``[B, T, N]``.
            role_selected: whether the roles were chosen at the step ``[B, T, 1]``.
            observation: the agents' observations (the action model predicts the next ones).
        """

        state: NestedKey = "state"
        role: NestedKey = ("agents", "role")
        role_selected: NestedKey = "role_selected"
        observation: NestedKey = ("agents", "observation")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    value_network: RODENetwork
    value_network_params: TensorDict
    target_value_network_params: TensorDict

    def __init__(
        self,
        value_network: RODENetwork,
        *,
        role_interval: int,
        n_role_clusters: int,
        role_space_rule: str,
        role_update_steps: int,
        gamma: float,
        delay_value: bool = True,
        loss_function: str = "l2",
    ) -> None:
        if not isinstance(value_network, RODENetwork):
            raise ValueError(f"value_network is a {type(value_network).__name__}; expected a RODENetwork")
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"loss_function={loss_function!r}; expected one of {LOSS_FUNCTIONS}")
        super().__init__()
        self.delay_value, self.loss_function = delay_value, loss_function
        self.role_interval, self.n_role_clusters = role_interval, n_role_clusters
        self.role_space_rule, self.role_update_steps = role_space_rule, role_update_steps
        self.gamma = float(gamma)
        agents = value_network.agents
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        self._network_in_keys = list(agents.in_keys)
        self.n_actions = agents.n_actions
        group = agents.group
        self.set_keys(
            action=(group, "action"),
            action_mask=(group, "action_mask"),
            role=(group, "role"),
            observation=(group, "observation"),
        )

    def _network(self):
        return self.value_network.agents

    def _set_in_keys(self) -> None:
        k = self.tensor_keys
        state = (k.state, ("next", *_tuple(k.state)))
        super()._set_in_keys(*state, k.role, k.role_selected, ("next", *_tuple(k.observation)))

    def parameter_groups(self) -> dict[str, list[tuple[str, ...]]]:
        """``encoder`` (both GRUs), ``utility`` (the role heads and the role selector), ``mixer``
        (both mixers) and ``roles`` (the action model and the clustering's buffers)."""
        groups: dict[str, list[tuple[str, ...]]] = {"encoder": [], "utility": [], "mixer": [], "roles": []}
        for key in self.value_network_params.keys(True, True):
            if key[0] == "agents" and key[1] in ("encoder", "role_encoder"):
                groups["encoder"].append(key)
            elif key[0] == "agents" and key[1] in ("role_query", "role_keys"):
                groups["utility"].append(key)
            elif key[0] in ("mixer", "role_mixer"):
                groups["mixer"].append(key)
            else:
                groups["roles"].append(key)
        return groups

    def _mix(
        self, params: TensorDictBase, mixer: str, values: torch.Tensor, state: torch.Tensor
    ) -> torch.Tensor:
        with params.to_module(self.value_network):
            return getattr(self.value_network, mixer)(values, state)

    @staticmethod
    def _of_role(values: torch.Tensor, role: torch.Tensor) -> torch.Tensor:
        """``values [*B, N, R, A]`` of each agent's ``role [*B, N]``: ``[*B, N, A]``."""
        return values.gather(-2, role[..., None, None].expand(*role.shape, 1, values.shape[-1])).squeeze(-2)

    def functional_loss(
        self,
        tensordict: TensorDictBase,
        params: TensorDictBase,
        target_params: TensorDictBase | None = None,
    ) -> TensorDict:
        keys = self.tensor_keys
        if tensordict.batch_dims != 2:
            raise ValueError(
                f"the input has batch size {tuple(tensordict.batch_size)}; expected episodes [B, T] "
                "(time last), e.g. from a replay buffer"
            )
        mask = tensordict.get(keys.mask, None)
        steps = tensordict.shape[-1]
        valid = (
            torch.ones(tensordict.shape, dtype=torch.bool) if mask is None else mask.reshape(tensordict.shape)
        )
        current, online_next = self._sequence_values(tensordict, params)
        bootstrap = self._bootstrap(tensordict, online_next, params, target_params)
        next_td = tensordict.get("next")
        state, next_state = tensordict.get(keys.state), next_td.get(keys.state)
        role = tensordict.get(keys.role)  # [B, T, N]
        # the role held at t + 1: the stored one where t + 1 is a step of the episode, else the same
        later = torch.cat([role[:, 1:], role[:, -1:]], 1)
        later_valid = torch.cat([valid[:, 1:], torch.zeros_like(valid[:, :1])], 1)
        next_role = torch.where(later_valid.unsqueeze(-1), later, role)

        # -- actions: QMIX on the acting role's values
        values = self._of_role(current.get(self.value_network.agents.role_action_values_key), role)
        chosen = values.gather(-1, tensordict.get(keys.action).unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        q_taken = self._mix(params, "mixer", chosen, state)
        values_key = self.value_network.agents.role_action_values_key
        with torch.no_grad():
            online = self._of_role(bootstrap.online.get(values_key), next_role)
            if bootstrap.available is not None:
                online = online.masked_fill(~bootstrap.available, float("-inf"))
            best = online.argmax(-1, keepdim=True)
            next_values = (
                self._of_role(bootstrap.target.get(values_key), next_role).gather(-1, best).squeeze(-1)
            )
            target = self.td_target(tensordict, self._mix(bootstrap.params, "mixer", next_values, next_state))
        action_loss = masked_td_loss(q_taken, target, mask, self.loss_function)

        # -- roles: the c-step return from every step a role was chosen
        role_key = self.value_network.agents.role_value_key
        role_values = current.get(role_key).gather(-1, role.unsqueeze(-1)).squeeze(-1)  # [B, T, N]
        role_taken = self._mix(params, "role_mixer", role_values, state)  # [B, T]
        with torch.no_grad():
            gamma = self.gamma
            reward = next_td.get(keys.reward).squeeze(-1) * valid  # [B, T]
            terminated = next_td.get(keys.terminated).squeeze(-1)
            c = self.role_interval
            reward_p = torch.cat([reward, reward.new_zeros(reward.shape[0], c)], 1)
            valid_p = torch.cat([valid, valid.new_zeros(valid.shape[0], c)], 1)
            window_return = torch.zeros_like(reward)
            n = torch.zeros(reward.shape, dtype=torch.long)
            for j in range(c):
                window_return += gamma**j * reward_p[:, j : j + steps] * valid_p[:, j : j + steps]
                n += valid_p[:, j : j + steps].long()
            last = (torch.arange(steps).expand_as(n) + n - 1).clamp(min=0)  # the window's last step
            online_roles = bootstrap.online.get(role_key)  # [B, T, N, R] at t + 1
            best_role = online_roles.argmax(-1, keepdim=True)
            boot = bootstrap.target.get(role_key).gather(-1, best_role).squeeze(-1)  # [B, T, N]
            boot = self._mix(bootstrap.params, "role_mixer", boot, next_state)  # [B, T]: after step t
            ended = terminated.gather(1, last)
            role_target = window_return + gamma ** n.to(reward.dtype) * (~ended) * boot.gather(1, last)
        chosen_now = tensordict.get(keys.role_selected).reshape(tensordict.shape) & valid
        role_loss = masked_td_loss(role_taken, role_target, chosen_now, self.loss_function)

        # -- the action representations, until the roles are clustered
        with params.to_module(self.value_network):
            pred_obs, pred_reward = self.value_network.action_model(
                tensordict.get(keys.observation), tensordict.get(keys.action)
            )
        next_obs = next_td.get(keys.observation)
        weights = valid.unsqueeze(-1).expand(pred_reward.shape).to(pred_reward.dtype)
        obs_error = (pred_obs - next_obs).pow(2).sum(-1).add(1e-12).sqrt()
        reward_error = (pred_reward - next_td.get(keys.reward)).pow(2)
        model_loss = ((obs_error + 10.0 * reward_error) * weights).sum() / weights.sum()
        model_loss = model_loss * (1.0 - params.get(("clustering", "clustered")))

        out = td_summary(q_taken, target, mask, action_loss + role_loss + model_loss)
        out.set("loss_role", role_loss.detach())
        out.set("loss_action_model", model_loss.detach())
        return out

    @torch.no_grad()
    def update_roles(self, frames: int) -> bool:
        """Counts ``frames`` new env steps; once ``role_update_steps`` have been seen, clusters the
        action representations into roles (once per run, and into the target parameters too).
        Returns whether it clustered now."""
        params = self.value_network_params.data
        state = params.get("clustering")
        state.get("frames_seen").add_(frames)
        if state.get("clustered") > 0.5 or state.get("frames_seen") < self.role_update_steps:
            return False
        with params.to_module(self.value_network):
            representations = self.value_network.action_model.representations()
        spaces = role_action_spaces(
            kmeans(representations, self.n_role_clusters), self.n_role_clusters, self.role_space_rule
        )
        agents = params.get("agents")
        slots = agents.get("role_spaces").shape[0]
        if spaces.shape[0] > slots:
            raise RuntimeError(
                f"{spaces.shape[0]} roles came out of the clustering; the network has {slots} role slots"
            )
        r = spaces.shape[0]
        spaces = spaces.to(representations.dtype)
        role_spaces = torch.ones_like(agents.get("role_spaces"))
        role_spaces[:r] = spaces
        latent = torch.ones_like(agents.get("role_latent"))
        latent[:r] = spaces @ representations / spaces.sum(-1, keepdim=True)
        active = torch.zeros_like(agents.get("role_active"))
        active[:r] = 1.0
        update = {
            "action_repr": representations,
            "role_latent": latent,
            "role_spaces": role_spaces,
            "role_active": active,
        }
        targets = [params] + ([self.target_value_network_params.data] if self.delay_value else [])
        for tree in targets:
            for name, value in update.items():
                tree.get("agents").get(name).copy_(value)
            tree.get(("clustering", "clustered")).fill_(1.0)
        return True
