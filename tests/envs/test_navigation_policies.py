"""Tests of the navigation reference policies (stop, random, greedy assignment) and reference returns."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from c3f.envs import make_task
from c3f.envs.navigation import (
    ACTION_NAMES,
    BoxObstacle,
    Crash,
    GreedyAssignmentPolicy,
    NavigationConfig,
    NavigationEnv,
    NavigationParallelEnv,
    NearestTargetPolicy,
    RandomPolicy,
    StopPolicy,
    reference_returns,
)
from c3f.envs.navigation.policies import greedy_assignment_actions, rollout_episode
from c3f.envs.navigation.tasks import TASKS

# Action indices by meaning, from the names the config documents (north = +y, east = +x).
STOP, NORTH, SOUTH, WEST, EAST = (ACTION_NAMES.index(a) for a in ("noop", "up", "down", "left", "right"))


def one_robot(heading: float = 0.0, **overrides) -> NavigationConfig:
    """One TurtleBot3 at the origin of an empty 6 m arena, one target."""
    fields = dict(
        robot_types=("turtlebot3",),
        start_positions=((0.0, 0.0),),
        start_headings=(heading,),
        n_targets=1,
    )
    fields.update(overrides)
    return NavigationConfig(**fields)


def env_with_targets(config: NavigationConfig, targets) -> tuple[NavigationEnv, TensorDict]:
    """A TorchRL env of ``len(targets)`` worlds, world ``b`` reset with the targets ``targets[b]``."""
    targets = torch.tensor(targets, dtype=torch.float64)
    env = NavigationEnv(config, batch_size=[len(targets)], seed=0)
    return env, env.reset(TensorDict({"target_positions": targets}, [len(targets)]))


def actions_of(policy, td) -> list[list[int]]:
    return policy(td.clone())["agents", "action"].tolist()


# -- greedy assignment: hand-computed cases ----------------------------------------------------------
def test_scripted_heads_for_a_lone_target_along_the_axis_it_lies_on():
    # Facing east, the robot must turn to whichever heading the target lies on.
    cfg = one_robot(heading=0.0)
    env, td = env_with_targets(cfg, [[[1.5, 0.0]], [[-1.5, 0.0]], [[0.0, 1.5]], [[0.0, -1.5]]])
    assert actions_of(GreedyAssignmentPolicy(cfg), td) == [[EAST], [WEST], [NORTH], [SOUTH]]


def test_scripted_action_moves_the_robot_towards_its_target():
    # The physics oracle: the chosen action must take the robot closer (x grows for "east").
    cfg = one_robot(heading=0.0)
    env, td = env_with_targets(cfg, [[[1.5, 0.0]], [[-1.5, 0.0]]])
    policy = GreedyAssignmentPolicy(cfg)
    for _ in range(3):
        td = step_mdp(env.step(policy(td)))
    x = env.core.positions[:, 0, 0]
    assert x[0] > 0.4 and x[1] < -0.2  # the second robot had to turn round first


def test_scripted_keeps_the_heading_it_faces_while_that_still_gains():
    # Target at (1.0, 0.5): the larger offset is east, but a robot facing north keeps north
    # (0.5 m to gain > deadband); facing east it goes east. Once north gains nothing, east.
    target = [[[1.0, 0.5]]]
    assert actions_of(
        GreedyAssignmentPolicy(one_robot(math.pi / 2)), env_with_targets(one_robot(math.pi / 2), target)[1]
    ) == [[NORTH]]
    assert actions_of(
        GreedyAssignmentPolicy(one_robot(0.0)), env_with_targets(one_robot(0.0), target)[1]
    ) == [[EAST]]
    cfg = one_robot(math.pi / 2)
    assert actions_of(GreedyAssignmentPolicy(cfg), env_with_targets(cfg, [[[1.0, 0.05]]])[1]) == [[EAST]]


def test_scripted_stops_within_its_arrive_radius():
    cfg = one_robot()
    _, td = env_with_targets(cfg, [[[0.08, 0.0]], [[0.15, 0.0]]])
    # Default: half of cover_radius = 0.2, for the policy and for the bare core.
    assert actions_of(GreedyAssignmentPolicy(cfg), td) == [[STOP], [EAST]]
    assert greedy_assignment_actions(td["state"].numpy(), cfg).tolist() == [[STOP], [EAST]]
    assert actions_of(GreedyAssignmentPolicy(cfg, arrive_radius=0.2), td) == [[STOP], [STOP]]


def test_scripted_matches_the_closest_pair_first():
    # Robots A (0, 0) and B (1.5, 0); targets P (1.0, 0) and Q (0, 1.2). Distances: A-P 1.0,
    # A-Q 1.2, B-P 0.5, B-Q 1.92. Closest pair B-P first, so A gets Q: A north, B west (both
    # nearest-target choices would be P).
    robots = ((0.0, 0.0), (1.5, 0.0))
    targets = [[[1.0, 0.0], [0.0, 1.2]]]
    for order in ((0, 1), (1, 0)):  # the slot order does not change who goes where
        cfg = NavigationConfig(
            robot_types=("turtlebot3", "epuck"),
            start_positions=tuple(robots[i] for i in order),
            start_headings=(0.0, 0.0),
            n_targets=2,
        )
        expected = {0: NORTH, 1: WEST}
        assert actions_of(GreedyAssignmentPolicy(cfg), env_with_targets(cfg, targets)[1]) == [
            [expected[i] for i in order]
        ]


def test_nearest_target_team_does_not_split_a_shared_nearest_target():
    # The case above: P is the nearest target of both A (1.0 vs 1.2) and B (0.5 vs 1.92), so the
    # uncoordinated team sends both to P: A east, B west -- where the matching sent A north.
    cfg = NavigationConfig(
        robot_types=("turtlebot3", "epuck"),
        start_positions=((0.0, 0.0), (1.5, 0.0)),
        start_headings=(0.0, 0.0),
        n_targets=2,
    )
    td = env_with_targets(cfg, [[[1.0, 0.0], [0.0, 1.2]]])[1]
    assert actions_of(NearestTargetPolicy(cfg), td) == [[EAST, WEST]]
    assert actions_of(GreedyAssignmentPolicy(cfg), td) == [[NORTH, WEST]]
    # Two robots with different nearest targets: nothing to coordinate, the two teams agree.
    td = env_with_targets(cfg, [[[0.0, 1.2], [1.5, -1.0]]])[1]
    assert actions_of(NearestTargetPolicy(cfg), td) == actions_of(GreedyAssignmentPolicy(cfg), td)
    with pytest.raises(
        ValueError, match=r"assignment='hungarian'; expected one of \('matching', 'nearest'\)"
    ):
        greedy_assignment_actions(td["state"].numpy(), cfg, assignment="hungarian")


def test_scripted_stays_on_a_covered_target():
    # Eq. (6) charges the distance to covered targets too: a robot on its (covered) target stays
    # there rather than leave for the uncovered one.
    cfg = one_robot(n_targets=2)
    env, td = env_with_targets(cfg, [[[0.05, 0.0], [1.5, 0.0]]])
    assert td["targets_covered"].item() == 1
    assert actions_of(GreedyAssignmentPolicy(cfg), td) == [[STOP]]


def test_scripted_drives_around_an_obstacle_to_a_target_behind_it():
    # A box straight between the robot and its target: it detours (right-hand side, east first),
    # reaches the target and never touches the box.
    cfg = one_robot(
        heading=math.pi / 2,
        start_positions=((0.0, -1.5),),
        obstacles=(BoxObstacle(center=(0.0, 0.0), size=(1.0, 0.4)),),
    )
    env, td = env_with_targets(cfg, [[[0.0, 1.2]]])
    policy = GreedyAssignmentPolicy(cfg)
    xs = []
    for _ in range(40):
        td = env.step(policy(td))
        xs.append(env.core.positions[0, 0, 0])
        td = step_mdp(td)
    assert td["targets_covered"].item() == 1
    assert td["episode_collisions"].item() == 0
    assert max(xs) > 0.5  # passed the box (half-width 0.5) on its east side


def test_scripted_core_ignores_empty_slots():
    # Robots A (-2, 0) and B (2, 0), facing north; targets P (0.3, 0) and Q (-2, 2.6). Step 1: B-P
    # (1.7 m) is the closest pair, so A heads north for Q. B crashes at the end of step 1 and is
    # not replaced; its state block is zeros (a ghost at the origin, 0.3 m from P). From then on
    # B must stop, from the state alone (no mask given to the core), and A, alone, takes the
    # closer P (2.31 m vs 2.43 m): east.
    cfg = NavigationConfig(
        robot_types=("turtlebot3", "epuck"),
        start_positions=((-2.0, 0.0), (2.0, 0.0)),
        n_targets=2,
        crashes=(Crash(step=1, slot=1, substitute=None),),
    )
    env, td = env_with_targets(cfg, [[[0.3, 0.0], [-2.0, 2.6]]])
    policy = GreedyAssignmentPolicy(cfg)
    assert actions_of(policy, td) == [[NORTH, WEST]]
    td = step_mdp(env.step(policy(td)))
    assert td["agents", "alive"].tolist() == [[True, False]]
    assert greedy_assignment_actions(td["state"].numpy(), cfg).tolist() == [[EAST, STOP]]
    for _ in range(3):  # the env accepts the policy's actions for the empty slot
        td = step_mdp(env.step(policy(td)))


def test_scripted_rollout_covers_most_targets_of_task_i_and_stop_covers_few():
    cfg = TASKS["I"]
    scripted = rollout_episode(NavigationEnv(cfg, batch_size=[4], seed=0), GreedyAssignmentPolicy(cfg))
    stop = rollout_episode(NavigationEnv(cfg, batch_size=[4], seed=0), StopPolicy(cfg))
    assert scripted["covered"].mean() > 0.6
    assert stop["covered"].mean() < 0.2
    assert (scripted["return"] > stop["return"]).all()
    assert scripted["collisions"].mean() < 10  # it avoids walls, obstacles and teammates


# -- stop and random -----------------------------------------------------------------------------
def test_stop_policy_keeps_every_robot_at_its_start():
    cfg = TASKS["I"]
    env = NavigationEnv(cfg, batch_size=[2], seed=0)
    td = env.rollout(5, StopPolicy(cfg))
    assert (td["agents", "action"] == 0).all()
    layout = cfg.state_layout()
    robots = td["next", "state"][..., layout["robots"]].reshape(2, 5, cfg.max_robots, 9)[:, :, : cfg.n_robots]
    start = torch.tensor(cfg.start_positions, dtype=torch.float32)
    torch.testing.assert_close(robots[..., 3:5], start.expand_as(robots[..., 3:5]), atol=1e-6, rtol=0)


def test_random_policy_is_uniform_over_the_available_actions():
    cfg = TASKS["I"]
    policy = RandomPolicy(cfg, seed=0)
    mask = torch.zeros(4000, 5, 5, dtype=torch.bool)
    mask[:, :, 0] = True
    mask[:, 0, [2, 4]] = True  # slot 0: {0, 2, 4}
    mask[:, 1, 1:] = True  # slot 1: {0, 1, 2, 3, 4}; slots 2-4: {0}
    action = policy.actions(torch.zeros(4000, cfg.state_dim), mask)
    assert mask.gather(-1, action[..., None]).all()
    frequency = torch.bincount(action[:, 0], minlength=5) / 4000
    torch.testing.assert_close(frequency, torch.tensor([1 / 3, 0, 1 / 3, 0, 1 / 3]), atol=0.03, rtol=0)
    frequency = torch.bincount(action[:, 1], minlength=5) / 4000
    torch.testing.assert_close(frequency, torch.full((5,), 0.2), atol=0.03, rtol=0)
    assert (action[:, 2:] == 0).all()


def test_random_policy_is_deterministic_per_seed():
    cfg = TASKS["I"]

    def run(seed: int) -> torch.Tensor:
        return NavigationEnv(cfg, batch_size=[3], seed=0).rollout(4, RandomPolicy(cfg, seed=seed))[
            "agents", "action"
        ]

    assert torch.equal(run(0), run(0))
    assert not torch.equal(run(0), run(1))


def test_random_policy_respects_the_env_mask_of_empty_slots():
    cfg = dataclasses.replace(TASKS["I"], crashes=(Crash(step=1, slot=3, substitute=None),))
    td = NavigationEnv(cfg, batch_size=[4], seed=0).rollout(
        6, RandomPolicy(cfg, seed=0)
    )  # raises on a masked action
    assert (td["agents", "action"][:, 1:, 3] == 0).all()
    assert (td["agents", "action"][:, :, [0, 1, 2, 4]] != 0).any()


# -- one core, two front-ends ---------------------------------------------------------------------
def pettingzoo_episode(cfg: NavigationConfig, policy, seed: int, steps: int) -> list[list[int]]:
    """The per-step actions in slot order of ``policy`` in one PettingZoo world."""
    env = NavigationParallelEnv(cfg, seed=seed)
    obs, infos = env.reset()
    out = []
    for _ in range(steps):
        actions = policy.pettingzoo_actions(env.state(), obs, infos)
        slots = [0] * cfg.n_robots
        for agent in env.agents:
            slots[infos[agent]["slot"]] = actions[agent]
        out.append(slots)
        obs, _, _, _, infos = env.step(actions)
    return out


# A crash with a substitute (a fresh PettingZoo id) and one without (an empty slot).
CRASHING = dataclasses.replace(
    TASKS["I"], crashes=(Crash(step=3, slot=2, substitute="other"), Crash(step=5, slot=0, substitute=None))
)


def test_scripted_torchrl_batch_equals_pettingzoo_worlds():
    steps = 8
    td = NavigationEnv(CRASHING, batch_size=[3], seed=5).rollout(steps, GreedyAssignmentPolicy(CRASHING))
    for world in range(3):
        expected = td["agents", "action"][world].tolist()
        assert pettingzoo_episode(CRASHING, GreedyAssignmentPolicy(CRASHING), 5 + world, steps) == expected
    assert (td["agents", "action"][:, 5:, 0] == 0).all()


def test_random_unbatched_torchrl_equals_pettingzoo():
    steps = 8
    td = NavigationEnv(CRASHING, seed=2).rollout(steps, RandomPolicy(CRASHING, seed=7))
    assert td["agents", "action"].shape == (steps, 5)
    expected = td["agents", "action"].tolist()
    assert pettingzoo_episode(CRASHING, RandomPolicy(CRASHING, seed=7), 2, steps) == expected


def test_pettingzoo_actions_give_crashed_and_spare_ids_stop():
    env = NavigationParallelEnv(CRASHING, seed=0)
    obs, infos = env.reset()
    policy = GreedyAssignmentPolicy(CRASHING)
    actions = policy.pettingzoo_actions(env.state(), obs, infos)
    assert actions["robot_5"] == STOP  # a spare (slot -1)
    for _ in range(3):
        obs, _, terminated, _, infos = env.step(policy.pettingzoo_actions(env.state(), obs, infos))
    assert terminated["robot_2"] and "robot_5" in env.agents  # robot_2 crashed, robot_5 took slot 2
    actions = policy.pettingzoo_actions(env.state(), obs, infos)
    assert actions["robot_2"] == STOP
    with pytest.raises(ValueError, match="infos has no 'slot' for agent 'robot_0'"):
        policy.pettingzoo_actions(env.state(), obs, {})


def test_policies_check_their_inputs():
    cfg = TASKS["I"]
    td = NavigationEnv(cfg, batch_size=[2], seed=0).reset()
    with pytest.raises(ValueError, match=r"state has shape \(2, 104\); expected \(2, 105\)"):
        StopPolicy(cfg)(td.set("state", td["state"][:, :-1]))
    with pytest.raises(ValueError, match="config=.* is not a NavigationConfig"):
        StopPolicy("I")
    with pytest.raises(ValueError, match="seed=1.5 is not an int"):
        RandomPolicy(cfg, seed=1.5)
    with pytest.raises(ValueError, match="arrive_radius=-1 is invalid"):
        GreedyAssignmentPolicy(cfg, arrive_radius=-1)


# -- reference returns ------------------------------------------------------------------------------
def test_reference_returns_are_deterministic_and_ordered():
    a = reference_returns(make_task("navigation", "I"), episodes=3, seed=4)
    b = reference_returns(TASKS["I"], episodes=3, seed=4)
    assert dict(a) == dict(b) and set(a) == {"stop", "random", "scripted", "nearest"}
    for name in a:
        np.testing.assert_array_equal(a.returns[name], b.returns[name])
        np.testing.assert_array_equal(a.covered[name], b.covered[name])
        assert a[name] == pytest.approx(a.returns[name].mean())
        assert a.returns[name].shape == (3,)
    assert a.task == "I" and a["scripted"] > a["stop"]
    # The stop policy's return is eq. (6) at the start poses, the same every step:
    # (R0 - sum_j min_i dist(i, j) [cm]) / N_max per step, times N_max steps.
    core = NavigationEnv(TASKS["I"], batch_size=[3], seed=4).core
    start = np.array(TASKS["I"].start_positions)
    nearest = np.linalg.norm(core.targets[:, None] - start[None, :, None], axis=-1).min(axis=1).sum(axis=1)
    np.testing.assert_allclose(a.returns["stop"], 5000.0 - 100 * nearest, rtol=1e-5)
    c = reference_returns("I", episodes=3, seed=5)
    assert not np.array_equal(a.returns["scripted"], c.returns["scripted"])
    # With one robot there is nothing to assign: the nearest-target team is the scripted team.
    one = reference_returns("1x1", episodes=3, seed=4)
    np.testing.assert_array_equal(one.returns["nearest"], one.returns["scripted"])
    assert not np.array_equal(a.returns["nearest"], a.returns["scripted"])


def test_reference_returns_check_their_inputs():
    with pytest.raises(ValueError, match="episodes=0 is invalid"):
        reference_returns("I", episodes=0)
    with pytest.raises(ValueError, match="task_or_config='IX' is not a navigation task"):
        reference_returns("IX")
    with pytest.raises(ValueError, match="is a 'matrix' task; expected a navigation task"):
        reference_returns(make_task("matrix", "climbing"))
