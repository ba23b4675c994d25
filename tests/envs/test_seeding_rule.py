"""One seeding rule for both env families and both front-ends: ``make_env(seed=s)`` then
``reset()`` gives the world PettingZoo's ``reset(seed=s)`` gives, and a PettingZoo env built with
``seed=s`` gives it on its first ``reset()``."""

import numpy as np
import pytest

from c3f.envs import make_task
from c3f.envs.navigation.pettingzoo_env import NavigationParallelEnv
from c3f.envs.skirmish.pettingzoo_env import SkirmishParallelEnv

CASES = [
    ("navigation", "2x2", lambda task, **kw: NavigationParallelEnv(task.config, **kw)),
    ("skirmish", "2s3z_vs_2s3z", lambda task, **kw: SkirmishParallelEnv(task.config, **kw)),
]


@pytest.mark.parametrize(("family", "name", "parallel"), CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("seed", [0, 5, 123])
def test_first_world_after_seed_s_is_the_same_in_both_front_ends(family, name, parallel, seed):
    task = make_task(family, name)
    torchrl_obs = task.make_env(seed=seed).reset()["agents", "observation"].numpy()
    env = parallel(task)
    reseeded, _ = env.reset(seed=seed)
    constructed, _ = parallel(task, seed=seed).reset()
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(torchrl_obs[i], reseeded[agent]["observation"])
        np.testing.assert_array_equal(torchrl_obs[i], constructed[agent]["observation"])
    # and the next battle differs (the rule is about the first draw, not a frozen world)
    env = task.make_env(seed=seed)
    first, second = env.reset()["agents", "observation"], env.reset()["agents", "observation"]
    assert not np.array_equal(first.numpy(), second.numpy())
