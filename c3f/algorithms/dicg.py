"""DICG (Li et al., 2021, "Deep Implicit Coordination Graphs"; ``sisl/DICG``): the agents' GRU
histories coordinated through an attention soft adjacency and graph convolutions
(:class:`~c3f.modules.DICGHead`), value-based, its per-agent Q-values mixed by VDN (default) or QMIX.

**Which DICG.** The reference trains DICG with centralised PPO (garage; CE and DE variants). The
C3F paper compares it with value-based methods (QMIX, QTRAN, DCG, UPDeT, RODE), all trained by
TD learning on SMAC. A like-for-like comparison, and the most plausible reading of the paper's
baseline, is DICG's implicit graph as the agent network of a value-decomposition learner. The
default VDN sum leaves all coordination to the graph, where it sits in the original; QMIX is the
option. This is our inference: the paper does not say how it ran DICG.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn
from torchrl.envs import EnvBase

from c3f._checks import check, check_fields
from c3f.algorithms.qmix import QMIX, QMIXConfig
from c3f.modules.agents import AgentNetwork
from c3f.modules.dicg import DICGHead
from c3f.modules.encoder import MultiAgentGRUEncoder
from c3f.modules.mixers import SumMixer

__all__ = ["DICG", "DICGConfig"]


@dataclass(frozen=True)
class DICGConfig(QMIXConfig):
    """DICG's settings besides :class:`~c3f.algorithms.QMIXConfig`'s (``sisl/DICG``'s defaults).

    Attributes:
        gcn_layers: graph convolutions over the attention adjacency (2).
        residual: the Q head reads the embeddings plus the last convolution (True).
        mixer: ``"vdn"`` (default) or ``"qmix"`` (QMIXConfig's mixer settings apply).
    """

    gcn_layers: int = 2
    residual: bool = True
    mixer: str = "vdn"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, "positive_int", "gcn_layers")
        check_fields(self, "bool", "residual")
        check("mixer", self.mixer, self.mixer in ("vdn", "qmix"), "'vdn' or 'qmix'")


class DICG(QMIX):
    """DICG: per-agent Q-values from the GRU histories through the implicit coordination graph.
    Parameter groups: ``encoder`` (GRU), ``utility`` (attention, convolutions and Q head) and,
    with QMIX, ``mixer``.

    Examples:
        >>> from c3f.envs import make_task
        >>> parts = DICG(DICGConfig(hidden_size=8)).build(make_task("navigation", "2x2").make_env())
        >>> parts.loss.mixer_kind, sorted(parts.loss.parameter_groups())
        ('SumMixer', ['encoder', 'utility'])
    """

    name = "dicg"
    config_class = DICGConfig
    network_fields = (*QMIX.network_fields, "gcn_layers", "residual", "mixer")
    config: DICGConfig

    def _agents(self, env: EnvBase, obs_size: int, n_actions: int) -> AgentNetwork:
        cfg = self.config
        AgentNetwork.check_n_actions(n_actions)
        encoder = MultiAgentGRUEncoder(
            obs_size, hidden_size=cfg.hidden_size, n_actions=n_actions if cfg.last_action else None
        )
        head = DICGHead(cfg.hidden_size, n_actions, gcn_layers=cfg.gcn_layers, residual=cfg.residual)
        return AgentNetwork(encoder, head, n_actions=n_actions, group="agents")

    def _mixer(self, env: EnvBase, n_agents: int) -> nn.Module:
        return SumMixer() if self.config.mixer == "vdn" else super()._mixer(env, n_agents)
