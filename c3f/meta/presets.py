"""The settings chosen for the navigation family, in one place for every recipe.

:func:`navigation_trainer_config` (the run: replay, budget use, learning signal) and
:func:`navigation_dcg_config` (DCG's optimiser and exploration) are what
``examples/learning_study.py`` measured and what ``examples/c3f_navigation.py`` trains with (its
quick and ``--paper`` configurations only change the budgets and the network size). The baselines
take the same trainer settings and the same :func:`navigation_q_learning_settings`. Why each value,
with the experiment that chose it, is in ``docs/learning.md``.

:func:`skirmish_trainer_config` and :func:`skirmish_q_learning_settings` are the skirmish
battles' (``examples/skirmish_learning_check.py`` and the Fig. 6 recipe
``examples/c3f_skirmish.py``): the learning settings of the TorchRL anchor of issue 12 carried
over to c3f's episode learners (``docs/skirmish.md``).
"""

from __future__ import annotations

from typing import Any

from c3f.algorithms.common import QLearningConfig
from c3f.algorithms.dcg import DCGConfig
from c3f.meta.training import TrainerConfig

__all__ = [
    "navigation_dcg_config",
    "navigation_q_learning_settings",
    "navigation_trainer_config",
    "skirmish_q_learning_settings",
    "skirmish_trainer_config",
]


def navigation_trainer_config(
    task_config: Any, gamma: float = QLearningConfig.gamma, **overrides: Any
) -> TrainerConfig:
    """The chosen trainer settings for a navigation task (``task_config``: its ``NavigationConfig``;
    ``gamma``: the algorithm's discount, which the shaping scale depends on).

    * Learning signal: potential-based shaping with ``k = 1 / (1 - gamma)`` on the env's
      ``potential`` (the distance part of eq. (6)'s per-step reward), so the distance part of the
      signal is each step's progress towards the targets; minus eq. (6)'s constant ``R_0 / N_max``;
      times 0.1. The recorded returns stay eq. (6)'s.
    * Budget use: 10 episodes per poll (one batched env of 10 worlds), 4 gradient steps per episode
      on batches of 16 episodes, Polyak target updates (tau 0.01) after every gradient step.

    ``overrides`` replace any :class:`~c3f.meta.TrainerConfig` field.

    Examples:
        >>> from c3f.envs.navigation import TASKS
        >>> cfg = navigation_trainer_config(TASKS["I"])
        >>> cfg.reward_loc, round(cfg.potential_shaping, 6)
        (-5.0, 100.0)
    """
    if not 0 <= gamma < 1:
        raise ValueError(
            f"gamma={gamma!r}; expected a discount in [0, 1) (the shaping scale is 1 / (1 - gamma))"
        )
    scale = overrides.get("reward_scale", 0.1)
    chosen: dict[str, Any] = dict(
        reward_scale=scale,
        reward_loc=-scale * task_config.reward_base / task_config.max_steps,
        potential_shaping=1.0 / (1.0 - gamma),
        episodes_per_poll=10,
        updates_per_episode=4,
        batch_episodes=16,
        buffer_episodes=500,
        target_update="polyak",
        polyak_tau=0.01,
    )
    chosen.update(overrides)
    return TrainerConfig(**chosen)


def navigation_q_learning_settings() -> dict[str, Any]:
    """The chosen :class:`~c3f.algorithms.QLearningConfig` fields of every value-based algorithm on
    navigation: Adam 5e-4, epsilon 1 -> 0.05 over 5,000 env steps (50 one-world episodes of 100 steps)."""
    return dict(optimizer="adam", lr=5e-4, eps_anneal_steps=5_000)


def navigation_dcg_config(**overrides: Any) -> DCGConfig:
    """DCG's chosen settings for navigation (:func:`navigation_q_learning_settings`); ``overrides``
    replace any :class:`~c3f.algorithms.DCGConfig` field (e.g. ``hidden_size``).

    Examples:
        >>> navigation_dcg_config(hidden_size=16).hidden_size, navigation_dcg_config().optimizer
        (16, 'adam')
    """
    return DCGConfig(**{**navigation_q_learning_settings(), **overrides})


def skirmish_trainer_config(**overrides: Any) -> TrainerConfig:
    """The trainer settings for the skirmish battles: the anchor's learning signal (the env's
    reward / 5) and target (Polyak, tau 0.005); 8 battles per poll (one batched env), four gradient
    steps per battle on batches of 8 whole battles from a replay of 2000. ``overrides`` replace any
    :class:`~c3f.meta.TrainerConfig` field.

    Four steps on 8 battles, not one on 32 (the same replay ratio, about 32 sampled transitions per
    collected one): with one step per battle, DCG and QMIX mostly never won within 1600 battles on
    2s3z_vs_2s3z, with four they reach the anchor's win rate at its frames
    (``docs/skirmish/learning_check_steps.md``). The anchor makes about three steps per battle.

    Examples:
        >>> cfg = skirmish_trainer_config()
        >>> cfg.reward_scale, cfg.polyak_tau, cfg.updates_per_episode, cfg.batch_episodes
        (0.2, 0.005, 4, 8)
        >>> skirmish_trainer_config(batch_episodes=32).batch_episodes
        32
    """
    chosen: dict[str, Any] = dict(
        reward_scale=0.2,
        episodes_per_poll=8,
        updates_per_episode=4,
        batch_episodes=8,
        buffer_episodes=2000,
        target_update="polyak",
        polyak_tau=0.005,
    )
    chosen.update(overrides)
    return TrainerConfig(**chosen)


def skirmish_q_learning_settings() -> dict[str, Any]:
    """The :class:`~c3f.algorithms.QLearningConfig` fields of every value-based algorithm on the
    skirmish battles: the anchor's Adam 5e-4 and epsilon 1 -> 0.05 over 50,000 env steps (pymarl's
    SMAC schedule)."""
    return dict(optimizer="adam", lr=5e-4, eps_anneal_steps=50_000)
