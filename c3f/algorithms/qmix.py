"""QMIX (Rashid et al., 2018; pymarl's ``qmix``): a monotonic, state-conditioned mixer."""

from __future__ import annotations

from dataclasses import dataclass

from torchrl.envs import EnvBase

from c3f._checks import check, check_fields, is_int
from c3f.algorithms.common import QLearningConfig
from c3f.algorithms.value_decomposition import ValueDecompositionAlgorithm
from c3f.modules.mixers import QMixer

__all__ = ["QMIX", "QMIXConfig"]


@dataclass(frozen=True)
class QMIXConfig(QLearningConfig):
    """QMIX's settings besides :class:`~c3f.algorithms.QLearningConfig`'s (pymarl's defaults).

    Attributes:
        mixing_embed_dim: the mixer's hidden width E (32).
        hypernet_embed: the hidden width of the two-layer weight hypernetworks (64).
        hypernet_layers: 2 (pymarl's QMIX) or 1 (linear hypernetworks, TorchRL's ``QMixer``).
    """

    mixing_embed_dim: int = 32
    hypernet_embed: int = 64
    hypernet_layers: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, "positive_int", "mixing_embed_dim", "hypernet_embed")
        layers = self.hypernet_layers
        check("hypernet_layers", layers, is_int(layers) and layers in (1, 2), "1 or 2")


class QMIX(ValueDecompositionAlgorithm):
    """QMIX: ``Q_tot = mix(Q_1, ..., Q_N; s)``, monotonic in every ``Q_i``, mixer weights from the
    env's global ``"state"``. The mixer's size depends on the team size N.

    Examples:
        >>> from c3f.envs import make_task
        >>> parts = QMIX(QMIXConfig(hidden_size=8)).build(make_task("navigation", "2x2").make_env())
        >>> parts.loss.mixer_kind, sorted(parts.loss.parameter_groups())
        ('QMixer', ['encoder', 'mixer', 'utility'])
    """

    name = "qmix"
    config_class = QMIXConfig
    network_fields = ("hidden_size", "last_action", "mixing_embed_dim", "hypernet_embed", "hypernet_layers")
    config: QMIXConfig

    def _mixer(self, env: EnvBase, n_agents: int) -> QMixer:
        if "state" not in env.full_observation_spec:
            raise ValueError("QMIX needs the env's global 'state' entry; the env has none")
        cfg = self.config
        return QMixer(
            n_agents,
            int(env.full_observation_spec["state"].shape[-1]),
            embed_dim=cfg.mixing_embed_dim,
            hypernet_embed=cfg.hypernet_embed,
            hypernet_layers=cfg.hypernet_layers,
        )
