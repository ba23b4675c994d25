"""``greedy_episodes``: returns and last-step metrics of the batched greedy evaluation against one
greedy rollout per world (batched == unbatched)."""

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from c3f.algorithms import QMIX, QMIXConfig
from c3f.envs import make_task
from c3f.envs.conventions import episode_limit
from c3f.meta import greedy_episodes, greedy_returns


def test_batched_evaluation_equals_one_rollout_per_world():
    task = make_task("skirmish", "1s4z_vs_2s3z")
    algorithm = QMIX(QMIXConfig(hidden_size=8))
    torch.manual_seed(3)
    params = algorithm.build(task.make_env()).get_params()
    keys = [("next", "win"), ("next", "ally_hp_loss")]
    out = greedy_episodes(algorithm, params, task, worlds=3, seed=11, final_keys=keys)
    assert out["return"] == greedy_returns(algorithm, params, task, worlds=3, seed=11)
    for i in range(3):
        env = task.make_env()
        limit = episode_limit(env, task)
        parts = algorithm.build(env)
        parts.load_params(params, target=False)
        env = parts.acting_env(env, limit)
        env.set_seed(11 + i, static_seed=True)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(limit, parts.policy, break_when_any_done=True)
        assert abs(out["return"][i] - float(rollout["next", "reward"].sum())) < 1e-4
        for key in keys:
            assert abs(out[key][i] - float(rollout[key][-1].float().reshape(-1)[0])) < 1e-6, (i, key)
