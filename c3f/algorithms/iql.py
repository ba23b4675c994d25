"""IQL (Tan, 1993; pymarl's ``iql``): independent recurrent Q-learners on the team reward."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.envs import EnvBase

from c3f.algorithms.common import QLearningConfig
from c3f.algorithms.value_decomposition import ValueDecompositionAlgorithm

__all__ = ["IQL", "IQLConfig"]


@dataclass(frozen=True)
class IQLConfig(QLearningConfig):
    """IQL has no settings beyond :class:`~c3f.algorithms.QLearningConfig`'s."""


class IQL(ValueDecompositionAlgorithm):
    """Independent Q-learning: every agent's own TD loss towards the team reward, no mixing.

    Examples:
        >>> from c3f.envs import make_task
        >>> parts = IQL(IQLConfig(hidden_size=8)).build(make_task("navigation", "2x2").make_env())
        >>> parts.loss.mixer_kind, sorted(parts.loss.parameter_groups())
        ('none', ['encoder', 'utility'])
    """

    name = "iql"
    config_class = IQLConfig
    network_fields = ("hidden_size", "last_action")

    def _mixer(self, env: EnvBase, n_agents: int) -> None:
        return None
