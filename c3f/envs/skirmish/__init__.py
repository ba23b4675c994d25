"""Batched SMAC-like skirmish battles (stalkers and zealots vs a built-in AI) in pure torch.

* :mod:`~c3f.envs.skirmish.core` -- :class:`SkirmishCore`, every rule, vectorised over ``[B, units]``;
* :mod:`~c3f.envs.skirmish.torchrl_env` -- :class:`SkirmishEnv`, the TorchRL ``EnvBase`` front-end;
* :mod:`~c3f.envs.skirmish.pettingzoo_env` -- :class:`SkirmishParallelEnv`, the PettingZoo front-end;
* :mod:`~c3f.envs.skirmish.scenario` -- :class:`SkirmishScenario`, the task config;
* :mod:`~c3f.envs.skirmish.tasks` -- the registry hooks (family ``"skirmish"``);
* :mod:`~c3f.envs.skirmish.units` -- unit stats and rule constants;
* :mod:`~c3f.envs.skirmish.render` -- :func:`render_battle`, an RGB picture.

Examples:
    >>> from c3f.envs import make_task
    >>> env = make_task("skirmish", "2s3z_vs_2s3z").make_env(batch_size=[8])
    >>> env.rollout(5)["next", "reward"].shape
    torch.Size([8, 5, 1])
"""

from c3f.envs.skirmish.core import SkirmishCore
from c3f.envs.skirmish.pettingzoo_env import SkirmishParallelEnv
from c3f.envs.skirmish.render import render_battle
from c3f.envs.skirmish.scenario import SkirmishScenario
from c3f.envs.skirmish.torchrl_env import SkirmishEnv
from c3f.envs.skirmish.units import STEP_SECONDS, UNIT_TYPES

__all__ = [
    "STEP_SECONDS",
    "UNIT_TYPES",
    "SkirmishCore",
    "SkirmishEnv",
    "SkirmishParallelEnv",
    "SkirmishScenario",
    "render_battle",
]
