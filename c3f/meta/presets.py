"""The DCG settings chosen for the navigation family, in one place for every recipe.

:func:`navigation_dcg_config` is what ``examples/learning_study.py`` measured and what
``examples/c3f_navigation.py`` trains with (its quick and ``--paper`` configurations only change
the budgets and the network size). Why each value, with the experiment that chose it, is in
``docs/learning.md``.
"""

from __future__ import annotations

from typing import Any

from c3f.meta.training import DCGConfig

__all__ = ["navigation_dcg_config"]


def navigation_dcg_config(task_config: Any, **overrides: Any) -> DCGConfig:
    """The chosen DCG settings for a navigation task (``task_config``: its ``NavigationConfig``).

    * Learning signal: potential-based shaping with ``k = 1 / (1 - gamma)`` on the env's
      ``potential`` (the distance part of eq. (6)'s per-step reward), so the distance part of the
      signal is each step's progress towards the targets; minus eq. (6)'s constant ``R_0 / N_max``;
      times 0.1. The recorded returns stay eq. (6)'s.
    * Budget use: 10 episodes per poll (one batched env of 10 worlds), 4 gradient steps per episode
      on batches of 16 episodes, Polyak target updates (tau 0.01) after every gradient step, Adam.
    * Exploration: epsilon 1 -> 0.05 over 5,000 env steps (50 one-world episodes of 100 steps).

    ``overrides`` replace any :class:`~c3f.meta.DCGConfig` field (e.g. ``hidden_size``).

    Examples:
        >>> from c3f.envs.navigation import TASKS
        >>> cfg = navigation_dcg_config(TASKS["I"])
        >>> cfg.reward_loc, round(cfg.potential_shaping, 6)
        (-5.0, 100.0)
        >>> navigation_dcg_config(TASKS["I"], hidden_size=16).hidden_size
        16
    """
    gamma = overrides.get("gamma", DCGConfig.gamma)
    if not 0 <= gamma < 1:
        raise ValueError(
            f"gamma={gamma!r}; expected a discount in [0, 1) (the shaping scale is 1 / (1 - gamma))"
        )
    scale = overrides.get("reward_scale", 0.1)
    chosen: dict[str, Any] = dict(
        gamma=gamma,
        reward_scale=scale,
        reward_loc=-scale * task_config.reward_base / task_config.max_steps,
        potential_shaping=1.0 / (1.0 - gamma),
        optimizer="adam",
        lr=5e-4,
        episodes_per_poll=10,
        updates_per_episode=4,
        batch_episodes=16,
        buffer_episodes=500,
        target_update="polyak",
        polyak_tau=0.01,
        eps_anneal_steps=5_000,
    )
    chosen.update(overrides)
    return DCGConfig(**chosen)
