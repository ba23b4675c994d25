"""UPDeT (Hu et al., 2021; its pymarl-based reference): a transformer agent over entity tokens with
a recurrent hidden token and policy decoupling (:mod:`c3f.modules.updet`), its per-agent Q-values
mixed by QMIX (the reference's default) or VDN."""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn
from torchrl.envs import EnvBase

from c3f._checks import check, check_fields
from c3f.algorithms.qmix import QMIX, QMIXConfig
from c3f.envs.conventions import observation_entities
from c3f.modules.mixers import SumMixer
from c3f.modules.updet import UPDeTAgentNetwork

__all__ = ["UPDeT", "UPDeTConfig"]


@dataclass(frozen=True)
class UPDeTConfig(QMIXConfig):
    """UPDeT's settings besides :class:`~c3f.algorithms.QMIXConfig`'s (pymarl's UPDeT defaults).

    Attributes:
        hidden_size: the token width E, also the size of the recurrent hidden token (32).
        heads: attention heads, each of width E (3).
        depth: transformer blocks (2).
        mixer: ``"qmix"`` (QMIXConfig's mixer settings apply) or ``"vdn"``.
    """

    hidden_size: int = 32
    heads: int = 3
    depth: int = 2
    mixer: str = "qmix"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, "positive_int", "heads", "depth")
        check("mixer", self.mixer, self.mixer in ("qmix", "vdn"), "'qmix' or 'vdn'")


class UPDeT(QMIX):
    """UPDeT: entity tokens from the env's ``observation_entities()``
    (:func:`~c3f.envs.conventions.observation_entities`), so one network serves any number of
    teammates, targets or enemies of the same kinds.

    Examples:
        >>> from c3f.envs import make_task
        >>> parts = UPDeT(UPDeTConfig(hidden_size=8)).build(make_task("navigation", "2x2").make_env())
        >>> parts.loss.mixer_kind, sorted(parts.loss.parameter_groups())
        ('QMixer', ['encoder', 'mixer', 'utility'])
    """

    name = "updet"
    config_class = UPDeTConfig
    network_fields = (*QMIX.network_fields, "heads", "depth", "mixer")
    config: UPDeTConfig

    def _agents(self, env: EnvBase, obs_size: int, n_actions: int) -> UPDeTAgentNetwork:
        cfg = self.config
        return UPDeTAgentNetwork(
            observation_entities(env),
            obs_size,
            n_actions,
            embed_dim=cfg.hidden_size,
            heads=cfg.heads,
            depth=cfg.depth,
            last_action=cfg.last_action,
        )

    def _mixer(self, env: EnvBase, n_agents: int) -> nn.Module:
        return SumMixer() if self.config.mixer == "vdn" else super()._mixer(env, n_agents)
