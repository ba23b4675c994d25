"""What the episode-based TD losses of c3f share: n-step targets, the value estimators, the
masked mean TD loss, and :class:`EpisodeTDLoss`, the ``LossModule`` base of
:class:`~c3f.objectives.DCGLoss` and :class:`~c3f.objectives.ValueDecompositionLoss`.

Every loss here takes whole (padded) episodes ``[B, T]``, unrolls the recurrent agents over them
in sequence mode, computes its own bootstrap value (max-plus, argmax) and hands it to the value
estimator (TD(0), n-step, TD(lambda)) as ``next_value``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, default_value_kwargs, distance_loss
from torchrl.objectives.value import TD0Estimator, TD1Estimator, TDLambdaEstimator

from c3f._checks import values_checkable

__all__ = ["EpisodeTDLoss", "NStepEstimator", "masked_td_loss", "n_step_target"]

LOSS_FUNCTIONS = ("l2", "smooth_l1", "l1")


def _step_shaped(name: str, value: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """Accepts ``[*B]`` or pymarl's ``[*B, 1]`` per-step tensors; returns ``[*B]``."""
    if value.shape == batch:
        return value
    if value.shape == (*batch, 1):
        return value.squeeze(-1)
    raise ValueError(f"{name} has shape {tuple(value.shape)}; expected {tuple(batch)} or {(*batch, 1)}")


def masked_td_loss(
    q_taken: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
    loss_function: str = "l2",
) -> torch.Tensor:
    """The masked mean TD loss ``sum(mask * d(Q, y)) / sum(mask)`` (pymarl's reduction).

    Args:
        q_taken: ``[*B]`` joint values of the taken actions.
        target: ``[*B]`` TD targets (treated as constants).
        mask: bool ``[*B]`` (or ``[*B, 1]``) of valid steps (False = padding), or None.
        loss_function: ``"l2"`` (squared error, eq. 3), ``"smooth_l1"`` or ``"l1"``.

    Examples:
        >>> masked_td_loss(torch.tensor([1.0, 5.0]), torch.tensor([3.0, 0.0]), torch.tensor([True, False]))
        tensor(4.)
    """
    if loss_function not in LOSS_FUNCTIONS:
        raise ValueError(f"loss_function={loss_function!r}; expected one of {LOSS_FUNCTIONS}")
    target = _step_shaped("target", target, q_taken.shape)
    distance = distance_loss(q_taken, target.detach(), loss_function)
    if mask is None:
        return distance.mean()
    mask = _step_shaped("mask", mask, q_taken.shape)
    if mask.dtype != torch.bool:
        raise ValueError(f"mask has dtype {mask.dtype}; expected torch.bool")
    return (distance * mask).sum() / mask.sum().clamp_min(1)


def n_step_target(
    reward: torch.Tensor,
    next_value: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    *,
    gamma: float,
    n_steps: int,
) -> torch.Tensor:
    """n-step TD targets along the last (time) dimension of ``[*B, T]`` sequences.

    ``y_t = sum_{k<m} gamma^k r_{t+k} + gamma^m (1 - terminated_{t+m-1}) V(s_{t+m})`` with
    ``m = min(n, steps up to and including the first done at or after t, steps left in the
    sequence)``: the sum stops at an episode end (a truncated end bootstraps from its next value,
    a terminated one does not) and at the sequence end, where the last ``next_value`` bootstraps.
    ``n_steps=1`` is TD(0).

    Args:
        reward, next_value: float ``[*B, T]``; ``next_value[..., t]`` is the bootstrap value of
            the state after step ``t``.
        done, terminated: bool ``[*B, T]`` (``done`` = terminated or truncated).

    Keyword Args:
        gamma: discount in [0, 1].
        n_steps: n >= 1.

    Examples:
        >>> r = torch.tensor([1.0, 2.0, 3.0])
        >>> v = torch.tensor([10.0, 20.0, 30.0])
        >>> d = torch.tensor([False, False, True])
        >>> n_step_target(r, v, d, d, gamma=0.5, n_steps=2)  # 1 + .5*2 + .25*20, 2 + .5*3, 3
        tensor([7.0000, 3.5000, 3.0000])
    """
    if not (isinstance(n_steps, int) and not isinstance(n_steps, bool) and n_steps >= 1):
        raise ValueError(f"n_steps={n_steps!r}; expected an int >= 1")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma!r}; expected a discount in [0, 1]")
    for name, value in (("next_value", next_value), ("done", done), ("terminated", terminated)):
        if value.shape != reward.shape:
            raise ValueError(
                f"{name} has shape {tuple(value.shape)}; expected {tuple(reward.shape)} (reward's)"
            )
    for name, value in (("done", done), ("terminated", terminated)):
        if value.dtype != torch.bool:
            raise ValueError(f"{name} has dtype {value.dtype}; expected torch.bool")
    T = reward.shape[-1]
    target = torch.zeros_like(reward)
    running = torch.ones_like(reward, dtype=torch.bool)  # the sum for start t still goes on
    discount = torch.ones_like(reward)
    # Walk k = 0..n-1 steps ahead of every start t at once; the shifted tensors are [*B, T - k].
    for k in range(min(n_steps, T)):
        idx = slice(k, T)
        live = running[..., : T - k]
        r, d, term, v = reward[..., idx], done[..., idx], terminated[..., idx], next_value[..., idx]
        target[..., : T - k] += torch.where(live, discount[..., : T - k] * r, 0.0)
        # Bootstrap where the sum stops after this step: an episode end, the n-th step or the
        # sequence's last step.
        stops = live & (d | (k == n_steps - 1))
        stops[..., -1] |= live[..., -1]  # the start whose window reaches the sequence end
        boot = gamma * discount[..., : T - k] * (~term).to(reward.dtype) * v
        target[..., : T - k] += torch.where(stops, boot, 0.0)
        running[..., : T - k] = live & ~stops
        discount[..., : T - k] *= gamma
    return target


class NStepEstimator:
    """The value estimator of ``DCGLoss.make_value_estimator("nstep", n_steps=n)``: the targets of
    :func:`n_step_target` from a ``[*B, T]`` TensorDict, in the shape of TorchRL's estimators
    (``set_keys``, ``value_estimate(tensordict, next_value=...)``)."""

    def __init__(self, *, gamma: float, n_steps: int) -> None:
        if not (isinstance(gamma, (int, float)) and 0.0 <= gamma <= 1.0):
            raise ValueError(f"gamma={gamma!r}; expected a discount in [0, 1]")
        if not (isinstance(n_steps, int) and not isinstance(n_steps, bool) and n_steps >= 1):
            raise ValueError(f"n_steps={n_steps!r}; expected an int >= 1")
        self.gamma, self.n_steps = float(gamma), n_steps
        self.keys = {"reward": "reward", "done": "done", "terminated": "terminated"}

    def set_keys(self, **keys: NestedKey) -> None:
        self.keys.update({k: v for k, v in keys.items() if k in self.keys})

    def value_estimate(self, tensordict: TensorDictBase, next_value: torch.Tensor) -> torch.Tensor:
        def step(name: str) -> torch.Tensor:
            return tensordict.get(("next", *_tuple(self.keys[name]))).squeeze(-1)

        target = n_step_target(
            step("reward"),
            next_value.squeeze(-1),
            step("done"),
            step("terminated"),
            gamma=self.gamma,
            n_steps=self.n_steps,
        )
        return target.unsqueeze(-1)


def _unmask_padding(action_mask: torch.Tensor | None, mask: torch.Tensor | None) -> torch.Tensor | None:
    # Padded steps carry all-False action masks; max-plus and argmax need an available action everywhere,
    # and their values are masked out of the loss anyway.
    if action_mask is None or mask is None:
        return action_mask
    return action_mask | ~mask[..., None, None]


def padding_follows_episode_ends(real: torch.Tensor, done: torch.Tensor) -> bool:
    """Whether every real step of ``real`` (bool ``[*B, T]``, time last) that padding follows is
    ``done`` (bool ``[*B, T]``): then no value estimator reads from a real step into the padding
    (each stops at ``done``), as in whole padded episodes; a slice of an episode is not.

    Examples:
        >>> real = torch.tensor([[True, True, False]])
        >>> padding_follows_episode_ends(real, torch.tensor([[False, True, False]]))
        True
        >>> padding_follows_episode_ends(real, torch.tensor([[False, False, False]]))
        False
    """
    ends = real[..., :-1] & ~real[..., 1:]  # a real step followed by padding
    return not bool((ends & ~done[..., :-1]).any())


class Bootstrap(NamedTuple):
    """The parts of a TD target at ``t + 1`` (:meth:`EpisodeTDLoss._bootstrap`)."""

    params: TensorDictBase  # the bootstrap network's parameters: the target ones, or the online ones
    online: TensorDictBase  # the online network's outputs at t + 1 (double Q: they pick the action)
    target: TensorDictBase  # the bootstrap network's outputs at t + 1 (they value it)
    available: torch.Tensor | None  # the actions available at t + 1, padding steps unmasked


@dataclass
class EpisodeLossKeys:
    """The keys every episode TD loss reads (its ``_AcceptedKeys`` add their network's outputs).

    Attributes:
        action: the taken joint action.
        action_mask: available actions (at the next step, for the greedy bootstrap action).
        reward, done, terminated: under ``"next"``, as TorchRL envs write them.
        value: where the value of the taken action is written for the estimator.
        value_target: where the estimator writes the TD target.
        advantage: the estimator's advantage key (unused by the TD targets).
        mask: valid steps of padded sequences (absent: all steps count).
    """

    action: NestedKey = ("agents", "action")
    action_mask: NestedKey = ("agents", "action_mask")
    reward: NestedKey = "reward"
    done: NestedKey = "done"
    terminated: NestedKey = "terminated"
    value: NestedKey = "chosen_action_value"
    value_target: NestedKey = "value_target"
    advantage: NestedKey = "advantage"
    mask: NestedKey = ("collector", "mask")


class EpisodeTDLoss(LossModule):
    """Base of c3f's episode TD losses: the value estimators and their keys, ``in_keys``, the TD
    target from a bootstrap value, and the parameter groups for the meta-update.

    Subclasses convert their network as ``value_network`` (with ``_network_in_keys``, what it
    reads), define ``_AcceptedKeys`` (an :class:`EpisodeLossKeys`), ``functional_loss(tensordict,
    params, target_params=None)`` and :meth:`parameter_groups`, and may extend :meth:`_set_in_keys`.
    """

    out_keys = ["loss", "td_error_abs", "q_value", "target_value"]

    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self.tensor_keys.value,
                value_target=self.tensor_keys.value_target,
                advantage=self.tensor_keys.advantage,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._set_in_keys()

    def _set_in_keys(self, *extra: NestedKey) -> None:
        """``in_keys``: what the network reads now and at the next step, the action, the available
        actions now and next, ``("next", reward / done / terminated)`` and ``extra``."""
        k = self.tensor_keys
        keys = {*self._network_in_keys, k.action, k.action_mask, *extra}
        keys |= {("next", *_tuple(key)) for key in self._network_in_keys if _tuple(key) != ("is_init",)}
        keys |= {("next", *_tuple(key)) for key in (k.reward, k.done, k.terminated, k.action_mask)}
        self._in_keys = sorted(keys, key=str)

    @property
    def in_keys(self):
        if getattr(self, "_in_keys", None) is None:
            self._set_in_keys()
        return self._in_keys

    def make_value_estimator(self, value_type: ValueEstimators | str | None = None, **hyperparams) -> None:
        """Sets the value estimator: TD(0) (default), TD(1), TD(lambda) (``lmbda=...``) or
        ``"nstep"`` (``n_steps=n``, :func:`n_step_target`); e.g. ``gamma=0.99``."""
        if value_type is None:
            value_type = self.default_value_estimator
        if value_type == "nstep":
            self.value_type = value_type
            self._value_estimator = NStepEstimator(**{"gamma": 0.99, **hyperparams})
            self._forward_value_estimator_keys()
            return
        classes = {
            ValueEstimators.TD0: TD0Estimator,
            ValueEstimators.TD1: TD1Estimator,
            ValueEstimators.TDLambda: TDLambdaEstimator,
        }
        if value_type not in classes:
            raise ValueError(f"value_type={value_type!r}; expected one of {[*classes, 'nstep']}")
        self.value_type = value_type
        hp = {**default_value_kwargs(value_type), **hyperparams}
        # The bootstrap value is the loss's (passed as next_value), not a value network's.
        self._value_estimator = classes[value_type](**hp, value_network=None)
        self._forward_value_estimator_keys()

    def td_target(self, tensordict: TensorDictBase, next_value: torch.Tensor) -> torch.Tensor:
        """The value estimator's target ``[*B, T]`` from ``tensordict``'s ``("next", reward / done /
        terminated)`` (batch ``[*B, T]``, entries ``[*B, T, 1]``) and ``next_value [*B, T]``."""
        keys = self.tensor_keys
        estimator_input = tensordict.select(
            *[("next", *_tuple(k)) for k in (keys.reward, keys.done, keys.terminated)]
        )
        estimator_input.set(keys.value, torch.zeros_like(next_value).unsqueeze(-1))
        return self.value_estimator.value_estimate(
            estimator_input, next_value=next_value.unsqueeze(-1)
        ).squeeze(-1)

    def _network(self):
        """The recurrent network run over the sequence (default: ``value_network``)."""
        return self.value_network

    def _sequence_values(
        self, td: TensorDictBase, params: TensorDictBase, check: bool = True
    ) -> tuple[TensorDictBase, TensorDictBase]:
        """:meth:`_values` on sequences ``[B, T]`` (time last) in the encoder's sequence mode. (LossModule's
        metaclass also sets that mode for methods named "*loss", but a loss must not depend on a
        method's name.) ``check``: :meth:`_check_batch` first (once per loss call: the target
        network's pass over the same batch skips it)."""
        if td.batch_dims < 2:
            raise ValueError(
                f"the input has batch size {tuple(td.batch_size)}; expected sequences [B, T] "
                "(time last), e.g. whole episodes from a replay buffer"
            )
        if check and values_checkable():  # under vmap the caller checks the stacked batch
            self._check_batch(td)
        with set_recurrent_mode(True):
            return self._values(td, params)

    def _check_batch(self, td: TensorDictBase) -> None:
        """Refuses a batch the loss would turn into a wrong number or a NaN without noticing: a
        missing entry, actions that are no indices in ``[0, A)``, non-finite rewards, non-bool end
        flags. One pass over the actions and rewards, small beside the network's."""
        k = self.tensor_keys
        flags = [("next", *_tuple(key)) for key in (k.done, k.terminated)]
        reward = ("next", *_tuple(k.reward))
        needed = [k.action, reward, *flags]  # the network's inputs are its own to check
        missing = [key for key in needed if td.get(key, None) is None]
        if missing:
            raise ValueError(f"the input lacks the entries {missing}; expected {needed} (see set_keys)")
        action = td.get(k.action)
        if action.dtype.is_floating_point or action.dtype.is_complex or action.dtype == torch.bool:
            raise ValueError(f"{k.action} has dtype {action.dtype}; expected integer action indices")
        n_actions = self.n_actions
        bad = (action < 0) | (action >= n_actions)
        mask = td.get(k.mask, None)
        if mask is not None:  # padded steps carry no action that counts
            bad &= _step_shaped("mask", mask, action.shape[: td.batch_dims]).reshape(
                *action.shape[: td.batch_dims], *([1] * (action.ndim - td.batch_dims))
            )
        if bool(bad.any()):
            at = bad.nonzero()[0].tolist()
            raise ValueError(
                f"{k.action} has the value {action[tuple(at)].item()} at index {at}; expected action "
                f"indices in [0, {n_actions})"
            )
        rewards = td.get(reward)
        if not rewards.is_floating_point() or not bool(torch.isfinite(rewards).all()):
            raise ValueError(
                f"{reward} has dtype {rewards.dtype} or non-finite values; expected finite floats"
            )
        for key in flags:
            if td.get(key).dtype != torch.bool:
                raise ValueError(f"{key} has dtype {td.get(key).dtype}; expected torch.bool")

    def _bootstrap(
        self,
        td: TensorDictBase,
        online_next: TensorDictBase,
        params: TensorDictBase,
        target_params: TensorDictBase | None,
    ) -> Bootstrap:
        """What the TD target at ``t + 1`` is built from (no gradient): the bootstrap parameters (the
        target ones, or ``params`` when there are none), the online and the bootstrap network's
        outputs, and the actions available (padding steps unmasked)."""
        with torch.no_grad():
            if target_params is None:
                bootstrap_params, target_next = params, online_next
            else:
                bootstrap_params, target_next = (
                    target_params,
                    self._sequence_values(td, target_params, check=False)[1],
                )
        available = _unmask_padding(
            td.get("next").get(self.tensor_keys.action_mask, None), td.get(self.tensor_keys.mask, None)
        )
        return Bootstrap(bootstrap_params, online_next, target_next, available)

    def _values(self, td: TensorDictBase, params: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """Runs the network with ``params`` over the sequence and one step further: the network's
        outputs at ``t`` and (without gradient) at ``t + 1``.

        Where the sequence is one stream (:meth:`_extended_sequence`: a collected episode always
        is), one pass over the ``T + 1`` inputs ``x_0, x'_0, ..., x'_{T-1}`` (``x'_t`` the next-step
        input at ``t``) gives both: half the forward arithmetic of a pass over ``t`` plus a pass
        over ``"next"``, and the target network (which needs ``t + 1`` only) makes one pass.
        Otherwise (resets inside the sequence, or under vmap) the two passes."""
        network_input = td.select(*self._network_in_keys, strict=False)
        next_input = td.get("next").select(*self._network_in_keys, strict=False)
        extended = self._extended_sequence(td, network_input, next_input)
        with params.to_module(self.value_network):
            network = self._network()
            if extended is not None:
                out = network(extended)
                t_dim, steps = td.batch_dims - 1, td.shape[-1]
                at = (slice(None),) * t_dim
                return out[(*at, slice(0, steps))], out[(*at, slice(1, steps + 1))].detach()
            network_input.set("next", next_input)
            current = network(network_input)
            # ("next", hidden) now holds the fresh h_t, from which the next observation continues
            # (also across an episode end inside the sequence: h_t is the finished episode's).
            with torch.no_grad(), set_recurrent_mode(False):
                nxt = network(current.get("next").exclude("is_init"))
        return current, nxt

    def _extended_sequence(
        self, td: TensorDictBase, network_input: TensorDictBase, next_input: TensorDictBase
    ) -> TensorDictBase | None:
        """``[x_0, x'_0, ..., x'_{T-1}]`` (``[*B, T + 1]``), if it is the sequence the network sees:
        no reset after ``t = 0`` and ``x_{t+1} == x'_t`` at every real step ``t + 1`` (the mask's);
        else None. Under vmap (no data-dependent check possible) None."""
        if not values_checkable():
            return None
        t_dim, steps = td.batch_dims - 1, td.shape[-1]
        at = (slice(None),) * t_dim
        is_init = network_input.get("is_init", None)
        if is_init is not None and bool(is_init[(*at, slice(1, None))].any()):
            return None
        mask = td.get(self.tensor_keys.mask, None)
        real_next = None if mask is None else mask.reshape(td.shape)[(*at, slice(1, None))]
        rest = network_input.copy()
        for key in network_input.keys(True, True):
            x = network_input.get(key)
            if _tuple(key) == ("is_init",):
                rest.set(key, torch.zeros_like(x))
                continue
            nx = next_input.get(key, None)
            if nx is None:  # e.g. a recurrent state: read at t = 0 only
                continue
            if steps > 1:
                differs = x[(*at, slice(1, None))] != nx[(*at, slice(0, steps - 1))]
                differs = differs.flatten(t_dim + 1).any(-1) if differs.ndim > t_dim + 1 else differs
                if real_next is not None:
                    differs &= real_next
                if bool(differs.any()):
                    return None
            rest.set(key, nx)
        first = network_input[(*at, slice(0, 1))]
        return torch.cat([first, rest], dim=t_dim)

    def functional_loss(
        self,
        tensordict: TensorDictBase,
        params: TensorDictBase,
        target_params: TensorDictBase | None = None,
    ) -> TensorDict:
        """The loss with explicit network parameters, differentiable with respect to ``params``.

        ``params`` (and ``target_params``) are TensorDicts shaped like ``value_network_params``, e.g.
        MAML's adapted parameters ``theta' = theta - alpha * grad``, whose graph back to ``theta``
        the loss keeps. With ``target_params=None`` the bootstrap uses ``params`` (without gradient).
        :meth:`forward` is ``functional_loss(td, value_network_params, target_value_network_params)``.
        """
        raise NotImplementedError

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        # `.data` is a plain TensorDict: `to_module` on the TensorDictParams itself would turn the
        # target buffers into Parameters.
        target = self.target_value_network_params.data if self.delay_value else None
        return self.functional_loss(tensordict, self.value_network_params, target)

    def parameter_groups(self) -> dict[str, list[tuple[str, ...]]]:
        """The keys of ``value_network_params`` in each module group (e.g. ``"encoder"``,
        ``"utility"``, ``"payoff"``, ``"mixer"``), for per-module meta-update rates."""
        raise NotImplementedError


def td_summary(
    q_taken: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None, loss: torch.Tensor
) -> TensorDict:
    """The loss's output: ``loss`` and, over valid steps, ``td_error_abs``, ``q_value``, ``target_value``."""
    with torch.no_grad():
        # Means over valid steps as weighted sums, not boolean indexing: the same under vmap.
        valid = torch.ones_like(q_taken) if mask is None else mask.expand_as(q_taken).to(q_taken.dtype)
        count = valid.sum()
        return TensorDict(
            loss=loss,
            td_error_abs=((q_taken - target).abs() * valid).sum() / count,
            q_value=(q_taken * valid).sum() / count,
            target_value=(target * valid).sum() / count,
        )


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
