"""Tests of the navigation env's PettingZoo front-end."""

import dataclasses

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from torchrl.envs.utils import step_mdp

from c3f.envs.navigation import Crash, NavigationEnv, NavigationParallelEnv
from c3f.envs.navigation.tasks import TASKS

#: Task II with three scheduled crashes: slot 0 is replaced twice, slot 2 leaves for good.
CRASHES = dataclasses.replace(
    TASKS["II"], crashes=(Crash(3, 0, "epuck"), Crash(5, 0, "other"), Crash(4, 2, None))
)


@pytest.mark.parametrize("config", [TASKS["I"], TASKS["VIII"], CRASHES], ids=["I", "VIII", "crashes"])
def test_parallel_api_test(config):
    env = NavigationParallelEnv(config)
    # Only as many spare ids as the schedule uses, so that every possible agent finishes.
    assert len(env.possible_agents) == config.n_robots + (2 if config is CRASHES else 0)
    parallel_api_test(env, num_cycles=200)


@pytest.mark.parametrize("config", [TASKS["I"], CRASHES], ids=["I", "crashes"])
def test_parallel_seed_test(config):
    parallel_seed_test(lambda: NavigationParallelEnv(config))


def test_crashed_id_terminates_and_the_substitute_joins_in_the_same_step():
    env = NavigationParallelEnv(CRASHES)
    obs, infos = env.reset(seed=0)
    assert env.agents == [f"robot_{i}" for i in range(5)]
    assert [infos[a]["robot_type"] for a in env.agents] == [0, 0, 1, 1, 1]  # TYPE_NAMES indices
    history = []
    for _ in range(6):
        before = list(env.agents)
        out = env.step({a: 0 for a in env.agents})
        history.append((before, list(env.agents), out))
    # Step 3: robot_0 (slot 0, a TurtleBot3) crashes; robot_5, an e-puck, takes slot 0.
    before, after, (obs, rew, term, trunc, info) = history[2]
    assert "robot_0" in before and "robot_0" not in after and "robot_5" in after
    for d in (obs, rew, term, trunc, info):
        assert set(d) == set(before) | {"robot_5"}
    assert term["robot_0"] and not term["robot_5"] and not any(trunc.values())
    assert info["robot_0"]["crashed"] and info["robot_0"]["robot_type"] == 0
    assert info["robot_5"]["slot"] == 0 and info["robot_5"]["robot_type"] == 1 and rew["robot_5"] == 0.0
    assert obs["robot_0"]["action_mask"].tolist() == [1, 0, 0, 0, 0]
    assert obs["robot_5"]["observation"][:2].tolist() == [0.0, 1.0]  # e-puck one-hot
    # Step 4: robot_2 leaves without a substitute; step 5: robot_5 is replaced by robot_6 (TurtleBot3).
    assert history[3][1] == ["robot_5", "robot_1", "robot_3", "robot_4"]
    assert history[4][1] == ["robot_6", "robot_1", "robot_3", "robot_4"]
    assert history[4][2][4]["robot_6"]["robot_type"] == 0
    assert history[5][1] == history[4][1]


def test_truncation_ends_the_episode_after_max_steps():
    env = NavigationParallelEnv(TASKS["I"])
    env.reset(seed=1)
    steps = 0
    while env.agents:
        _, _, term, trunc, _ = env.step({a: 1 for a in env.agents})
        steps += 1
    assert steps == 100 and all(trunc.values()) and not any(term.values())


def test_same_seed_same_episode_and_reset_options():
    def episode(seed: int) -> list:
        env = NavigationParallelEnv(CRASHES)
        env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = []
        while env.agents:
            out.append(env.step({a: int(rng.integers(0, 5)) for a in env.agents}))
        return out

    a, b, c = episode(3), episode(3), episode(4)
    assert len(a) == len(b) == 100
    for x, y in zip(a, b, strict=True):
        obs_x, obs_y = x[0], y[0]
        assert obs_x.keys() == obs_y.keys()
        assert all(np.array_equal(obs_x[k]["observation"], obs_y[k]["observation"]) for k in obs_x)
        assert x[1:] == y[1:]
    assert a[0][1] != c[0][1]  # other targets, other rewards

    env = NavigationParallelEnv(TASKS["I"])
    targets = np.array([[1.0, 1.0]] * 5)
    obs, _ = env.reset(seed=0, options={"target_positions": targets, "unrelated": 1})
    np.testing.assert_allclose(env.core.targets[0], targets)


def test_both_front_ends_give_the_same_rollout():
    steps = 30
    actions = torch.randint(0, 5, (steps, 5), generator=torch.Generator().manual_seed(0))
    tr = NavigationEnv(CRASHES, seed=9)
    td = tr.reset()
    pz = NavigationParallelEnv(CRASHES)
    obs, infos = pz.reset(seed=9)
    compared = 0
    for t in range(steps):
        slot = {a: infos[a]["slot"] for a in pz.agents}
        assert sorted(slot.values()) == torch.nonzero(td["agents", "alive"]).flatten().tolist()
        for agent, s in slot.items():
            np.testing.assert_array_equal(obs[agent]["observation"], td["agents", "observation"][s].numpy())
            np.testing.assert_array_equal(obs[agent]["action_mask"], td["agents", "action_mask"][s].numpy())
        act = actions[t] * td["agents", "alive"]  # empty slots take the no-op
        td["agents", "action"] = act
        td = tr.step(td)
        obs, rew, term, trunc, infos = pz.step({a: int(act[s]) for a, s in slot.items()})
        assert np.array_equal(pz.state(), td["next", "state"].numpy())
        for agent in slot:  # the robots that acted get the team reward
            assert float(np.float32(rew[agent])) == td["next", "reward"].item()
        assert all(rew[a] == 0.0 for a in set(rew) - set(slot))  # newcomers
        assert [term[a] for a in slot] == td["next", "agents", "crashed"][list(slot.values())].tolist()
        td = step_mdp(td)
        compared += 1
    assert compared == steps
    assert td["episode_crashes"].item() == 3


@pytest.mark.parametrize(
    ("actions", "match"),
    [
        ({f"robot_{i}": 0 for i in range(4)}, r"actions lacks live agents \['robot_4'\]"),
        (
            {**{f"robot_{i}": 0 for i in range(5)}, "robot_9": 0},
            r"actions has ids \['robot_9'\] that are not agents of this env",
        ),
        (
            {**{f"robot_{i}": 0 for i in range(4)}, "robot_4": 5},
            r"actions has values outside \[0, 5\): 5 at \(env, slot\) \(0, 4\)",
        ),
        (
            {**{f"robot_{i}": 0 for i in range(4)}, "robot_4": 1.0},
            r"actions\['robot_4'\]=1.0 is not an integer",
        ),
    ],
)
def test_bad_actions_raise_value_errors(actions, match):
    env = NavigationParallelEnv(TASKS["I"])
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(actions)


def test_render_and_state():
    env = NavigationParallelEnv(TASKS["IV"], render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    assert env.state().shape == env.state_space.shape == (105,)
    assert NavigationParallelEnv(TASKS["IV"]).render() is None
    with pytest.raises(ValueError, match=r"render_mode='human' is not supported"):
        NavigationParallelEnv(TASKS["IV"], render_mode="human")


# torchrl 0.14.1 warns on every construction; the pyproject allow-list has the wrapper's other message.
@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested using version:UserWarning")
def test_torchrl_pettingzoo_wrapper_handles_the_spare_ids():
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    config = dataclasses.replace(TASKS["II"], crashes=(Crash(2, 0, "epuck"),))
    env = PettingZooWrapper(
        NavigationParallelEnv(config), use_mask=True, done_on_any=False, return_state=True, seed=0
    )
    assert env.group_map == {"robot": [f"robot_{i}" for i in range(6)]}
    check_env_specs(env)
    rollout = env.rollout(4)
    mask = rollout["next", "robot", "mask"]
    assert mask.tolist() == [[True] * 5 + [False]] + [[False] + [True] * 5] * 3
    assert not rollout["next", "done"].any()
