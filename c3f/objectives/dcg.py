"""The DCG TD loss of eq. (3): as plain-tensor functions and as a TorchRL ``LossModule``.

The math lives in the plain-tensor functions (:func:`dcg_bootstrap_value`, :func:`dcg_td_loss`), so
pymarl-style codebases can call them with their own tensors; :class:`DCGLoss` gathers the tensors
from TensorDicts, runs the networks and calls the same functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, default_value_kwargs, distance_loss
from torchrl.objectives.value import TD0Estimator, TD1Estimator, TDLambdaEstimator

from c3f.modules.graph import CoordinationGraph, edge_mask_from_adjacency
from c3f.modules.maxplus import joint_q, max_plus
from c3f.modules.network import DCGValueNetwork

__all__ = ["DCGLoss", "dcg_bootstrap_value", "dcg_loss", "dcg_td_loss", "n_step_target"]

_LOSS_FUNCTIONS = ("l2", "smooth_l1", "l1")


def _step_shaped(name: str, value: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """Accepts ``[*B]`` or pymarl's ``[*B, 1]`` per-step tensors; returns ``[*B]``."""
    if value.shape == batch:
        return value
    if value.shape == (*batch, 1):
        return value.squeeze(-1)
    raise ValueError(f"{name} has shape {tuple(value.shape)}; expected {tuple(batch)} or {(*batch, 1)}")


@torch.no_grad()
def dcg_bootstrap_value(
    next_utilities: torch.Tensor,
    next_payoffs: torch.Tensor,
    next_target_utilities: torch.Tensor,
    next_target_payoffs: torch.Tensor,
    graph: CoordinationGraph,
    next_action_mask: torch.Tensor | None = None,
    next_edge_mask: torch.Tensor | None = None,
    next_target_state_value: torch.Tensor | None = None,
    **max_plus_kwargs,
) -> torch.Tensor:
    """Double-Q bootstrap ``Q_target(tau', a*)`` with ``a* = max_plus(Q_online(tau', .))``.

    The online network chooses the greedy joint action of the next step by max-plus; the target
    network evaluates it (eq. 3's ``max_a Q``, as DCG's reference always does). No gradient flows.

    Args:
        next_utilities, next_payoffs: online ``[*B, n, A]``, ``[*B, E, A, A]`` at the next step.
        next_target_utilities, next_target_payoffs: the target network's, same shapes.
        graph: the coordination graph.
        next_action_mask: bool ``[*B, n, A]`` available actions at the next step.
        next_edge_mask: bool ``[*B, E]`` active edges at the next step.
        next_target_state_value: optional DCG-S bias ``[*B]`` or ``[*B, 1]`` of the target network.
        **max_plus_kwargs: ``iterations``, ``anytime``, ... of :func:`~c3f.modules.max_plus`.

    Returns:
        ``[*B]`` bootstrap values.

    Examples:
        >>> g = CoordinationGraph.full(2)
        >>> u, p = torch.zeros(2, 2), torch.tensor([[[1.0, 0.0], [0.0, 2.0]]])
        >>> dcg_bootstrap_value(u, p, u, 10 * p, g)  # online picks (1, 1); target values it 20
        tensor(20.)
    """
    a_star = max_plus(
        next_utilities, next_payoffs, graph, next_action_mask, next_edge_mask, **max_plus_kwargs
    )
    value = joint_q(next_target_utilities, next_target_payoffs, graph, a_star, next_edge_mask)
    if next_target_state_value is not None:
        value = value + _step_shaped("next_target_state_value", next_target_state_value, value.shape)
    return value


def dcg_td_loss(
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
        >>> dcg_td_loss(torch.tensor([1.0, 5.0]), torch.tensor([3.0, 0.0]), torch.tensor([True, False]))
        tensor(4.)
    """
    if loss_function not in _LOSS_FUNCTIONS:
        raise ValueError(f"loss_function={loss_function!r}; expected one of {_LOSS_FUNCTIONS}")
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
    # Padded steps carry all-False action masks; max-plus needs an available action everywhere,
    # and their values are masked out of the loss anyway.
    if action_mask is None or mask is None:
        return action_mask
    return action_mask | ~mask[..., None, None]


def dcg_loss(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    next_utilities: torch.Tensor,
    next_payoffs: torch.Tensor,
    next_target_utilities: torch.Tensor,
    next_target_payoffs: torch.Tensor,
    graph: CoordinationGraph,
    *,
    gamma: float = 0.99,
    mask: torch.Tensor | None = None,
    next_action_mask: torch.Tensor | None = None,
    edge_mask: torch.Tensor | None = None,
    next_edge_mask: torch.Tensor | None = None,
    state_value: torch.Tensor | None = None,
    next_target_state_value: torch.Tensor | None = None,
    loss_function: str = "l2",
    **max_plus_kwargs,
) -> torch.Tensor:
    """The DCG TD loss of eq. (3) from plain tensors (for pymarl-style training code).

    ``y_t = r_t + gamma * (1 - terminated_t) * Q_target(tau_{t+1}, a*)`` with the double-Q
    ``a*`` of :func:`dcg_bootstrap_value`; loss = masked mean of ``(y_t - Q(tau_t, a_t))^2``. A time
    limit is not terminal: pass ``terminated`` (not ``done``), so truncated steps bootstrap.

    Args:
        utilities, payoffs: online ``[*B, n, A]``, ``[*B, E, A, A]`` at the taken steps (with grad).
        actions: int64 ``[*B, n]`` taken joint actions.
        rewards: team rewards ``[*B]`` or ``[*B, 1]``.
        terminated: bool ``[*B]`` or ``[*B, 1]``.
        next_utilities, next_payoffs, next_target_utilities, next_target_payoffs: at the next
            steps, from the online and the target network.
        graph: the coordination graph.

    Keyword Args:
        gamma: discount in [0, 1].
        mask: bool ``[*B]`` (or ``[*B, 1]``) valid steps; padded steps neither count nor need
            available actions.
        next_action_mask: bool ``[*B, n, A]``.
        edge_mask, next_edge_mask: bool ``[*B, E]`` active edges.
        state_value, next_target_state_value: optional DCG-S biases ``[*B]`` or ``[*B, 1]``.
        loss_function: ``"l2"``, ``"smooth_l1"`` or ``"l1"``.
        **max_plus_kwargs: passed to :func:`~c3f.modules.max_plus`.

    Returns:
        The scalar loss.

    Examples:
        >>> g = CoordinationGraph.full(2)
        >>> u = torch.zeros(4, 2, 3, requires_grad=True)
        >>> p = torch.zeros(4, 1, 3, 3, requires_grad=True)
        >>> a = torch.zeros(4, 2, dtype=torch.long)
        >>> z, zp = torch.zeros(4, 2, 3), torch.zeros(4, 1, 3, 3)
        >>> loss = dcg_loss(u, p, a, torch.ones(4), torch.ones(4, dtype=torch.bool), z, zp, z, zp, g)
        >>> loss.backward()
        >>> loss.detach()
        tensor(1.)
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma!r}; expected a discount in [0, 1]")
    q_taken = joint_q(utilities, payoffs, graph, actions, edge_mask)
    batch = q_taken.shape
    if state_value is not None:
        q_taken = q_taken + _step_shaped("state_value", state_value, batch)
    rewards = _step_shaped("rewards", rewards, batch)
    terminated = _step_shaped("terminated", terminated, batch)
    if terminated.dtype != torch.bool:
        raise ValueError(f"terminated has dtype {terminated.dtype}; expected torch.bool")
    step_mask = None if mask is None else _step_shaped("mask", mask, batch)
    next_value = dcg_bootstrap_value(
        next_utilities,
        next_payoffs,
        next_target_utilities,
        next_target_payoffs,
        graph,
        _unmask_padding(next_action_mask, step_mask),
        next_edge_mask,
        next_target_state_value,
        **max_plus_kwargs,
    )
    target = rewards + gamma * (~terminated).to(next_value.dtype) * next_value
    return dcg_td_loss(q_taken, target, step_mask, loss_function)


class DCGLoss(LossModule):
    """The Deep Coordination Graph TD loss (eq. 3) as a TorchRL ``LossModule``.

    Expects sequences ``[B, T]`` (time last; e.g. whole episodes, padded, with a
    ``("collector", "mask")``), as the recurrent encoder runs in sequence mode inside the loss:

    1. the online network unrolls over the sequence and gives ``Q(tau_t, a_t)`` (eq. 2, plus V(s)
       for DCG-S);
    2. one more GRU step on ``("next", observation)`` from the fresh ``h_t`` gives the next step's
       utilities and payoffs, online (choose ``a*`` by max-plus) and target (evaluate it) --
       :func:`dcg_bootstrap_value`;
    3. the value estimator (TD(0) by default) turns ``("next", "reward")``, ``("next", "terminated")``
       and the bootstrap value into the target; truncated steps bootstrap;
    4. :func:`dcg_td_loss` averages the squared TD error over valid steps.

    Args:
        value_network: the :class:`~c3f.modules.DCGValueNetwork` (its graph is the loss's).

    Keyword Args:
        delay_value: keep target parameters (update them with ``SoftUpdate``/``HardUpdate``).
        loss_function: ``"l2"``, ``"smooth_l1"`` or ``"l1"``.
        use_edge_mask: read the per-step adjacency (``tensor_keys.adjacency``) for a dynamic graph.
        iterations, anytime, compile: max-plus settings for the bootstrap action
            (see :func:`~c3f.modules.max_plus`).

    Returns (forward):
        ``TensorDict(loss, td_error_abs, q_value, target_value)`` with batch size ``[]``.

    Examples:
        >>> from torchrl.objectives import SoftUpdate
        >>> from c3f.modules import CoordinationGraph, DCGValueNetwork
        >>> from tensordict import TensorDict
        >>> net = DCGValueNetwork(3, 4, CoordinationGraph.full(2), hidden_size=8)
        >>> loss = DCGLoss(net)
        >>> updater = SoftUpdate(loss, tau=0.01)
        >>> B, T = 5, 7
        >>> agents = lambda: TensorDict({"observation": torch.randn(B, T, 2, 3),
        ...                              "action_mask": torch.ones(B, T, 2, 4, dtype=torch.bool)}, [B, T, 2])
        >>> td = TensorDict({"agents": agents(), "is_init": torch.zeros(B, T, 1, dtype=torch.bool),
        ...                  "next": TensorDict({"agents": agents(), "reward": torch.randn(B, T, 1),
        ...                                      "done": torch.zeros(B, T, 1, dtype=torch.bool),
        ...                                      "terminated": torch.zeros(B, T, 1, dtype=torch.bool)}, [B, T])},
        ...                 [B, T])
        >>> td["agents", "action"] = torch.randint(4, (B, T, 2))
        >>> out = loss(td)
        >>> out["loss"].backward()
        >>> sorted(out.keys())
        ['loss', 'q_value', 'target_value', 'td_error_abs']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads; change them with :meth:`set_keys`.

        Attributes:
            utilities: per-agent utilities written by the value network.
            payoffs: pairwise payoffs written by the value network.
            state_value: DCG-S bias written by the value network (if it has a state value head).
            action: the taken joint action.
            action_mask: available actions (at the next step, for max-plus).
            adjacency: per-step adjacency, read only with ``use_edge_mask=True``.
            reward, done, terminated: under ``"next"``, as TorchRL envs write them.
            value: where the joint value of the taken action is written for the estimator.
            value_target: where the estimator writes the TD target.
            mask: valid steps of padded sequences (absent: all steps count).
        """

        utilities: NestedKey = ("agents", "utilities")
        payoffs: NestedKey = "payoffs"
        state_value: NestedKey = "state_value"
        action: NestedKey = ("agents", "action")
        action_mask: NestedKey = ("agents", "action_mask")
        adjacency: NestedKey = ("agents", "adjacency")
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        value: NestedKey = "chosen_action_value"
        value_target: NestedKey = "value_target"
        advantage: NestedKey = "advantage"
        mask: NestedKey = ("collector", "mask")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)
    out_keys = ["loss", "td_error_abs", "q_value", "target_value"]

    value_network: DCGValueNetwork
    value_network_params: TensorDict
    target_value_network_params: TensorDict

    def __init__(
        self,
        value_network: DCGValueNetwork,
        *,
        delay_value: bool = True,
        loss_function: str = "l2",
        use_edge_mask: bool = False,
        iterations: int = 8,
        anytime: bool = True,
        compile: bool = False,
    ) -> None:
        if not isinstance(value_network, DCGValueNetwork):
            raise ValueError(f"value_network is a {type(value_network).__name__}; expected a DCGValueNetwork")
        if loss_function not in _LOSS_FUNCTIONS:
            raise ValueError(f"loss_function={loss_function!r}; expected one of {_LOSS_FUNCTIONS}")
        super().__init__()
        self.delay_value, self.loss_function, self.use_edge_mask = delay_value, loss_function, use_edge_mask
        self.graph = value_network.graph
        self.max_plus_kwargs = {"iterations": iterations, "anytime": anytime, "compile": compile}
        self.convert_to_functional(value_network, "value_network", create_target_params=delay_value)
        self._state_value = value_network.state_value_head is not None
        self._network_in_keys = list(value_network.in_keys)
        self.set_keys(
            utilities=value_network.utilities_key,
            payoffs=value_network.payoffs_key,
            state_value=value_network.state_value_key,
            action=(value_network.group, "action"),
            action_mask=(value_network.group, "action_mask"),
            adjacency=(value_network.group, "adjacency"),
        )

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

    def _set_in_keys(self) -> None:
        keys = {*self._network_in_keys, self.tensor_keys.action, self.tensor_keys.action_mask}
        keys |= {("next", *_tuple(k)) for k in self._network_in_keys if _tuple(k) != ("is_init",)}
        keys |= {("next", *_tuple(k)) for k in (self.tensor_keys.reward, self.tensor_keys.done)}
        keys |= {
            ("next", *_tuple(self.tensor_keys.terminated)),
            ("next", *_tuple(self.tensor_keys.action_mask)),
        }
        if self.use_edge_mask:
            keys |= {self.tensor_keys.adjacency, ("next", *_tuple(self.tensor_keys.adjacency))}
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
        # The bootstrap value comes from max-plus (passed as next_value), not from a value network.
        self._value_estimator = classes[value_type](**hp, value_network=None)
        self._forward_value_estimator_keys()

    def _edge_mask(self, td: TensorDictBase) -> torch.Tensor | None:
        return (
            edge_mask_from_adjacency(td.get(self.tensor_keys.adjacency), self.graph)
            if self.use_edge_mask
            else None
        )

    def _values(self, td: TensorDictBase, params: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """Runs the network with ``params`` over the sequence, then (without gradient) one GRU step
        further on ``"next"``: the values at ``t`` and at ``t + 1``."""
        network_input = td.select(*self._network_in_keys, strict=False)
        network_input.set("next", td.get("next").select(*self._network_in_keys, strict=False))
        with params.to_module(self.value_network):
            current = self.value_network(network_input)
            # ("next", hidden) now holds the fresh h_t, from which the next observation continues
            # (also across an episode end inside the sequence: h_t is the finished episode's).
            with torch.no_grad(), set_recurrent_mode(False):
                nxt = self.value_network(current.get("next").exclude("is_init"))
        return current, nxt

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        # `.data` is a plain TensorDict: `to_module` on the TensorDictParams itself would turn the
        # target buffers into Parameters.
        target = self.target_value_network_params.data if self.delay_value else None
        return self.functional_loss(tensordict, self.value_network_params, target)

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
        if tensordict.batch_dims < 2:
            raise ValueError(
                f"the input has batch size {tuple(tensordict.batch_size)}; expected sequences [B, T] "
                "(time last), e.g. whole episodes from a replay buffer"
            )
        keys = self.tensor_keys
        mask = tensordict.get(keys.mask, None)
        # Sequence mode for the encoder. (LossModule's metaclass also sets it for methods named
        # "*loss", but the loss must not depend on a method's name.)
        with set_recurrent_mode(True):
            current, online_next = self._values(tensordict, params)
        q_taken = joint_q(
            current.get(keys.utilities),
            current.get(keys.payoffs),
            self.graph,
            tensordict.get(keys.action),
            self._edge_mask(tensordict),
        )
        if self._state_value:
            q_taken = q_taken + current.get(keys.state_value).squeeze(-1)

        with torch.no_grad():
            target_next = online_next
            if target_params is not None:
                with set_recurrent_mode(True):
                    _, target_next = self._values(tensordict, target_params)
            next_td = tensordict.get("next")
            next_value = dcg_bootstrap_value(
                online_next.get(keys.utilities),
                online_next.get(keys.payoffs),
                target_next.get(keys.utilities),
                target_next.get(keys.payoffs),
                self.graph,
                _unmask_padding(next_td.get(keys.action_mask, None), mask),
                self._edge_mask(next_td),
                target_next.get(keys.state_value) if self._state_value else None,
                **self.max_plus_kwargs,
            )
            estimator_input = tensordict.select(
                *[("next", *_tuple(k)) for k in (keys.reward, keys.done, keys.terminated)]
            )
            estimator_input.set(keys.value, q_taken.detach().unsqueeze(-1))
            target = self.value_estimator.value_estimate(estimator_input, next_value=next_value.unsqueeze(-1))
            target = target.squeeze(-1)

        loss = dcg_td_loss(q_taken, target, mask, self.loss_function)
        with torch.no_grad():
            valid = torch.ones_like(q_taken, dtype=torch.bool) if mask is None else mask
            td_error = (q_taken - target).abs()[valid]
            q_valid = q_taken[valid]
        return TensorDict(
            loss=loss,
            td_error_abs=td_error.mean(),
            q_value=q_valid.mean(),
            target_value=target[valid].mean(),
        )


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
