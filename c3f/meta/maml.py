"""The C3F meta-update (paper Section III-C, eqs. 4-5) on TensorDict parameters.

Pure functions over the parameters of any c3f loss (``loss.value_network_params`` of
:class:`~c3f.objectives.DCGLoss`, :class:`~c3f.objectives.ValueDecompositionLoss`, ...); no env,
collector or optimizer. The orchestration (meta-training runs, replay buffers, checkpoints) decides
which batches and parameters to pass and when to commit the returned parameters, e.g. with
``components.load_params(new_params)``.

* :func:`maml_meta_gradient`: eq. (4) ``theta'_i = theta_m - alpha * grad L_support_i(theta_m)`` and
  the gradient of eq. (5)'s outer loss ``sum_i L_query_i(theta'_i)``, second order (through the inner
  step) or first order.
* :func:`meta_update`: eq. (5)'s step with one rate per module group, ``theta_m <- theta_m - beta_g * g``
  (for DCG ``beta_u`` for the utility module, ``beta_p`` for the payoff module, see :class:`MetaRates`).
* :func:`reptile_update`: ``theta_m <- theta_m + beta_g * mean_i(theta_i - theta_m)`` per module.
* :class:`MetaMode` and :func:`meta_step`: ``"maml"``, ``"fomaml"``, ``"reptile"``, ``"multitask"``,
  ``"mean"``.
* :func:`parameter_group_map`: the module group of each parameter, from the loss's
  ``parameter_groups()`` (e.g. DCG's ``encoder`` / ``utility`` / ``payoff``, QMIX's ``mixer``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase

from c3f._checks import is_real

__all__ = [
    "MetaMode",
    "MetaRates",
    "MetaTask",
    "distance_by_group",
    "maml_meta_gradient",
    "meta_step",
    "meta_update",
    "parameter_group_map",
    "reptile_update",
]

ParamKey = tuple[str, ...]


def _check_rate(name: str, value: object) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, numbers.Real)
        or not math.isfinite(value)
        or value < 0
    ):
        raise ValueError(f"{name}={value!r}; expected a finite rate >= 0")
    return float(value)


@dataclass(frozen=True)
class MetaRates:
    """The step sizes of eqs. (4)-(5): ``alpha`` inside each task, one ``beta`` per module group outside.

    Every parameter group (the loss's ``parameter_groups()``: DCG's ``encoder``, ``utility``,
    ``payoff``, ``state_value``; the value-decomposition agents' ``encoder``, ``utility`` and QMIX's
    ``mixer``) gets ``beta`` unless ``groups`` names its own rate. An algorithm may give groups
    default rates of its own (:meth:`~c3f.algorithms.Algorithm.default_group_rates`), which
    :meth:`with_defaults` fills in where ``groups`` is silent: DCG's payoff head gets
    ``0.8 * beta``, since the paper gives the payoff module ``beta_p`` "a little smaller than" the
    utility module's ``beta_u`` for stability (payoff gradients of sub-tasks of one task sequence
    point the same way -- the collective knowledge -- so their sum in eq. (5) is larger than the
    utilities', whose task-specific directions partly cancel; the paper gives no values).

    ``beta`` is ``beta_u`` for DCG, and the shared GRU history encoder gets it too: it turns each
    robot's own observations into that robot's history ``h_t^i``, i.e. it is part of the per-robot
    (individual-level) pipeline that ends in the utilities -- in the DCG reference code it is the
    per-agent RNN whose output the utility head reads. The DCG-S state value head ``V(s)`` gets it
    as well (a per-task bias, not pairwise collective knowledge).

    For :func:`reptile_update` the betas are interpolation factors (1 = jump to the tasks' mean);
    for :func:`meta_update` they are gradient step sizes. ``alpha`` is used only by MAML.

    Args:
        alpha: inner (per-task) step size of eq. (4).
        beta: the outer rate of every group not in ``groups`` (DCG: ``beta_u``).
        groups: ``{group: rate}`` for groups with their own outer rate (DCG: ``{"payoff": beta_p}``).

    Raises:
        ValueError: a rate is negative, not finite or not a real number (the message names it).

    Examples:
        >>> rates = MetaRates(alpha=0.1, beta=0.01, groups={"payoff": 0.008})
        >>> rates.for_group("payoff"), rates.for_group("encoder")
        (0.008, 0.01)
        >>> MetaRates(alpha=0.1, beta=0.01).with_defaults({"payoff": 0.005, "mixer": 0.02}).for_group("payoff")
        0.005
        >>> MetaRates(alpha=0.1, beta=-1.0)
        Traceback (most recent call last):
        ...
        ValueError: MetaRates.beta=-1.0; expected a finite rate >= 0
    """

    alpha: float
    beta: float
    groups: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha", _check_rate("MetaRates.alpha", self.alpha))
        object.__setattr__(self, "beta", _check_rate("MetaRates.beta", self.beta))
        if not isinstance(self.groups, Mapping) or not all(isinstance(g, str) for g in self.groups):
            raise ValueError(f"MetaRates.groups={self.groups!r}; expected a mapping group name -> rate")
        checked = {g: _check_rate(f"MetaRates.groups[{g!r}]", r) for g, r in self.groups.items()}
        object.__setattr__(self, "groups", checked)

    def for_group(self, group: str) -> float:
        """The outer rate of a module group."""
        return self.groups.get(group, self.beta)

    def with_defaults(self, defaults: Mapping[str, float]) -> MetaRates:
        """These rates with ``defaults`` (e.g. an algorithm's) for the groups ``groups`` does not name."""
        return MetaRates(self.alpha, self.beta, {**defaults, **self.groups})


class MetaMode(str, Enum):
    """How the sub-task policies are integrated into the meta policy.

    * ``"maml"``: second-order MAML, eq. (5) with the gradient through the inner step (4).
    * ``"fomaml"``: first-order MAML, the query gradient at ``theta'_i`` applied to ``theta_m``.
    * ``"reptile"``: ``theta_m + beta * mean_i(theta_i - theta_m)`` from the sub-tasks' trained
      parameters.
    * ``"multitask"``: the ablation without a meta-update. Its training -- one network trained on
      all sub-tasks' data -- happens in the orchestration; here it only means that the meta
      parameters are left as they are.
    * ``"mean"``: the ablation that keeps C3F's averaging and drops its meta-update: the meta
      policy is the element-wise mean of the sub-task policies (MAML's starting point), left as
      it is.

    Examples:
        >>> MetaMode("fomaml").first_order, MetaMode("maml").first_order
        (True, False)
        >>> MetaMode("sgd")
        Traceback (most recent call last):
        ...
        ValueError: mode='sgd'; expected one of ('maml', 'fomaml', 'reptile', 'multitask', 'mean')
    """

    MAML = "maml"
    FOMAML = "fomaml"
    REPTILE = "reptile"
    MULTITASK = "multitask"
    MEAN = "mean"

    @classmethod
    def _missing_(cls, value: object) -> MetaMode:
        if isinstance(value, str) and value.lower() in cls._value2member_map_:
            return cls(value.lower())
        raise ValueError(f"mode={value!r}; expected one of {tuple(m.value for m in cls)}")

    @property
    def uses_meta_gradient(self) -> bool:
        """Whether the mode needs :func:`maml_meta_gradient` (support and query batches)."""
        return self in (MetaMode.MAML, MetaMode.FOMAML)

    @property
    def first_order(self) -> bool:
        """The ``first_order`` flag of :func:`maml_meta_gradient` for this mode."""
        return self is MetaMode.FOMAML

    @property
    def updates_meta_params(self) -> bool:
        """False for the ``multitask`` and ``mean`` ablations, which have no meta-update."""
        return self not in (MetaMode.MULTITASK, MetaMode.MEAN)


class MetaTask(NamedTuple):
    """One sub-task's data for MAML: a support batch for eq. (4), a query batch for eq. (5).

    Both are ``[B, T]`` sequences as :class:`~c3f.objectives.DCGLoss` takes them (e.g. disjoint
    samples of the sub-task's replay buffer). ``target_params`` (shaped like the meta parameters,
    e.g. the sub-task's target network) is the bootstrap network of both losses; ``None``
    bootstraps each loss from the parameters it is evaluated at, without gradient, as
    ``DCGLoss.functional_loss`` does. A plain ``(support, query)`` tuple is accepted too.
    """

    support: TensorDictBase
    query: TensorDictBase
    target_params: TensorDictBase | None = None


def _keys(params: TensorDictBase) -> list[ParamKey]:
    return [(k,) if isinstance(k, str) else tuple(k) for k in params.keys(True, True)]


def _from_leaves(keys: Sequence[ParamKey], tensors: Sequence[torch.Tensor]) -> TensorDict:
    # A plain TensorDict with the nesting of the keys: `to_module` maps it onto the network.
    return TensorDict(dict(zip(keys, tensors, strict=True)), batch_size=[])


def parameter_group_map(source: Any, params: TensorDictBase | None = None) -> dict[ParamKey, str]:
    """The module group of every parameter (e.g. ``"encoder"``, ``"utility"``, ``"payoff"``).

    ``source.parameter_groups()`` names the parameters of each group: a c3f loss names them by
    the tuple keys of its ``value_network_params``; a network (e.g.
    :class:`~c3f.modules.DCGValueNetwork`) by ``named_parameters()`` strings
    (``"module.1.module.net.0.weight"``), mapped here to the tuple keys of TensorDict parameters
    (``("module", "1", "module", "net", "0", "weight")``).

    Args:
        source: a c3f loss (e.g. :class:`~c3f.objectives.DCGLoss`) or a network with
            ``parameter_groups()``.
        params: the parameters to map; default the loss's ``value_network_params`` or, for a
            network, its ``named_parameters()``.

    Returns:
        ``{key: group}`` with one entry per leaf of ``params``.

    Raises:
        ValueError: ``source`` has no ``parameter_groups()``, a leaf of ``params`` is in no group,
            or a grouped parameter is missing.

    Examples:
        >>> from c3f.modules import CoordinationGraph, DCGValueNetwork
        >>> from c3f.objectives import DCGLoss
        >>> loss = DCGLoss(DCGValueNetwork(2, 3, CoordinationGraph.full(2), hidden_size=4), delay_value=False)
        >>> groups = parameter_group_map(loss)
        >>> groups["module", "2", "module", "net", "0", "weight"], sorted(set(groups.values()))
        ('payoff', ['encoder', 'payoff', 'utility'])
    """
    if not callable(getattr(source, "parameter_groups", None)):
        raise ValueError(
            f"source is a {type(source).__name__}; expected a c3f loss or network with parameter_groups()"
        )
    by_key = {
        (name if isinstance(name, tuple) else tuple(name.split("."))): group
        for group, names in source.parameter_groups().items()
        for name in names
    }
    if params is not None:
        keys = _keys(params)
    elif hasattr(source, "value_network_params"):
        keys = _keys(source.value_network_params)
    else:
        keys = [tuple(n.split(".")) for n, _ in source.named_parameters()]
    unmapped = [".".join(k) for k in keys if k not in by_key]
    missing = sorted(".".join(k) for k in set(by_key) - set(keys))
    if unmapped or missing:
        raise ValueError(
            f"params do not match the parameter groups: in no group {unmapped}, missing {missing}"
        )
    return {k: by_key[k] for k in keys}


def _check_groups(params: TensorDictBase, groups: Mapping[ParamKey, str], what: str) -> list[ParamKey]:
    keys = _keys(params)
    if set(keys) != set(groups):
        raise ValueError(
            f"{what} and groups have different keys: only in {what} "
            f"{sorted('.'.join(k) for k in set(keys) - set(groups))}, only in groups "
            f"{sorted('.'.join(k) for k in set(groups) - set(keys))}"
        )
    return keys


def distance_by_group(
    params: TensorDictBase, reference: TensorDictBase, groups: Mapping[ParamKey, str]
) -> dict[str, float]:
    """The L2 distance between ``params`` and ``reference`` within each parameter group, and over
    all of them (``"all"``): how far a meta-update moved the meta policy. A step of eq. (5) is
    ``beta * gradient``, and the gradient's scale follows the reward's, so rates that move a
    network on one env can leave it where it was on another; this is the number that shows it.

    Examples:
        >>> a = TensorDict({("u",): torch.tensor([3.0]), ("p",): torch.tensor([0.0, 4.0])}, [])
        >>> distance_by_group(a, a * 0, {("u",): "utility", ("p",): "payoff"})
        {'payoff': 4.0, 'utility': 3.0, 'all': 5.0}
    """
    keys = _check_groups(params, groups, "params")
    _check_groups(reference, groups, "reference")
    squares: dict[str, float] = {}
    for key in sorted(keys, key=lambda k: (groups[k], k)):
        diff = params.get(key).detach().double() - reference.get(key).detach().double()
        squares[groups[key]] = squares.get(groups[key], 0.0) + float(diff.square().sum())
    squares["all"] = sum(squares.values())
    return {group: math.sqrt(value) for group, value in squares.items()}


def _as_task(task: MetaTask | tuple) -> MetaTask:
    if isinstance(task, MetaTask):
        return task
    if isinstance(task, tuple) and len(task) in (2, 3):
        return MetaTask(*task)
    raise ValueError(f"a task is a {type(task).__name__}; expected a MetaTask or a (support, query) tuple")


def maml_meta_gradient(
    loss: Any,
    meta_params: TensorDictBase,
    tasks: Sequence[MetaTask | tuple[TensorDictBase, TensorDictBase]],
    alpha: float,
    first_order: bool = False,
    *,
    inner_steps: int = 1,
    max_grad_norm: float | None = None,
) -> TensorDict:
    """The MAML meta-gradient of eqs. (4)-(5): ``sum_i grad_{theta_m} L_query_i(theta'_i)``.

    For each task, ``inner_steps`` gradient steps on its support batch from ``theta_m``
    (eq. 4: ``theta' = theta - alpha * grad L_support(theta)``), then the gradient of its query loss
    at the adapted ``theta'_i``:

    * second order (``first_order=False``): differentiated through the inner steps (the inner
      gradients are built with ``create_graph=True``), the exact gradient of
      ``sum_i L_query_i(theta'_i(theta_m))``;
    * first order: the inner gradients are constants, so the result is ``sum_i`` of the query
      gradient at ``theta'_i``.

    The losses are ``loss.functional_loss(batch, params, task.target_params)["loss"]``; the TD
    target is a constant in both (semi-gradient TD, as in DCG training). ``meta_params`` is not
    modified and needs no ``requires_grad``; the gradient is taken on detached copies.

    Args:
        loss: a c3f loss (``functional_loss(batch, params, target_params)``) whose parameters these are.
        meta_params: ``theta_m``, shaped like ``loss.value_network_params``.
        tasks: one :class:`MetaTask` (or ``(support, query)`` tuple) per sub-task ``T_i``.
        alpha: the inner step size of eq. (4).
        first_order: first-order MAML instead of second order.

    Keyword Args:
        inner_steps: gradient steps of eq. (4) on the support batch (default 1).
        max_grad_norm: if set, every inner gradient and every task's query gradient is rescaled to
            at most this global L2 norm, as ``clip_grad_norm_`` does in DCG training (TD losses of
            returns in the thousands have gradients of norm ~1e3: unclipped, one SGD step of eq. (4)
            or (5) wipes the network out). The inner rescaling is differentiated through in second
            order, so the result stays the exact gradient of the clipped-step objective.

    Returns:
        A TensorDict of gradients shaped like ``meta_params``, without graph.

    Raises:
        ValueError: no task, a negative or non-finite ``alpha`` or ``max_grad_norm``, or
            ``inner_steps < 1``.

    Examples:
        >>> from c3f.modules import CoordinationGraph, DCGValueNetwork
        >>> from c3f.objectives import DCGLoss
        >>> loss = DCGLoss(DCGValueNetwork(3, 2, CoordinationGraph.full(2), hidden_size=4), delay_value=False)
        >>> def batch(b=2, t=3):
        ...     agents = lambda: TensorDict({"observation": torch.randn(b, t, 2, 3)}, [b, t, 2])
        ...     done = torch.zeros(b, t, 1, dtype=torch.bool)
        ...     td = TensorDict({"agents": agents(), "is_init": done.clone(),
        ...                      "next": TensorDict({"agents": agents(), "reward": torch.randn(b, t, 1),
        ...                                          "done": done, "terminated": done}, [b, t])}, [b, t])
        ...     td["agents", "action"] = torch.randint(2, (b, t, 2))
        ...     return td
        >>> tasks = [MetaTask(batch(), batch()), MetaTask(batch(), batch())]
        >>> grads = maml_meta_gradient(loss, loss.value_network_params, tasks, alpha=0.1)
        >>> rates = MetaRates(alpha=0.1, beta=0.01)
        >>> new = meta_update(loss.value_network_params, grads, rates, parameter_group_map(loss))
        >>> _ = loss.value_network_params.data.update_(new)  # commit the meta-update
        >>> key = ("module", "1", "module", "net", "0", "bias")  # a utility-head parameter
        >>> torch.equal(loss.value_network_params[key].data, new[key])
        True
    """
    tasks = [_as_task(t) for t in tasks]
    if not tasks:
        raise ValueError("tasks is empty; expected at least one (support, query) task")
    alpha = _check_rate("alpha", alpha)
    if isinstance(inner_steps, bool) or not isinstance(inner_steps, int) or inner_steps < 1:
        raise ValueError(f"inner_steps={inner_steps!r}; expected an int >= 1")
    if max_grad_norm is not None and not (is_real(max_grad_norm) and max_grad_norm > 0):
        raise ValueError(f"max_grad_norm={max_grad_norm!r}; expected None or a finite float > 0")
    keys = _keys(meta_params)
    # Fresh leaves: the caller's tensors (maybe nn.Parameters) get no .grad and keep their flags.
    theta = [meta_params.get(k).detach().requires_grad_(True) for k in keys]
    total = [torch.zeros_like(p) for p in theta]

    def grad(value: torch.Tensor, wrt: list[torch.Tensor], create_graph: bool) -> list[torch.Tensor]:
        # A parameter the loss does not reach (e.g. an unused head) has a zero gradient.
        grads = torch.autograd.grad(value, wrt, create_graph=create_graph, allow_unused=True)
        grads = [torch.zeros_like(p) if g is None else g for g, p in zip(grads, wrt, strict=True)]
        if max_grad_norm is None:
            return grads
        # clip_grad_norm_'s rule (scale = c / (norm + 1e-6), capped at 1), out of place.
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        scale = torch.clamp(max_grad_norm / (norm + 1e-6), max=1.0)
        return [g * scale for g in grads]

    with torch.enable_grad():
        for task in tasks:
            adapted = theta
            for _ in range(inner_steps):
                support = loss.functional_loss(task.support, _from_leaves(keys, adapted), task.target_params)
                g = grad(support["loss"], adapted, create_graph=not first_order)
                adapted = [p - alpha * gp for p, gp in zip(adapted, g, strict=True)]
                if first_order:
                    # New leaves: the query gradient is taken at theta', not through the step.
                    adapted = [p.detach().requires_grad_(True) for p in adapted]
            query = loss.functional_loss(task.query, _from_leaves(keys, adapted), task.target_params)
            g = grad(query["loss"], adapted if first_order else theta, create_graph=False)
            total = [acc + gq.detach() for acc, gq in zip(total, g, strict=True)]
    return _from_leaves(keys, total)


def meta_update(
    meta_params: TensorDictBase,
    meta_grads: TensorDictBase,
    rates: MetaRates,
    groups: Mapping[ParamKey, str],
) -> TensorDict:
    """Eq. (5)'s step with one rate per module: ``theta_m - beta_g * g`` for each parameter.

    Not in place: returns new tensors, so the caller decides when to commit them. A group with
    rate 0 is copied bit for bit.

    Args:
        meta_params: ``theta_m``.
        meta_grads: ``g``, e.g. from :func:`maml_meta_gradient`, with the same keys.
        rates: the outer rates (``rates.for_group``).
        groups: ``{key: group}`` from :func:`parameter_group_map`.

    Examples:
        >>> theta = TensorDict({("module", "1", "w"): torch.ones(2), ("module", "2", "w"): torch.ones(2)}, [])
        >>> groups = {("module", "1", "w"): "utility", ("module", "2", "w"): "payoff"}
        >>> new = meta_update(theta, theta.clone(), MetaRates(0.1, 0.5, {"payoff": 0.25}), groups)
        >>> new["module", "1", "w"], new["module", "2", "w"]
        (tensor([0.5000, 0.5000]), tensor([0.7500, 0.7500]))
    """
    keys = _check_groups(meta_params, groups, "meta_params")
    if set(_keys(meta_grads)) != set(keys):
        raise ValueError("meta_grads and meta_params have different keys")
    out = []
    with torch.no_grad():
        for k in keys:
            p, beta = meta_params.get(k).detach(), rates.for_group(groups[k])
            out.append(p.clone() if beta == 0.0 else p - beta * meta_grads.get(k).detach())
    return _from_leaves(keys, out)


def reptile_update(
    meta_params: TensorDictBase,
    task_params: Sequence[TensorDictBase],
    rates: MetaRates,
    groups: Mapping[ParamKey, str],
) -> TensorDict:
    """Reptile: ``theta_m + beta_g * mean_i(theta_i - theta_m)`` per module group.

    Computed as ``lerp(theta_m, mean_i theta_i, beta_g)`` (the same value), so ``beta_g = 1``
    gives exactly the tasks' mean, and one task's parameters bit for bit. Not in place.

    Args:
        meta_params: ``theta_m``.
        task_params: the sub-tasks' parameters ``theta_i`` (e.g. after their DCG training runs).
        rates: the outer rates, here interpolation factors.
        groups: ``{key: group}`` from :func:`parameter_group_map`.

    Raises:
        ValueError: no task parameters, or keys that differ from ``meta_params``.

    Examples:
        >>> theta = TensorDict({("module", "1", "w"): torch.zeros(2)}, [])
        >>> tasks = [theta + 1.0, theta + 3.0]
        >>> new = reptile_update(theta, tasks, MetaRates(0.0, 0.5), {("module", "1", "w"): "utility"})
        >>> new["module", "1", "w"]
        tensor([1., 1.])
    """
    if len(task_params) == 0:
        raise ValueError("task_params is empty; expected the parameters of at least one task")
    keys = _check_groups(meta_params, groups, "meta_params")
    for i, params in enumerate(task_params):
        if set(_keys(params)) != set(keys):
            raise ValueError(f"task_params[{i}] and meta_params have different keys")
    out = []
    with torch.no_grad():
        for k in keys:
            p, beta = meta_params.get(k).detach(), rates.for_group(groups[k])
            if beta == 0.0:
                out.append(p.clone())
                continue
            mean = torch.stack([params.get(k).detach() for params in task_params]).mean(0)
            out.append(torch.lerp(p, mean, beta))
    return _from_leaves(keys, out)


def meta_step(
    mode: MetaMode | str,
    meta_params: TensorDictBase,
    rates: MetaRates,
    groups: Mapping[ParamKey, str],
    *,
    loss: Any = None,
    tasks: Sequence[MetaTask | tuple[TensorDictBase, TensorDictBase]] | None = None,
    task_params: Sequence[TensorDictBase] | None = None,
    inner_steps: int = 1,
    max_grad_norm: float | None = None,
) -> TensorDict:
    """One meta-update in the given mode; returns the new meta parameters (not in place).

    * ``"maml"`` / ``"fomaml"``: :func:`meta_update` with :func:`maml_meta_gradient` (needs
      ``loss`` and ``tasks``; ``rates.alpha`` is the inner step; ``inner_steps`` and
      ``max_grad_norm`` are passed on).
    * ``"reptile"``: :func:`reptile_update` (needs ``task_params``).
    * ``"multitask"``, ``"mean"``: no meta-update; a copy of ``meta_params``.

    Raises:
        ValueError: an unknown mode, or the inputs that mode needs are missing or empty.

    Examples:
        >>> theta = TensorDict({("module", "1", "w"): torch.zeros(2)}, [])
        >>> groups = {("module", "1", "w"): "utility"}
        >>> new = meta_step("reptile", theta, MetaRates(0.0, 1.0), groups, task_params=[theta + 2.0])
        >>> new["module", "1", "w"]
        tensor([2., 2.])
        >>> meta_step("multitask", theta, MetaRates(0.0, 1.0), groups)["module", "1", "w"]
        tensor([0., 0.])
    """
    mode = MetaMode(mode)
    if mode.uses_meta_gradient:
        if loss is None or tasks is None:
            raise ValueError(f"mode={mode.value!r} needs loss and tasks (support and query batches)")
        grads = maml_meta_gradient(
            loss,
            meta_params,
            tasks,
            rates.alpha,
            first_order=mode.first_order,
            inner_steps=inner_steps,
            max_grad_norm=max_grad_norm,
        )
        return meta_update(meta_params, grads, rates, groups)
    if mode is MetaMode.REPTILE:
        if task_params is None:
            raise ValueError("mode='reptile' needs task_params (the sub-tasks' trained parameters)")
        return reptile_update(meta_params, task_params, rates, groups)
    keys = _check_groups(meta_params, groups, "meta_params")
    return _from_leaves(keys, [meta_params.get(k).detach().clone() for k in keys])
