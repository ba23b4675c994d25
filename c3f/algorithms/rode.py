"""RODE (Wang et al., ICLR 2021; ``TonghanWang/RODE``, pymarl-based): roles as restricted action
spaces, found by clustering learned action representations, chosen every c steps by a role
selector; QMIX mixes the action values and a second QMIX the role values.

The modules are :mod:`c3f.modules.rode`, the losses and the clustering
:mod:`c3f.objectives.rode`. The defaults are ``rode.yaml``'s: 5 clusters, a role every 5 steps,
representations of 20, the clustering after 50,000 env steps, epsilon over 70,000.

Differences from the reference, each for a reason:

* The learner's action values are those of the role each agent *acted* under (stored in the
  replay); the reference recomputes the roles in the learner with an epsilon of 0.05, so it
  trains values of roles that were not taken.
* The role term's target is the discounted c-step return (the reference sums the c rewards and
  bootstraps with one gamma).
* One optimiser and one gradient clip for all three terms (the reference steps the
  representation model with its own).
* The role epsilon is the action epsilon (the reference's schedules are the same until the
  clustering, after which it restarts the role's: not done here).
* With no available action in its role, an agent chooses among all its available ones greedily
  (the reference picks one at random).
* Role slots are fixed (``max(n_role_clusters, 4)``, enough for the reference's rule), and unused
  slots are masked, so the parameters keep their shapes.

RODE is not trained as a population (:class:`~c3f.meta.PopulationTrainer`): its policy keeps
the held role and the role clock between steps and its clustering rewrites the parameters' buffers.
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase

from c3f._checks import check, check_fields
from c3f.algorithms.common import Components, make_optimizer, set_value_estimator
from c3f.algorithms.qmix import QMIX, QMIXConfig
from c3f.envs.conventions import env_sizes
from c3f.modules.actors import EpsilonGreedyActor, GreedyActionSelector
from c3f.modules.rode import ROLE_SPACE_RULES, ActionModel, RODEAgents, RoleActionValues, RoleSelector
from c3f.objectives.rode import RODELoss, RODENetwork

__all__ = ["RODE", "RODEConfig"]


@dataclass(frozen=True)
class RODEConfig(QMIXConfig):
    """RODE's settings besides :class:`~c3f.algorithms.QMIXConfig`'s (both mixers take its mixer
    settings); defaults from ``rode.yaml``.

    Attributes:
        n_role_clusters: k of the k-means over the action representations (5).
        role_interval: c, steps between role choices (5).
        action_latent_dim: size of the action representations (20).
        state_latent_dim: width of the representation model (32).
        role_update_steps: env steps of the representation phase before the clustering (50,000).
        role_space_rule: ``"smac"`` (RODE's rule for SMAC's action layout, which the skirmish
            battles share) or ``"clusters"`` (every cluster a role, for other action sets).
        eps_anneal_steps: 70,000 (RODE's).
    """

    n_role_clusters: int = 5
    role_interval: int = 5
    action_latent_dim: int = 20
    state_latent_dim: int = 32
    role_update_steps: int = 50_000
    role_space_rule: str = "smac"
    eps_anneal_steps: int = 70_000

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(
            self, "positive_int", "n_role_clusters", "role_interval", "action_latent_dim", "state_latent_dim"
        )
        check_fields(self, "positive_int", "role_update_steps")
        check(
            "role_space_rule",
            self.role_space_rule,
            self.role_space_rule in ROLE_SPACE_RULES,
            f"one of {ROLE_SPACE_RULES}",
        )


class RODE(QMIX):
    """RODE: see the module docstring. Parameter groups: ``encoder`` (both GRUs), ``utility`` (the
    role heads and the role selector), ``mixer`` (both mixers), ``roles`` (the representation
    model and the roles' buffers).

    Examples:
        >>> from c3f.envs import make_task
        >>> parts = RODE(RODEConfig(hidden_size=8)).build(make_task("skirmish", "2s3z_vs_2s3z").make_env())
        >>> sorted(parts.loss.parameter_groups())
        ['encoder', 'mixer', 'roles', 'utility']
    """

    name = "rode"
    config_class = RODEConfig
    network_fields = (*QMIX.network_fields, "n_role_clusters", "action_latent_dim", "state_latent_dim")
    supports_population = False
    config: RODEConfig

    def build(self, env: EnvBase) -> Components:
        cfg = self.config
        obs_size, n_actions, n_agents, has_mask = env_sizes(env)
        mask_key = ("agents", "action_mask") if has_mask else None
        agents = RODEAgents(
            obs_size,
            n_actions,
            hidden_size=cfg.hidden_size,
            last_action=cfg.last_action,
            max_roles=max(cfg.n_role_clusters, 4),
            action_latent_dim=cfg.action_latent_dim,
        )
        network = RODENetwork(
            agents,
            self._mixer(env, n_agents),
            self._mixer(env, n_agents),
            ActionModel(
                obs_size,
                n_actions,
                n_agents,
                action_latent_dim=cfg.action_latent_dim,
                state_latent_dim=cfg.state_latent_dim,
            ),
        )
        loss = RODELoss(
            network,
            role_interval=cfg.role_interval,
            n_role_clusters=cfg.n_role_clusters,
            role_space_rule=cfg.role_space_rule,
            role_update_steps=cfg.role_update_steps,
            gamma=cfg.gamma,
        )
        set_value_estimator(loss, cfg)
        role_selector = RoleSelector(cfg.role_interval, agents.role_active.new_zeros(()))
        acting = TensorDictSequential(agents, role_selector, RoleActionValues(agents, mask_key))
        actor = EpsilonGreedyActor(
            acting,
            GreedyActionSelector(action_mask_key=("agents", "role_action_mask")),
            n_actions,
            action_spec=env.full_action_spec,
            eps_init=cfg.eps_start,
            eps_end=cfg.eps_end,
            annealing_num_steps=cfg.eps_anneal_steps,
            action_mask_key=mask_key,  # exploration draws among all available actions, as RODE's
        )
        role_selector.eps = actor.egreedy.eps  # one schedule for roles and actions (the same tensor)
        return Components(
            policy=actor,
            loss=loss,
            optimizer=make_optimizer(cfg, loss),
            exploration=actor.egreedy,
            env_transforms=actor.env_transforms(n_agents),
            recurrent_keys=agents.hidden_keys,
            on_frames=loss.update_roles,
        )
