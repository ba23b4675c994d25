"""Value-based actors: value network -> greedy joint action (max-plus for DCG, per-agent argmax
for the value-decomposition agents) -> per-agent epsilon-greedy exploration."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import EGreedyModule

from c3f.modules.graph import CoordinationGraph, edge_mask_from_adjacency
from c3f.modules.maxplus import max_plus
from c3f.modules.network import DCGValueNetwork

__all__ = ["DCGActor", "EpsilonGreedyActor", "GreedyActionSelector", "MaxPlusActionSelector"]


class MaxPlusActionSelector(TensorDictModuleBase):
    """Writes the greedy joint action of the coordination graph (:func:`~c3f.modules.max_plus`).

    Args:
        graph: the coordination graph of the payoffs.

    Keyword Args:
        utilities_key, payoffs_key, action_key: keys (defaults for the ``"agents"`` group).
        action_mask_key: available actions ``[*B, N, A]``, or None.
        adjacency_key: if given, the per-step adjacency ``[*B, N, N]`` switches edges off
            (dynamic coordination graph).
        iterations, anytime, compile: passed to :func:`~c3f.modules.max_plus`.

    Examples:
        >>> from tensordict import TensorDict
        >>> sel = MaxPlusActionSelector(CoordinationGraph.full(2), action_mask_key=None)
        >>> td = TensorDict({"agents": TensorDict({"utilities": torch.zeros(2, 3)}, [2]),
        ...                  "payoffs": torch.eye(3).unsqueeze(0)}, [])
        >>> sel(td)["agents", "action"].tolist()
        [0, 0]
    """

    def __init__(
        self,
        graph: CoordinationGraph,
        *,
        utilities_key: NestedKey = ("agents", "utilities"),
        payoffs_key: NestedKey = "payoffs",
        action_key: NestedKey = ("agents", "action"),
        action_mask_key: NestedKey | None = ("agents", "action_mask"),
        adjacency_key: NestedKey | None = None,
        iterations: int = 8,
        anytime: bool = True,
        compile: bool = False,
    ) -> None:
        super().__init__()
        self.graph = graph
        self.utilities_key, self.payoffs_key, self.action_key = utilities_key, payoffs_key, action_key
        self.action_mask_key, self.adjacency_key = action_mask_key, adjacency_key
        self.max_plus_kwargs = {"iterations": iterations, "anytime": anytime, "compile": compile}
        self.in_keys = [utilities_key, payoffs_key] + [k for k in (action_mask_key, adjacency_key) if k]
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mask = tensordict.get(self.action_mask_key) if self.action_mask_key else None
        edge_mask = None
        if self.adjacency_key:
            edge_mask = edge_mask_from_adjacency(tensordict.get(self.adjacency_key), self.graph)
        action = max_plus(
            tensordict.get(self.utilities_key),
            tensordict.get(self.payoffs_key),
            self.graph,
            action_mask=mask,
            edge_mask=edge_mask,
            **self.max_plus_kwargs,
        )
        tensordict.set(self.action_key, action)
        return tensordict


class _OneHot(nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return nn.functional.one_hot(action, self.n).float()


class GreedyActionSelector(TensorDictModuleBase):
    """Writes every agent's greedy action: the argmax of its own Q-values over its available actions.

    Keyword Args:
        action_value_key, action_key: keys (defaults for the ``"agents"`` group).
        action_mask_key: available actions ``[*B, N, A]``, or None.

    Examples:
        >>> from tensordict import TensorDict
        >>> sel = GreedyActionSelector(action_mask_key=("agents", "action_mask"))
        >>> q = torch.tensor([[1.0, 3.0, 2.0], [1.0, 3.0, 2.0]])
        >>> mask = torch.tensor([[True, True, True], [True, False, True]])
        >>> td = TensorDict({"agents": TensorDict({"action_value": q, "action_mask": mask}, [2])}, [])
        >>> sel(td)["agents", "action"].tolist()
        [1, 2]
    """

    def __init__(
        self,
        *,
        action_value_key: NestedKey = ("agents", "action_value"),
        action_key: NestedKey = ("agents", "action"),
        action_mask_key: NestedKey | None = ("agents", "action_mask"),
    ) -> None:
        super().__init__()
        self.action_value_key, self.action_key, self.action_mask_key = (
            action_value_key,
            action_key,
            action_mask_key,
        )
        self.in_keys = [action_value_key] + ([action_mask_key] if action_mask_key else [])
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q = tensordict.get(self.action_value_key)
        if self.action_mask_key:
            q = q.masked_fill(~tensordict.get(self.action_mask_key), float("-inf"))
        tensordict.set(self.action_key, q.argmax(-1))
        return tensordict


class EpsilonGreedyActor(TensorDictSequential):
    """A value-based multi-agent policy: value network, greedy selector and, with ``action_spec``,
    epsilon-greedy exploration per agent over its available actions (torchrl's
    :class:`~torchrl.modules.EGreedyModule`, active under the collectors' default exploration type
    and off under ``ExplorationType.DETERMINISTIC``).

    The value network's first module is its :class:`~c3f.modules.MultiAgentGRUEncoder`. Append
    ``InitTracker()`` and the encoder's primer (the zero recurrent state at reset) to the env, e.g.
    with :meth:`env_transforms`. With an encoder that reads the previous action, the actor records
    the action taken into ``("next", group, "prev_action")``.

    Args:
        value_network: the network (a ``TensorDictSequential`` whose ``module[0]`` is the encoder).
        selector: the module writing the greedy ``action_key`` from the network's output.
        n_actions: A.

    Keyword Args:
        action_key: the joint action key.
        action_spec: the env's action spec, for exploration (None: greedy only).
        eps_init, eps_end, annealing_num_steps: the linear epsilon schedule (reference: 1.0 -> 0.05
            over 50k steps); call :meth:`step` with the number of new frames.
        action_mask_key: None if the env has no action mask.
    """

    def __init__(
        self,
        value_network: TensorDictSequential,
        selector: TensorDictModuleBase,
        n_actions: int,
        *,
        action_key: NestedKey = ("agents", "action"),
        action_spec: TensorSpec | None = None,
        eps_init: float = 1.0,
        eps_end: float = 0.05,
        annealing_num_steps: int = 50_000,
        action_mask_key: NestedKey | None = ("agents", "action_mask"),
    ) -> None:
        modules: list[TensorDictModuleBase] = [value_network, selector]
        if action_spec is not None:
            modules.append(
                EGreedyModule(
                    action_spec,
                    eps_init=eps_init,
                    eps_end=eps_end,
                    annealing_num_steps=annealing_num_steps,
                    action_key=action_key,
                    action_mask_key=action_mask_key,
                )
            )
        encoder = value_network.module[0]
        if encoder.last_action_key is not None:
            modules.append(
                TensorDictModule(
                    _OneHot(n_actions),
                    in_keys=[action_key],
                    out_keys=[("next", *encoder.last_action_key)],
                )
            )
        super().__init__(*modules)
        self.explores = action_spec is not None

    @property
    def value_network(self) -> TensorDictSequential:
        return self.module[0]

    @property
    def egreedy(self) -> EGreedyModule | None:
        return self.module[2] if self.explores else None

    def step(self, frames: int = 1) -> None:
        """Anneals epsilon by ``frames`` env steps (no-op without exploration)."""
        if self.egreedy is not None:
            self.egreedy.step(frames)

    def make_primer(self, n_agents: int):
        """The zero recurrent state at reset (see :meth:`MultiAgentGRUEncoder.make_primer`)."""
        return self.value_network.module[0].make_primer(n_agents)

    def env_transforms(self, n_agents: int):
        """``Compose(InitTracker(), primer)``: what an env needs to run this actor."""
        from torchrl.envs import Compose, InitTracker

        return Compose(InitTracker(), self.make_primer(n_agents))


class DCGActor(EpsilonGreedyActor):
    """A DCG policy: value network, max-plus joint action and, with ``action_spec``, epsilon-greedy
    exploration per agent over its available actions (see :class:`EpsilonGreedyActor`).

    Reads ``(group, "observation")``, ``(group, "action_mask")``, the recurrent state and ``is_init``;
    writes ``(group, "action")``.

    Args:
        value_network: the :class:`~c3f.modules.DCGValueNetwork`.

    Keyword Args:
        action_spec: the env's action spec, for exploration (None: greedy only).
        eps_init, eps_end, annealing_num_steps: the linear epsilon schedule.
        action_mask_key: None if the env has no action mask.
        adjacency_key: per-step adjacency ``[*B, N, N]`` for a dynamic graph (None: static graph).
        iterations, anytime, compile: max-plus settings.

    Examples:
        >>> from c3f.envs.matrix_games import MatrixGameEnv, CLIMBING_PAYOFF
        >>> from c3f.modules import CoordinationGraph, DCGValueNetwork
        >>> env = MatrixGameEnv(CLIMBING_PAYOFF)
        >>> actor = DCGActor(DCGValueNetwork(1, 3, CoordinationGraph.full(2), hidden_size=8),
        ...                  action_spec=env.full_action_spec)
        >>> env = env.append_transform(actor.env_transforms(n_agents=2))
        >>> env.rollout(1, actor)["agents", "action"].shape
        torch.Size([1, 2])
    """

    def __init__(
        self,
        value_network: DCGValueNetwork,
        *,
        action_spec: TensorSpec | None = None,
        eps_init: float = 1.0,
        eps_end: float = 0.05,
        annealing_num_steps: int = 50_000,
        action_mask_key: NestedKey | None = ("agents", "action_mask"),
        adjacency_key: NestedKey | None = None,
        iterations: int = 8,
        anytime: bool = True,
        compile: bool = False,
    ) -> None:
        group = value_network.group
        action_key = (group, "action")
        if action_mask_key == ("agents", "action_mask"):
            action_mask_key = (group, "action_mask")
        selector = MaxPlusActionSelector(
            value_network.graph,
            utilities_key=value_network.utilities_key,
            payoffs_key=value_network.payoffs_key,
            action_key=action_key,
            action_mask_key=action_mask_key,
            adjacency_key=adjacency_key,
            iterations=iterations,
            anytime=anytime,
            compile=compile,
        )
        super().__init__(
            value_network,
            selector,
            value_network.n_actions,
            action_key=action_key,
            action_spec=action_spec,
            eps_init=eps_init,
            eps_end=eps_end,
            annealing_num_steps=annealing_num_steps,
            action_mask_key=action_mask_key,
        )
