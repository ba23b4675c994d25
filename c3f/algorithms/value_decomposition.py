"""What IQL, VDN, QMIX and UPDeT share: agents (pymarl's GRU agents; UPDeT's transformer) acting
greedily per agent, and :class:`~c3f.objectives.ValueDecompositionLoss`; each sibling says only
which mixer (and which agents) it uses."""

from __future__ import annotations

import abc
from typing import Any

from torch import nn
from torchrl.envs import EnvBase

from c3f.algorithms.common import QLearningAlgorithm
from c3f.modules.actors import EpsilonGreedyActor, GreedyActionSelector
from c3f.modules.agents import AgentNetwork, GRUAgentNetwork
from c3f.objectives.value_decomposition import ValueDecompositionLoss, ValueDecompositionNetwork

__all__ = ["ValueDecompositionAlgorithm"]


class ValueDecompositionAlgorithm(QLearningAlgorithm):
    """Base of IQL, VDN, QMIX and UPDeT. Parameter groups: ``encoder``, ``utility`` (the agents' Q head)
    and, with a parametric mixer, ``mixer``."""

    @abc.abstractmethod
    def _mixer(self, env: EnvBase, n_agents: int) -> nn.Module | None:
        """The mixer for ``env`` (None: independent learners)."""

    def _agents(self, env: EnvBase, obs_size: int, n_actions: int) -> AgentNetwork:
        """The agent network (default: pymarl's GRU agents)."""
        cfg = self.config
        return GRUAgentNetwork(obs_size, n_actions, hidden_size=cfg.hidden_size, last_action=cfg.last_action)

    def _loss_and_actor(
        self, env: EnvBase, obs_size: int, n_actions: int, n_agents: int, actor_kwargs: dict[str, Any]
    ) -> tuple[ValueDecompositionLoss, EpsilonGreedyActor]:
        agents = self._agents(env, obs_size, n_actions)
        selector = GreedyActionSelector(
            action_value_key=agents.action_value_key,
            action_key=(agents.group, "action"),
            action_mask_key=actor_kwargs["action_mask_key"],
        )
        actor = EpsilonGreedyActor(
            agents, selector, n_actions, action_key=(agents.group, "action"), **actor_kwargs
        )
        loss = ValueDecompositionLoss(ValueDecompositionNetwork(agents, self._mixer(env, n_agents)))
        return loss, actor
