"""Tests of the navigation env: configs and tasks, the simulator core, the TorchRL front-end."""

import dataclasses
import math
import pickle

import numpy as np
import pymunk
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ActionMask, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from c3f.envs import make_task, task_sequence
from c3f.envs.navigation import (
    EPUCK,
    ROBOT_TYPES,
    TURTLEBOT3,
    BoxObstacle,
    CircleObstacle,
    Crash,
    NavigationConfig,
    NavigationCore,
    NavigationEnv,
    NavigationParallelEnv,
    plot_rollout,
)
from c3f.envs.navigation.tasks import SEQUENCES, TASKS, WORLD, substitute

TYPES = ("turtlebot3", "epuck")


def head_on(**overrides) -> NavigationConfig:
    """Two TurtleBot3s 2 m apart on the x axis, facing each other, in an empty 6 m arena."""
    fields = dict(
        robot_types=("turtlebot3", "turtlebot3"),
        start_positions=((-1.0, 0.0), (1.0, 0.0)),
        start_headings=(0.0, math.pi),
        n_targets=1,
    )
    fields.update(overrides)
    return NavigationConfig(**fields)


def random_actions(steps: int, batch: int, n: int, seed: int = 0) -> torch.Tensor:
    return torch.randint(0, 5, (steps, batch, n), generator=torch.Generator().manual_seed(seed))


def run(env: NavigationEnv, actions: torch.Tensor) -> list[TensorDict]:
    """Steps ``env`` (no auto-reset) through ``actions [T, *B, N]``; returns the T step outputs."""
    td = env.reset()
    out = []
    for a in actions:
        td["agents", "action"] = a
        td = env.step(td)
        out.append(td["next"].clone())
        td = step_mdp(td)
    return out


# -- configs and tasks -----------------------------------------------------------------------------
def test_table_one_tasks_and_sequences():
    counts = {name: (cfg.robot_types.count("turtlebot3"), cfg.robot_types.count("epuck"), cfg.n_targets)
              for name, cfg in TASKS.items()}  # fmt: skip
    assert counts == {
        "I": (1, 4, 5), "II": (2, 3, 5), "III": (3, 2, 5), "IV": (4, 1, 5),
        "V": (1, 7, 8), "VI": (3, 5, 8), "VII": (5, 3, 8), "VIII": (7, 1, 8),
        "1x1": (1, 0, 1), "1x2": (1, 0, 2), "2x1": (2, 0, 1), "2x2": (2, 0, 2),  # the diagnostic tasks
    }  # fmt: skip
    assert SEQUENCES == {
        1: (("I", "II", "III"), "IV"),
        2: (("I", "III", "IV"), "II"),
        3: (("V", "VI", "VII"), "VIII"),
        4: (("V", "VII", "VIII"), "VI"),
    }
    # One observation / state size for the whole family; only N differs.
    assert {(c.obs_dim, c.state_dim, c.n_actions) for c in TASKS.values()} == {(83, 105, 5)}
    assert all(c.obstacles == WORLD for c in TASKS.values())
    assert all(
        c.max_steps == 100 and c.reward_base == 5000 and c.collision_penalty == 200 for c in TASKS.values()
    )


def test_registry_builds_every_task_and_tasks_pickle():
    seq = task_sequence("navigation", 3, batch_size=[2])
    assert [t.name for t in seq.train_tasks] == ["V", "VI", "VII"] and seq.test_task.name == "VIII"
    env = seq.test_task.make_env(seed=0)
    assert env.batch_size == (2,) and env.n_agents == 8
    assert pickle.loads(pickle.dumps(seq)) == seq
    for name in TASKS:
        assert make_task("navigation", name).config is TASKS[name]
        assert pickle.loads(pickle.dumps(TASKS[name])) == TASKS[name]


def test_substitute_derives_the_meta_test_tasks():
    # Sequence 1 tests on IV = III with its first e-puck turned into a TurtleBot3; sequence 2 on
    # II = III with its last TurtleBot3 turned into an e-puck.
    assert substitute(TASKS["III"], 3, "turtlebot3") == TASKS["IV"]
    assert substitute(TASKS["III"], 2, "epuck") == TASKS["II"]
    derived = substitute(TASKS["I"], 0, "epuck")
    assert derived.robot_types == ("epuck",) * 5
    assert derived.start_positions == TASKS["I"].start_positions and derived.obstacles == TASKS["I"].obstacles
    with pytest.raises(ValueError, match=r"slot=-1; expected an int in \[0, 5\)"):
        substitute(TASKS["I"], -1, "epuck")
    with pytest.raises(ValueError, match=r"new_type='roomba'; expected one of"):
        substitute(TASKS["I"], 0, "roomba")
    # A TurtleBot3 does not fit where two e-pucks stand close together.
    tight = NavigationConfig(robot_types=("epuck", "epuck"), start_positions=((0.0, 0.0), (0.1, 0.0)))
    with pytest.raises(ValueError, match=r"start_positions\[1\]=\(0.1, 0.0\) overlaps start_positions\[0\]"):
        substitute(tight, 1, "turtlebot3")


def test_robot_specs_from_the_reference():
    assert (TURTLEBOT3.radius, TURTLEBOT3.v_max, TURTLEBOT3.omega_max, TURTLEBOT3.sensor_range) == (
        0.105,
        0.22,
        2.84,
        3.5,
    )
    assert EPUCK.radius == 0.037 and EPUCK.omega_max == 4.95 and EPUCK.v_max == pytest.approx(0.12874)
    assert EPUCK.sensor_range < 0.2 < TURTLEBOT3.sensor_range


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        (
            {"robot_types": (), "start_positions": ()},
            r"robot_types=\(\) is empty; expected at least one robot",
        ),
        (
            {"robot_types": ("epuck", "roomba")},
            r"robot_types\[1\]='roomba' is not a robot type; expected one of \['epuck', 'turtlebot3'\]",
        ),
        (
            {"start_positions": ((0.0, 0.0), (0.1, 0.0))},
            r"start_positions\[1\]=\(0.1, 0.0\) overlaps start_positions\[0\]=\(0.0, 0.0\): centre distance 0.1 m < 0.142 m",
        ),
        (
            {"start_positions": ((5.0, 0.0), (0.0, 0.0))},
            r"start_positions\[0\]=\(5.0, 0.0\) lies outside the arena: expected \|x\| <= 2.895",
        ),
        (
            {"start_positions": ((0.0, 2.99), (0.0, 0.0))},
            r"start_positions\[0\]=\(0.0, 2.99\) lies outside the arena",
        ),
        (
            {"obstacles": (CircleObstacle((0.35, 0.0), 0.3),)},
            r"start_positions\[0\]=\(0.0, 0.0\) overlaps obstacles\[0\]=CircleObstacle",
        ),
        (
            {"obstacles": (BoxObstacle((1.0, 0.0), (0.5, 0.5)),)},
            r"start_positions\[1\]=\(1.0, 0.0\) overlaps obstacles\[0\]=BoxObstacle",
        ),
        ({"start_positions": ((0.0, 0.0),)}, r"start_positions has 1 entries; expected 2"),
        ({"n_targets": 0}, r"n_targets=0 is invalid; expected an int >= 1"),
        ({"n_targets": 9}, r"n_targets=9 exceeds max_targets=8"),
        ({"max_robots": 1}, r"max_robots=1 is smaller than the team; expected an int >= 2"),
        ({"distance_unit": "km"}, r"distance_unit='km' is not a unit; expected one of \['m', 'cm', 'mm'\]"),
        (
            {"crashes": (Crash(step=1, slot=2),)},
            r"crashes\[0\].slot=2 is invalid; expected an int in \[0, 2\)",
        ),
        (
            {"crashes": (Crash(step=0, slot=0),)},
            r"crashes\[0\].step=0 is invalid; expected an int in \[1, 100\]",
        ),
        ({"crashes": (Crash(1, 0, "roomba"),)}, r"crashes\[0\].substitute='roomba' is not a substitute"),
        ({"crash_rate": 1.5}, r"crash_rate=1.5 is invalid; expected a probability in \[0, 1\]"),
        ({"arena_size": (0.0, 5.0)}, r"arena_size=\(0.0, 5.0\) is not positive"),
        ({"substeps": 0}, r"substeps=0 is invalid; expected an int >= 1"),
    ],
)
def test_invalid_configs_raise_value_errors_naming_the_problem(fields, match):
    base = {"robot_types": ("turtlebot3", "epuck"), "start_positions": ((0.0, 0.0), (1.0, 0.0))}
    with pytest.raises(ValueError, match=match):
        NavigationConfig(**{**base, **fields})


def test_invalid_config_is_rejected_by_the_env_too():
    with pytest.raises(ValueError, match="config=.* is not a NavigationConfig"):
        NavigationEnv({"robot_types": ("epuck",)})
    with pytest.raises(ValueError, match=r"batch_size=\[2, 3\] is invalid; expected \[\] or \[B\]"):
        NavigationEnv(TASKS["I"], batch_size=[2, 3])
    with pytest.raises(ValueError, match=r"batch_size=\[0\] is invalid"):
        NavigationEnv(TASKS["I"], batch_size=[0])


# -- TorchRL specs ---------------------------------------------------------------------------------
@pytest.mark.parametrize("batch_size", [[1], [8], []])
@pytest.mark.parametrize("task", ["I", "VIII"])
def test_check_env_specs(batch_size, task):
    env = NavigationEnv(TASKS[task], batch_size=batch_size, seed=0)
    check_env_specs(env)
    td = env.reset()
    n = env.n_agents
    assert td["agents", "observation"].shape == (*batch_size, n, 83)
    assert td["agents", "adjacency"].shape == (*batch_size, n, n)
    assert td["state"].shape == (*batch_size, 105)


def test_specs_stay_valid_through_crashes_and_substitution():
    swap = dataclasses.replace(TASKS["I"], crashes=(Crash(1, 1, "turtlebot3"), Crash(2, 3, "other")))
    env = NavigationEnv(swap, batch_size=[2], seed=0)
    check_env_specs(env)  # its 3-step random rollout crosses both substitutions
    assert env.reset()["agents", "robot_type"][0].tolist() == [0, 1, 1, 1, 1]
    # An empty slot only allows action 0: random rollouts need the ActionMask transform.
    cfg = dataclasses.replace(TASKS["I"], crashes=(Crash(1, 1, "turtlebot3"), Crash(2, 4, None)))
    masked = TransformedEnv(
        NavigationEnv(cfg, batch_size=[2], seed=0),
        ActionMask(("agents", "action"), ("agents", "action_mask")),
    )
    check_env_specs(masked)

    env = NavigationEnv(cfg, batch_size=[2], seed=0)

    td = env.reset()
    assert td["agents", "robot_type"][0].tolist() == [0, 1, 1, 1, 1]
    outs = run(env, torch.zeros(3, 2, 5, dtype=torch.long))
    first, second = outs[0], outs[1]
    # Step 1: slot 1's e-puck crashed and a TurtleBot3 took over, at the slot's start position.
    assert first["agents", "crashed"][:, 1].all() and first["agents", "crashed"].sum() == 2
    assert first["agents", "robot_type"][0].tolist() == [0, 0, 1, 1, 1]
    assert first["agents", "alive"].all()
    assert first["agents", "observation"][0, 1, :2].tolist() == [1.0, 0.0]  # type one-hot follows
    assert env.core.positions[0, 1].tolist() == list(cfg.start_positions[1])
    # Step 2: slot 4 crashed without a substitute: empty slot, no-op only, zero observation.
    assert second["agents", "alive"][0].tolist() == [True, True, True, True, False]
    assert second["agents", "action_mask"][0, 4].tolist() == [True, False, False, False, False]
    assert (second["agents", "observation"][:, 4] == 0).all()
    assert not second["agents", "adjacency"][:, 4].any() and not second["agents", "adjacency"][:, :, 4].any()
    assert second["episode_crashes"].squeeze(-1).tolist() == [2, 2]
    assert not second["done"].any()


def test_random_crash_swaps_types_and_crash_on_collision_ends_the_episode():
    env = NavigationEnv(dataclasses.replace(TASKS["II"], crash_rate=1.0, substitute_type="other"), seed=0)
    types = [env.reset()["agents", "robot_type"].tolist()]
    types += [o["agents", "robot_type"].tolist() for o in run(env, torch.zeros(3, 5, dtype=torch.long))]
    assert types == [[0, 0, 1, 1, 1], [1, 1, 0, 0, 0], [0, 0, 1, 1, 1], [1, 1, 0, 0, 0]]

    env = NavigationEnv(head_on(crash_on_collision=True, substitute_type=None), seed=0)
    outs = run(env, torch.tensor([[4, 3]] * 5 + [[0, 0]]))  # empty slots may only take action 0
    done = [bool(o["done"]) for o in outs]
    first = done.index(True)
    assert first == 4  # the head-on contact of test_head_on_drive_counts_collisions_from_first_contact
    assert outs[first]["collisions"].item() == 1 and outs[first]["agents", "crashed"].tolist() == [True, True]
    assert outs[first]["terminated"].item() and not outs[first]["truncated"].item()
    assert not any(done[:first])


# -- reward and collisions: hand computations ------------------------------------------------------
ROBOTS = [(-2.0, -2.5), (-1.0, -2.5), (0.0, -2.5), (1.0, -2.5), (2.0, -2.5)]
TARGETS = [(-2.0, -1.5), (2.5, 0.0), (0.0, 0.0), (-0.5, -2.0), (1.3, -2.5)]


@pytest.mark.parametrize(("unit", "scale"), [("cm", 100.0), ("m", 1.0)])
def test_reward_equals_eq6_on_a_fixed_idle_scenario(unit, scale):
    cfg = dataclasses.replace(TASKS["I"], distance_unit=unit)
    env = NavigationEnv(cfg, batch_size=[1], seed=0)
    td = env.reset(
        TensorDict(
            {"robot_positions": torch.tensor([ROBOTS]), "target_positions": torch.tensor([TARGETS])}, [1]
        )
    )
    # Hand computation of eq. (6) with idle robots: every step pays the same.
    nearest = [min(math.dist(t, r) for r in ROBOTS) for t in TARGETS]
    per_step = (5000.0 - scale * sum(nearest) - 200.0 * 0) / 100
    assert td["targets_covered"].item() == 0
    rewards, steps = [], 0
    while True:
        td["agents", "action"] = torch.zeros(1, 5, dtype=torch.long)
        td = env.step(td)
        steps += 1
        rewards.append(td["next", "reward"].item())
        assert td["next", "collisions"].item() == 0
        if td["next", "done"].item():
            break
        td = step_mdp(td)
    assert steps == 100
    assert td["next", "truncated"].item() and not td["next", "terminated"].item()
    assert rewards == pytest.approx([per_step] * 100, rel=1e-6)
    # The episode return is R of eq. (6).
    assert sum(rewards) == pytest.approx(5000.0 - scale * sum(nearest), rel=1e-6)
    assert env.core.positions[0].tolist() == [list(p) for p in ROBOTS]  # idle robots never moved


def test_targets_covered_counts_targets_a_robot_came_near():
    env = NavigationEnv(TASKS["I"], seed=0)
    targets = list(TARGETS)
    targets[0] = (-2.0, -2.4)  # 0.1 m from robot 0, within cover_radius = 0.2 m
    td = env.reset(
        TensorDict({"robot_positions": torch.tensor(ROBOTS), "target_positions": torch.tensor(targets)})
    )
    assert td["targets_covered"].item() == 1
    state_covered = td["state"][TASKS["I"].state_layout()["targets"]].reshape(8, 4)[:, 3]
    assert state_covered.tolist() == [1, 0, 0, 0, 0, 0, 0, 0]


def test_head_on_drive_counts_collisions_from_first_contact():
    cfg = head_on()
    env = NavigationEnv(cfg, seed=0)
    steps = 8
    outs = run(env, torch.tensor([[4, 3]] * steps))  # east, west: towards each other at v_max
    # Hand computation: each robot covers v_max * dt per substep from the second substep on (one
    # substep of actuator latency); contact once the 2 m - 2 r gap is closed.
    v, dt, gap = TURTLEBOT3.v_max, cfg.dt, 2.0 - 2 * TURTLEBOT3.radius
    k = next(k for k in range(1, 1000) if 2 * v * dt * (k - 1) > gap)
    first = math.ceil(k / cfg.substeps)
    assert first == 5
    expected = [0] * (first - 1) + [1] * (steps - first + 1)  # one touching pair per step
    assert [o["collisions"].item() for o in outs] == expected
    assert outs[-1]["episode_collisions"].item() == sum(expected)
    # Rewards pay lambda = 200 per collision: (R0 - D - 200 * N_col) / N_max.
    target = env.core.targets[0, 0]
    for o in outs:
        pos = o["state"][: 2 * 9].reshape(2, 9)[:, 3:5].double().numpy()
        d = min(np.linalg.norm(pos - target, axis=1)) * 100
        assert o["reward"].item() == pytest.approx((5000 - d - 200 * o["collisions"].item()) / 100, abs=1e-3)
    # The contact solver keeps them apart: equal masses pushing head-on stand still, barely overlapping.
    gap_now = np.diff(env.core.positions[0, :, 0]).item()
    assert 2 * TURTLEBOT3.radius - 0.01 < gap_now < 2 * TURTLEBOT3.radius + 0.01


def test_robot_wall_and_obstacle_contacts_are_collisions():
    cfg = NavigationConfig(
        robot_types=("epuck", "turtlebot3"),
        start_positions=((2.7, 0.0), (-1.0, 1.0)),
        start_headings=(0.0, 0.0),
        obstacles=(CircleObstacle((-0.4, 1.0), 0.2),),
        n_targets=1,
    )
    env = NavigationEnv(cfg, seed=0)
    outs = run(env, torch.tensor([[4, 4]] * 6))
    # Gaps: e-puck to the east wall 3 - 0.037 - 2.7 = 0.263 m, TurtleBot3 to the plant 0.6 - 0.305 m,
    # covered at v_max * dt per substep from the second substep on.
    first = []
    for spec, gap in [(EPUCK, 3.0 - EPUCK.radius - 2.7), (TURTLEBOT3, 0.6 - TURTLEBOT3.radius - 0.2)]:
        k = next(k for k in range(1, 1000) if spec.v_max * cfg.dt * (k - 1) > gap)
        first.append(math.ceil(k / cfg.substeps))
    assert first == [3, 2]
    expected = [sum(t >= f for f in first) for t in range(1, 7)]
    assert [o["collisions"].item() for o in outs] == expected == [0, 1, 2, 2, 2, 2]
    assert env.core.positions[0, 0, 0] <= 3.0 - EPUCK.radius + 0.01


# -- dynamics and sensing --------------------------------------------------------------------------
@pytest.mark.parametrize("kind", TYPES)
def test_speeds_follow_the_robot_type(kind):
    spec = ROBOT_TYPES[kind]
    cfg = NavigationConfig(robot_types=(kind,), start_positions=((-2.0, 0.0),), start_headings=(0.0,))
    core = NavigationCore(cfg, seed=0)
    xs = []
    for _ in range(2):
        core.step(np.array([[4]]))
        xs.append(core.positions[0, 0, 0] + 2.0)
    # Aligned with the command: v_max from the second substep on.
    dt, s = cfg.dt, cfg.substeps
    assert xs == pytest.approx([(s - 1) * spec.v_max * dt, (2 * s - 1) * spec.v_max * dt], abs=1e-9)
    assert core.positions[0, 0, 1] == 0.0 and core.headings[0, 0] == 0.0


@pytest.mark.parametrize("kind", TYPES)
def test_heading_commands_turn_the_robot(kind):
    cfg = NavigationConfig(robot_types=(kind,), start_positions=((0.0, 0.0),))  # facing north
    core = NavigationCore(cfg, seed=0)
    for action, heading in [(4, 0.0), (3, math.pi), (2, -math.pi / 2), (1, math.pi / 2)]:
        for _ in range(3):
            core.step(np.array([[action]]))
        err = math.remainder(core.headings[0, 0] - heading, 2 * math.pi)
        assert abs(err) < 1e-6, (kind, action)
    spec = ROBOT_TYPES[kind]
    assert abs(core.yaw_rates).max() <= min(spec.omega_max, 2 * spec.v_max / spec.wheel_separation) + 1e-9


def _pymunk_ranges(core: NavigationCore) -> np.ndarray:
    """Ray casts with pymunk's own segment queries: the oracle for the numpy range sensor."""
    out = np.full((core.num_envs, core.n_robots, core.config.n_rays), np.inf)
    for b, space in enumerate(core._spaces):
        for i, body in enumerate(core._bodies[b]):
            if body is None:
                continue
            own = set(body.shapes)
            for k in range(core.config.n_rays):
                a = core.headings[b, i] + 2 * math.pi * k / core.config.n_rays
                start = tuple(core.positions[b, i])
                end = (start[0] + 10 * math.cos(a), start[1] + 10 * math.sin(a))
                hits = [
                    h.alpha * 10
                    for h in space.segment_query(start, end, 0.0, pymunk.ShapeFilter())
                    if h.shape not in own
                ]
                out[b, i, k] = min(hits, default=np.inf)
    return out


def test_range_sensor_matches_pymunk_ray_casts():
    core = NavigationCore(dataclasses.replace(TASKS["VII"], n_rays=24), num_envs=3, seed=4)
    rng = np.random.default_rng(0)
    compared = 0
    for _ in range(4):
        for _ in range(8):
            core.step(rng.integers(0, 5, (3, 8)))
        ours, oracle = core._ranges(), _pymunk_ranges(core)
        ok = np.isfinite(oracle) & (oracle < 9)
        # float32 sensing: within 1 mm on every ray (grazing rays are ill-conditioned), and
        # within 0.01 mm on 99% of them.
        err = np.abs(ours[ok] - oracle[ok])
        assert err.max() < 1e-3 and np.quantile(err, 0.99) < 1e-5
        compared += int(ok.sum())
        # Observation: range / sensor range, capped at 1.
        lay = core.config.observation_layout()["ranges"]
        rng_type = np.array([ROBOT_TYPES[t].sensor_range for t in TYPES])[core.types]
        expected = np.minimum(oracle, rng_type[..., None]) / rng_type[..., None]
        np.testing.assert_allclose(core.observation[..., lay], expected, atol=1e-5)
    assert compared == 4 * 3 * 8 * 24  # every ray hits something inside the walled arena


def test_observation_layout_and_adjacency_by_hand():
    cfg = TASKS["VI"]
    core = NavigationCore(cfg, num_envs=2, seed=3)
    for _ in range(5):
        core.step(np.random.default_rng(1).integers(0, 5, (2, 8)))
    lay, obs, pos = cfg.observation_layout(), core.observation, core.positions
    for b in range(2):
        for i in range(8):
            o = obs[b, i]
            assert o[lay["type"]].tolist() == [core.types[b, i] == 0, core.types[b, i] == 1]
            np.testing.assert_allclose(o[lay["position"]], pos[b, i], atol=1e-6)
            assert o[lay["heading"]] == pytest.approx(
                [math.cos(core.headings[b, i]), math.sin(core.headings[b, i])], abs=1e-6
            )
            tg = o[lay["targets"]].reshape(8, 3)
            np.testing.assert_allclose(tg[:8, :2], core.targets[b] - pos[b, i], atol=1e-5)
            assert tg[:, 2].tolist() == [1.0] * 8
            mates = o[lay["teammates"]].reshape(7, 5)
            others = [j for j in range(8) if j != i]
            for row, j in zip(mates, others, strict=True):
                near = math.dist(pos[b, i], pos[b, j]) <= cfg.comm_radius
                assert core.adjacency[b, i, j] == near
                assert row[0] == near
                if near:
                    np.testing.assert_allclose(row[1:3], pos[b, j] - pos[b, i], atol=1e-5)
                    assert row[3:].tolist() == [core.types[b, j] == 0, core.types[b, j] == 1]
                else:
                    assert not row.any()
    adj = core.adjacency
    assert (adj == adj.transpose(0, 2, 1)).all() and not adj[:, range(8), range(8)].any()
    off_diagonal = adj[:, ~np.eye(8, dtype=bool)]
    assert off_diagonal.any() and not off_diagonal.all()  # both cases are checked above


# -- seeding, batching, determinism ----------------------------------------------------------------
def _assert_equal(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_batch_equals_single_envs_with_the_same_seeds():
    cfg = dataclasses.replace(TASKS["II"], crash_rate=0.02)  # also exercises the per-env crash draws
    steps, batch = 40, 4
    actions = random_actions(steps, batch, 5)
    batched = run(NavigationEnv(cfg, batch_size=[batch], seed=7), actions)
    compared = 0
    for i in range(batch):
        single = run(NavigationEnv(cfg, batch_size=[1], seed=7 + i), actions[:, i : i + 1])
        for t in range(steps):
            _assert_equal(batched[t][i : i + 1], single[t])
            compared += 1
    assert compared == steps * batch
    assert sum(o["episode_crashes"].sum().item() for o in batched[-1:]) > 0  # crashes did happen


def test_same_seed_same_rollout_and_different_seed_differs():
    actions = random_actions(100, 2, 5, seed=3)
    a = run(NavigationEnv(TASKS["IV"], batch_size=[2], seed=11), actions)
    b = run(NavigationEnv(TASKS["IV"], batch_size=[2], seed=11), actions)
    c = run(NavigationEnv(TASKS["IV"], batch_size=[2], seed=12), actions)
    assert len(a) == len(b) == 100
    for x, y in zip(a, b, strict=True):
        _assert_equal(x, y)
    assert a[-1]["truncated"].all()
    assert not torch.equal(a[0]["state"], c[0]["state"])  # other targets
    # set_seed before reset is the same as seeding at construction.
    env = NavigationEnv(TASKS["IV"], batch_size=[2])
    env.set_seed(11)
    _assert_equal(run(env, actions[:5])[4], a[4])


def test_partial_reset_resets_only_the_selected_envs():
    env = NavigationEnv(TASKS["I"], batch_size=[3], seed=0)
    td = env.reset()
    for a in random_actions(5, 3, 5):
        td["agents", "action"] = a
        td = step_mdp(env.step(td))
    targets = env.core.targets.copy()
    positions = env.core.positions.copy()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td)
    assert env.core.steps.tolist() == [5, 0, 5]
    assert (env.core.targets[[0, 2]] == targets[[0, 2]]).all() and (env.core.targets[1] != targets[1]).any()
    assert (env.core.positions[[0, 2]] == positions[[0, 2]]).all()
    assert env.core.positions[1].tolist() == [list(p) for p in TASKS["I"].start_positions]
    assert out["state"][:, -1].tolist() == pytest.approx([0.05, 0.0, 0.05])


# -- bad inputs ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("action", "match"),
    [
        (
            torch.zeros(2, 4, dtype=torch.long),
            r"\('agents', 'action'\) has shape \(2, 4\); expected \(2, 5\)",
        ),
        (
            torch.zeros(2, 5, 1, dtype=torch.long),
            r"\('agents', 'action'\) has shape \(2, 5, 1\); expected \(2, 5\)",
        ),
        (torch.zeros(2, 5), r"\('agents', 'action'\) has dtype torch.float32; expected integer"),
        (torch.tensor([[0, 0, 5, 0, 0], [0] * 5]), r"values outside \[0, 5\): 5 at \(env, slot\) \(0, 2\)"),
        (torch.tensor([[0] * 5, [0, -1, 0, 0, 0]]), r"values outside \[0, 5\): -1 at \(env, slot\) \(1, 1\)"),
    ],
)
def test_bad_actions_raise_value_errors(action, match):
    env = NavigationEnv(TASKS["I"], batch_size=[2], seed=0)
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(TensorDict({("agents", "action"): action}, batch_size=[2]))
    assert env.core.steps.tolist() == [0, 0]  # nothing was simulated


def test_masked_action_raises_value_error():
    env = NavigationEnv(dataclasses.replace(TASKS["I"], crashes=(Crash(1, 2, None),)), seed=0)
    td = env.reset()
    td["agents", "action"] = torch.zeros(5, dtype=torch.long)
    td = step_mdp(env.step(td))
    assert not td["agents", "alive"][2]
    td["agents", "action"] = torch.tensor([1, 1, 2, 1, 1])
    with pytest.raises(
        ValueError, match=r"masked action 2 at \(env, slot\) \(0, 2\) where the slot has no live robot"
    ):
        env.step(td)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        (
            {"target_positions": torch.zeros(1, 4, 2)},
            r"target_positions has shape \(1, 4, 2\); expected \(1, 5, 2\)",
        ),
        (
            {"target_positions": torch.full((1, 5, 2), 3.5)},
            r"target_positions\[0\]\[0\]=\(3.5, 3.5\) lies outside the arena",
        ),
        (
            {"robot_positions": torch.zeros(1, 5, 2)},
            r"robot_positions\[0\]\[1\]=\(0.0, 0.0\) overlaps robot_positions\[0\]\[0\]",
        ),
        (
            {"robot_positions": torch.tensor([[(9.0, 0.0)] + ROBOTS[1:]])},
            r"robot_positions\[0\]\[0\]=\(9.0, 0.0\) lies outside",
        ),
        ({"robot_headings": torch.zeros(1, 4)}, r"robot_headings has shape \(1, 4\); expected \(1, 5\)"),
    ],
)
def test_bad_reset_options_raise_value_errors(options, match):
    env = NavigationEnv(TASKS["I"], batch_size=[1], seed=0)
    env.step(env.reset().set(("agents", "action"), torch.ones(1, 5, dtype=torch.long)))
    before = env.core.state.copy()
    with pytest.raises(ValueError, match=match):
        env.reset(TensorDict(options, batch_size=[1]))
    assert (env.core.state == before).all()  # nothing was reset


def test_core_rejects_unknown_reset_options_and_env_ids():
    core = NavigationCore(TASKS["I"], num_envs=2, seed=0)
    with pytest.raises(ValueError, match=r"reset option 'targets' is unknown"):
        core.reset(None, {"targets": np.zeros((2, 5, 2))})
    with pytest.raises(ValueError, match=r"env_ids=\[2\] is out of range; expected indices in \[0, 2\)"):
        core.reset([2])


# -- pictures --------------------------------------------------------------------------------------
def test_render_and_trajectory_png(tmp_path):
    env = NavigationEnv(
        dataclasses.replace(TASKS["IV"], crashes=(Crash(5, 4, "turtlebot3"),)), batch_size=[2], seed=0
    )
    frame = env.render(env_index=1)
    assert frame.dtype == np.uint8 and frame.shape == (480, 480, 3) and frame.std() > 0
    rollout = env.rollout(20, break_when_any_done=False)
    path = tmp_path / "trajectories.png"
    fig = plot_rollout(rollout, env.config, env_index=1, title="Task IV", path=path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Lines: 5 flag poles, one path per slot 0-3, and for slot 4 the e-puck's path, its crash
    # cross and its TurtleBot3 substitute's path.
    assert len(fig.axes[0].lines) == 5 + 4 + 3
    # into one panel of a given figure: the same drawing there, the other panel left empty
    from matplotlib.figure import Figure

    panels = Figure().subplots(1, 2)
    assert plot_rollout(rollout, env.config, env_index=1, ax=panels[1]) is panels[1].figure
    assert len(panels[1].lines) == 5 + 4 + 3 and not panels[0].lines
    with pytest.raises(ValueError, match=r"env_index=2 is out of range"):
        env.render(env_index=2)


def test_adjacency_feeds_the_coordination_graph_edge_mask():
    graph = pytest.importorskip("c3f.modules.graph")
    env = NavigationEnv(TASKS["IV"], batch_size=[3], seed=0)
    td = env.reset()
    full = graph.CoordinationGraph.full(5)
    mask = graph.edge_mask_from_adjacency(td["agents", "adjacency"], full)
    adj = td["agents", "adjacency"]
    assert mask.shape == (3, full.edges_from.numel())
    assert mask.tolist() == adj[:, full.edges_from, full.edges_to].tolist()
    # Start row, 0.6 m apart, comm radius 2 m: slots up to 3 apart talk, slots 0 and 4 (2.4 m) do not.
    assert adj[0, 0].tolist() == [False, True, True, True, False]


def test_the_global_rngs_are_left_alone():
    torch_state, np_state = torch.random.get_rng_state(), np.random.get_state()
    for seed in (None, 5):
        env = NavigationEnv(dataclasses.replace(TASKS["I"], crash_rate=0.1), batch_size=[2], seed=seed)
        run(env, random_actions(3, 2, 5) * 0)
        env.set_seed(seed)
        env.reset()
    assert torch.equal(torch.random.get_rng_state(), torch_state)
    after = np.random.get_state()
    assert after[0] == np_state[0] and (after[1] == np_state[1]).all() and after[2:] == np_state[2:]


def test_navigation_potential_is_the_distance_part_of_the_reward():
    """With no collision, r_t = R_0 / N_max + Phi(s_{t+1})."""
    env = make_task("navigation", "1x1").make_env(batch_size=[3], seed=4)
    td = env.rollout(4, break_when_any_done=False)  # uniform random actions
    reward, phi = td["next", "reward"], td["next", "potential"]
    free = td["next", "collisions"] == 0
    assert free.any()
    assert torch.allclose(reward[free], (50.0 + phi)[free], atol=1e-3)
    assert (td["potential"][:, 1:] == td["next", "potential"][:, :-1]).all()


def test_navigation_potential_by_hand_and_in_pettingzoo():
    """Phi(s) = -sum_j min_i dist(i, j) [cm] / N_max; 0 once no robot is left."""
    env = make_task("navigation", "2x2").make_env(batch_size=[2], seed=1)
    td = env.reset()
    core = env.core
    d = np.linalg.norm(core.targets[:, None] - core.positions[:, :, None], axis=-1)  # [B, robots, targets]
    expected = -d.min(axis=1).sum(axis=1) * 100.0 / 100
    assert np.allclose(td["potential"].squeeze(-1).numpy(), expected, atol=1e-4)
    pz = NavigationParallelEnv(TASKS["2x2"])
    _, infos = pz.reset(seed=1)
    assert all(info["potential"] == pytest.approx(float(expected[0]), abs=1e-4) for info in infos.values())
    crashing = dataclasses.replace(TASKS["1x1"], crashes=(Crash(1, 0, None),))
    out = NavigationEnv(crashing, seed=0).rollout(1)
    assert out["next", "terminated"].all() and out["next", "potential"].item() == 0.0
