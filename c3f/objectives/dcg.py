"""The DCG TD loss of eq. (3): as plain-tensor functions and as a TorchRL ``LossModule``.

The math lives in the plain-tensor functions (:func:`dcg_bootstrap_value`, :func:`dcg_td_loss`), so
pymarl-style codebases can call them with their own tensors; :class:`DCGLoss` gathers the tensors
from TensorDicts, runs the networks and calls the same functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from c3f._checks import is_real, values_checkable
from c3f.modules.graph import CoordinationGraph, edge_mask_from_adjacency
from c3f.modules.maxplus import joint_q, max_plus
from c3f.modules.network import DCGValueNetwork
from c3f.objectives.common import (
    LOSS_FUNCTIONS,
    EpisodeLossKeys,
    EpisodeTDLoss,
    NStepEstimator,
    _step_shaped,
    _tuple,
    _unmask_padding,
    masked_td_loss,
    n_step_target,
    padding_follows_episode_ends,
    td_summary,
)

__all__ = ["DCGLoss", "NStepEstimator", "dcg_bootstrap_value", "dcg_loss", "dcg_td_loss", "n_step_target"]

#: Eq. (3)'s reduction, the masked mean of the squared TD errors (the name DCG code calls).
dcg_td_loss = masked_td_loss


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
    if not (is_real(gamma) and 0.0 <= gamma <= 1.0):
        raise ValueError(f"gamma={gamma!r}; expected a discount in [0, 1]")
    q_taken = joint_q(utilities, payoffs, graph, actions, edge_mask)
    batch = q_taken.shape
    if state_value is not None:
        q_taken = q_taken + _step_shaped("state_value", state_value, batch)
    rewards = _step_shaped("rewards", rewards, batch)
    if not rewards.is_floating_point() or (values_checkable() and not bool(torch.isfinite(rewards).all())):
        raise ValueError(f"rewards has dtype {rewards.dtype} or non-finite values; expected finite floats")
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


class DCGLoss(EpisodeTDLoss):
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
    class _AcceptedKeys(EpisodeLossKeys):
        """Keys the loss reads; change them with :meth:`set_keys` (and those of
        :class:`~c3f.objectives.common.EpisodeLossKeys`).

        Attributes:
            utilities: per-agent utilities written by the value network.
            payoffs: pairwise payoffs written by the value network.
            state_value: DCG-S bias written by the value network (if it has a state value head).
            adjacency: per-step adjacency, read only with ``use_edge_mask=True``.
        """

        utilities: NestedKey = ("agents", "utilities")
        payoffs: NestedKey = "payoffs"
        state_value: NestedKey = "state_value"
        adjacency: NestedKey = ("agents", "adjacency")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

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
        if loss_function not in LOSS_FUNCTIONS:
            raise ValueError(f"loss_function={loss_function!r}; expected one of {LOSS_FUNCTIONS}")
        super().__init__()
        self.delay_value, self.loss_function, self.use_edge_mask = delay_value, loss_function, use_edge_mask
        self.graph, self.n_actions = value_network.graph, value_network.n_actions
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

    def _set_in_keys(self) -> None:
        adjacency = self.tensor_keys.adjacency
        super()._set_in_keys(*((adjacency, ("next", *_tuple(adjacency))) if self.use_edge_mask else ()))

    def parameter_groups(self) -> dict[str, list[tuple[str, ...]]]:
        """``encoder``, ``utility``, ``payoff`` (and ``state_value`` for DCG-S): the keys of
        ``value_network_params`` in each module (:meth:`DCGValueNetwork.parameter_groups`)."""
        return {
            group: [tuple(name.split(".")) for name in names]
            for group, names in self.value_network.parameter_groups().items()
        }

    def _edge_mask(self, td: TensorDictBase) -> torch.Tensor | None:
        return (
            edge_mask_from_adjacency(td.get(self.tensor_keys.adjacency), self.graph)
            if self.use_edge_mask
            else None
        )

    def functional_loss(
        self,
        tensordict: TensorDictBase,
        params: TensorDictBase,
        target_params: TensorDictBase | None = None,
    ) -> TensorDict:
        keys = self.tensor_keys
        mask = tensordict.get(keys.mask, None)
        current, online_next = self._sequence_values(tensordict, params)
        q_taken = joint_q(
            current.get(keys.utilities),
            current.get(keys.payoffs),
            self.graph,
            tensordict.get(keys.action),
            self._edge_mask(tensordict),
        )
        if self._state_value:
            q_taken = q_taken + current.get(keys.state_value).squeeze(-1)

        bootstrap = self._bootstrap(tensordict, online_next, params, target_params)
        with torch.no_grad():
            inputs = (
                bootstrap.online.get(keys.utilities),
                bootstrap.online.get(keys.payoffs),
                bootstrap.target.get(keys.utilities),
                bootstrap.target.get(keys.payoffs),
                bootstrap.available,
                self._edge_mask(tensordict.get("next")),
                bootstrap.target.get(keys.state_value) if self._state_value else None,
            )
            done = tensordict.get(("next", *_tuple(keys.done)))
            next_value = self._bootstrap_value(inputs, q_taken.shape, mask, done)
            target = self.td_target(tensordict, next_value)

        loss = masked_td_loss(q_taken, target, mask, self.loss_function)
        return td_summary(q_taken, target, mask, loss)

    def _bootstrap_value(
        self,
        inputs: tuple[torch.Tensor | None, ...],
        batch: torch.Size,
        mask: torch.Tensor | None,
        done: torch.Tensor,
    ) -> torch.Tensor:
        """:func:`dcg_bootstrap_value` ``[*B, T]`` from ``inputs`` (its tensor arguments in order,
        each ``[*B, T, ...]``), computed at the real steps of ``mask`` alone (0 at padded steps)
        where the padding only follows episode ends.

        A padded step's bootstrap value then reaches no real step's target (every estimator stops
        at ``done``), so its max-plus is wasted work: about half of the steps of a replay of battles
        (the episode limit against how long most battles last). Max-plus solves each state on its
        own, so the real steps' values are those of the whole batch. Where a real step before
        padding is not done (e.g. a slice of an episode), an n-step or TD(lambda) target reads on
        into the padding, and the whole batch is solved as before."""
        rows = None
        if mask is not None and values_checkable():  # under vmap no data-dependent selection
            real = _step_shaped("mask", mask, batch)
            if not bool(real.all()) and padding_follows_episode_ends(real, _step_shaped("done", done, batch)):
                rows = real.reshape(-1).nonzero().squeeze(-1)
        if rows is None:
            return dcg_bootstrap_value(*inputs[:4], self.graph, *inputs[4:], **self.max_plus_kwargs)
        dims = len(batch)
        at_rows = [None if x is None else x.reshape(batch.numel(), *x.shape[dims:])[rows] for x in inputs]
        value = inputs[0].new_zeros(batch.numel())
        if rows.numel():
            value[rows] = dcg_bootstrap_value(*at_rows[:4], self.graph, *at_rows[4:], **self.max_plus_kwargs)
        return value.reshape(batch)
