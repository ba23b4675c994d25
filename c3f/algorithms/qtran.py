"""QTRAN-base (Son et al., 2019; pymarl's ``qtran``): agents trained to factorise a joint ``Q_jt``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torchrl.envs import EnvBase

from c3f._checks import check_fields
from c3f.algorithms.common import QLearningAlgorithm, QLearningConfig
from c3f.modules.actors import EpsilonGreedyActor, GreedyActionSelector
from c3f.modules.agents import GRUAgentNetwork
from c3f.modules.mixers import QTranJointNetwork
from c3f.objectives.qtran import QTranLoss, QTranNetwork

__all__ = ["QTRAN", "QTRANConfig"]


@dataclass(frozen=True)
class QTRANConfig(QLearningConfig):
    """QTRAN-base's settings besides :class:`~c3f.algorithms.QLearningConfig`'s (pymarl's ``qtran.yaml``).

    Attributes:
        mixing_embed_dim: the hidden width of ``Q_jt`` and ``V_jt`` (64).
        opt_weight: the weight of ``L_opt`` (pymarl's ``opt_loss``: 1.0).
        nopt_weight: the weight of ``L_nopt`` (pymarl's ``nopt_min_loss``: 0.1).
    """

    mixing_embed_dim: int = 64
    opt_weight: float = 1.0
    nopt_weight: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, "positive_int", "mixing_embed_dim")
        check_fields(self, "nonnegative_real", "opt_weight", "nopt_weight")


class QTRAN(QLearningAlgorithm):
    """QTRAN-base: GRU agents acting greedily per agent, :class:`~c3f.objectives.QTranLoss` with a
    joint ``Q_jt`` / ``V_jt`` on the env's global ``"state"``. Parameter groups: ``encoder``,
    ``utility``, ``mixer`` (the joint networks).

    Examples:
        >>> from c3f.envs import make_task
        >>> parts = QTRAN(QTRANConfig(hidden_size=8)).build(make_task("navigation", "2x2").make_env())
        >>> sorted(parts.loss.parameter_groups())
        ['encoder', 'mixer', 'utility']
    """

    name = "qtran"
    config_class = QTRANConfig
    network_fields = ("hidden_size", "last_action", "mixing_embed_dim")
    config: QTRANConfig

    def _loss_and_actor(
        self, env: EnvBase, obs_size: int, n_actions: int, n_agents: int, actor_kwargs: dict[str, Any]
    ) -> tuple[QTranLoss, EpsilonGreedyActor]:
        if "state" not in env.full_observation_spec:
            raise ValueError("QTRAN needs the env's global 'state' entry; the env has none")
        cfg = self.config
        agents = GRUAgentNetwork(
            obs_size, n_actions, hidden_size=cfg.hidden_size, last_action=cfg.last_action
        )
        selector = GreedyActionSelector(
            action_value_key=agents.action_value_key,
            action_key=(agents.group, "action"),
            action_mask_key=actor_kwargs["action_mask_key"],
        )
        actor = EpsilonGreedyActor(
            agents, selector, n_actions, action_key=(agents.group, "action"), **actor_kwargs
        )
        joint = QTranJointNetwork(
            cfg.hidden_size,
            n_actions,
            int(env.full_observation_spec["state"].shape[-1]),
            embed_dim=cfg.mixing_embed_dim,
        )
        loss = QTranLoss(QTranNetwork(agents, joint), opt_weight=cfg.opt_weight, nopt_weight=cfg.nopt_weight)
        return loss, actor
