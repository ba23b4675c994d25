"""Generated actions through both env families and both front-ends (TorchRL and PettingZoo).

A valid action (available, in range, an integer) steps the env and gives finite rewards and
observations; every corrupted one must raise ``ValueError`` / ``TypeError`` naming the actions,
and leave the env usable: the next valid step still works.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from bad_input_rules import EXAMPLES, expect_error_naming
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from c3f.envs import make_task
from c3f.envs.navigation import NavigationParallelEnv
from c3f.envs.skirmish import SkirmishParallelEnv

TASKS = {"navigation": "2x2", "skirmish": "2s3z_vs_2s3z"}
ACTION = ("agents", "action")
TORCHRL_CORRUPTIONS = ("float", "bool", "nan", "high", "negative", "shape", "missing", "unavailable")
PETTINGZOO_CORRUPTIONS = (
    "float",
    "nan",
    "string",
    "none",
    "list",
    "high",
    "negative",
    "unknown",
    "missing",
    "unavailable",
    "not_a_dict",
)
_ENVS: dict = {}


def _torchrl_env(family):
    if ("torchrl", family) not in _ENVS:
        _ENVS["torchrl", family] = make_task(family, TASKS[family]).make_env()
    return _ENVS["torchrl", family]


def _pettingzoo_env(family):
    if ("pettingzoo", family) not in _ENVS:
        task = make_task(family, TASKS[family])
        env = (
            NavigationParallelEnv(task.config)
            if family == "navigation"
            else SkirmishParallelEnv(TASKS[family])
        )
        _ENVS["pettingzoo", family] = env
    return _ENVS["pettingzoo", family]


def _valid_actions(mask: torch.Tensor, seed: int) -> torch.Tensor:
    """A random available action per agent (the mask has at least one per agent)."""
    scores = torch.rand(mask.shape, generator=torch.Generator().manual_seed(seed))
    return scores.masked_fill(~mask, -1.0).argmax(-1)


def _torchrl_case(td, corruption, n_actions, data):
    mask = td.get(("agents", "action_mask"))
    action = _valid_actions(mask, data.draw(st.integers(0, 2**31 - 1)))
    index = tuple(data.draw(st.integers(0, s - 1)) for s in action.shape)
    if corruption == "float":
        action = action.float()
    elif corruption == "bool":
        action = action.bool()
    elif corruption == "nan":
        action = action.float()
        action[index] = math.nan
    elif corruption in ("high", "negative"):
        action = action.clone()
        action[index] = (
            n_actions + data.draw(st.integers(0, 5))
            if corruption == "high"
            else -data.draw(st.integers(1, 5))
        )
    elif corruption == "shape":
        action = action.unsqueeze(-1).expand(*action.shape, data.draw(st.integers(2, 3)))
    elif corruption == "unavailable":
        unavailable = (~mask).nonzero()
        if len(unavailable) == 0:
            return None  # every action is available here (navigation): nothing to corrupt
        at = tuple(unavailable[data.draw(st.integers(0, len(unavailable) - 1))].tolist())
        action = action.clone()
        action[at[:-1]] = at[-1]
    step = td.clone()
    if corruption == "missing":
        step.get("agents").exclude("action", inplace=True)
    else:
        step.set(ACTION, action)  # the agents' batch is [N]: a trailing dim (shape) goes in too
    return step


@pytest.mark.parametrize("family", sorted(TASKS))
@pytest.mark.parametrize("corruption", [None, *TORCHRL_CORRUPTIONS])
@settings(
    max_examples=EXAMPLES // 10,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_torchrl_front_end_on_generated_actions(family, corruption, data):
    env = _torchrl_env(family)
    env.set_seed(data.draw(st.integers(0, 10_000)))
    td = env.reset()
    n_actions = int(td.get(("agents", "action_mask")).shape[-1])
    step = _torchrl_case(td, corruption, n_actions, data)
    if step is None:
        return
    if corruption is not None:
        expect_error_naming("action", lambda: env.step(step))
        step = _torchrl_case(td, None, n_actions, data)  # the env is still usable
    out = env.step(step)
    assert bool(torch.isfinite(out.get(("next", "reward"))).all())
    assert bool(torch.isfinite(out.get(("next", "agents", "observation"))).all())


def _pettingzoo_actions(env, family, corruption, data):
    rng = data.draw(st.integers(0, 2**31 - 1))
    obs = env._last_obs
    actions = {}
    for agent in env.agents:
        mask = torch.as_tensor(obs[agent]["action_mask"]).bool()
        actions[agent] = int(_valid_actions(mask.unsqueeze(0), rng)[0])
    n_actions = len(next(iter(obs.values()))["action_mask"])
    agent = data.draw(st.sampled_from(sorted(env.agents)))
    if corruption == "float":
        actions[agent] = float(actions[agent]) + 0.5
    elif corruption == "nan":
        actions[agent] = math.nan
    elif corruption == "string":
        actions[agent] = str(actions[agent])
    elif corruption == "none":
        actions[agent] = None
    elif corruption == "list":
        actions[agent] = [actions[agent]]
    elif corruption == "high":
        actions[agent] = n_actions + data.draw(st.integers(0, 5))
    elif corruption == "negative":
        actions[agent] = -data.draw(st.integers(1, 5))
    elif corruption == "unknown":
        actions["nobody"] = 0
    elif corruption == "missing":
        del actions[agent]
    elif corruption == "unavailable":
        mask = np.asarray(obs[agent]["action_mask"]).astype(bool)
        if mask.all():
            return None
        actions[agent] = int(data.draw(st.sampled_from(np.flatnonzero(~mask).tolist())))
    elif corruption == "not_a_dict":
        return data.draw(st.sampled_from([list(actions.values()), None, 3, "robot_0"]))
    elif corruption is None and data.draw(st.booleans()):
        actions[agent] = np.int64(actions[agent])  # numpy integers are integers
    return actions


@pytest.mark.parametrize("family", sorted(TASKS))
@pytest.mark.parametrize("corruption", [None, *PETTINGZOO_CORRUPTIONS])
@settings(max_examples=EXAMPLES // 10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_pettingzoo_front_end_on_generated_actions(family, corruption, data):
    env = _pettingzoo_env(family)
    obs, _ = env.reset(seed=data.draw(st.integers(0, 10_000)))
    env._last_obs = obs
    actions = _pettingzoo_actions(env, family, corruption, data)
    if actions is None and corruption != "not_a_dict":
        return
    if corruption is not None:
        expect_error_naming("actions", lambda: env.step(actions))
        actions = _pettingzoo_actions(env, family, None, data)
    obs, rewards, terminations, truncations, infos = env.step(actions)
    assert all(math.isfinite(r) for r in rewards.values())
    assert all(np.isfinite(o["observation"]).all() for o in obs.values())
