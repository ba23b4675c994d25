"""VDN (Sunehag et al., 2018; pymarl's ``vdn``): the team value is the sum of the agents' values."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.envs import EnvBase

from c3f.algorithms.common import QLearningConfig
from c3f.algorithms.value_decomposition import ValueDecompositionAlgorithm
from c3f.modules.mixers import SumMixer

__all__ = ["VDN", "VDNConfig"]


@dataclass(frozen=True)
class VDNConfig(QLearningConfig):
    """VDN has no settings beyond :class:`~c3f.algorithms.QLearningConfig`'s."""


class VDN(ValueDecompositionAlgorithm):
    """Value decomposition by a sum: ``Q_tot = sum_i Q_i``.

    Examples:
        >>> from c3f.envs import make_task
        >>> parts = VDN(VDNConfig(hidden_size=8)).build(make_task("navigation", "2x2").make_env())
        >>> parts.loss.mixer_kind, sorted(parts.loss.parameter_groups())
        ('SumMixer', ['encoder', 'utility'])
    """

    name = "vdn"
    config_class = VDNConfig
    network_fields = ("hidden_size", "last_action")

    def _mixer(self, env: EnvBase, n_agents: int) -> SumMixer:
        return SumMixer()
