"""The skirmish front-ends (TorchRL, PettingZoo), registry hooks and renderer."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from c3f.envs import make_task, task_sequence
from c3f.envs.skirmish import SkirmishEnv, SkirmishParallelEnv, SkirmishScenario, render_battle
from c3f.envs.skirmish import tasks as skirmish_tasks
from c3f.modules import CoordinationGraph, edge_mask_from_adjacency

ACTION = ("agents", "action")


def masked_random(mask: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    return (torch.rand(mask.shape, generator=g) * mask).argmax(-1)


# ---------------------------------------------------------------------------- TorchRL front-end
@pytest.mark.parametrize("batch_size", [[], [1], [8]])
def test_check_env_specs(batch_size):
    env = SkirmishEnv("2s3z_vs_2s3z", batch_size=batch_size)
    check_env_specs(env)
    assert env.observation_spec["agents", "observation"].shape == (*batch_size, 5, 80)
    assert env.observation_spec["state"].shape == (*batch_size, 120)
    assert env.full_action_spec[ACTION].space.n == 11


def test_check_env_specs_padded():
    env = SkirmishEnv("1s4z_vs_1s4z", batch_size=[3], max_allies=6, max_enemies=6)
    check_env_specs(env)
    td = env.reset()
    assert td["agents", "robot_type"][0].tolist() == [0, 1, 1, 1, 1, -1]
    assert td["agents", "alive"][0].tolist() == [True] * 5 + [False]
    assert td["agents", "action_mask"][:, 5].tolist() == [[True] + [False] * 11] * 3


def test_rollout_auto_resets_and_reports_metrics():
    env = SkirmishEnv("2s3z_vs_2s3z", batch_size=[8], seed=2)
    torch.manual_seed(0)  # rand_action samples with the global RNG, like TorchRL's specs
    rollout = env.rollout(150, break_when_any_done=False)
    nxt = rollout["next"]
    done = nxt["done"].squeeze(-1)
    assert done.sum() >= 8, "random play loses (or times out) within 150 steps"
    assert torch.equal(done, nxt["terminated"].squeeze(-1) | nxt["truncated"].squeeze(-1))
    assert not (nxt["terminated"] & nxt["truncated"]).any()
    assert not nxt["win"][~nxt["terminated"]].any(), "a win is a termination"
    loss = nxt["ally_hp_loss"][done]
    assert ((loss >= 0) & (loss <= 1)).all() and loss.mean() > 0.5
    # every action taken was allowed by the mask it was chosen under
    taken = rollout["agents", "action_mask"].gather(-1, rollout[ACTION].unsqueeze(-1))
    assert taken.all()


def test_partial_reset_resets_only_the_selected_battles():
    env = SkirmishEnv("2s3z_vs_2s3z", batch_size=[4])
    td = env.reset()
    for _ in range(6):
        td[ACTION] = torch.ones(4, 5, dtype=torch.long) * 4  # everybody walks east
        td = env.step(td)["next"]
    before = td.clone()
    # TorchRL's contract: the input carries the data of the battles that are not reset.
    td["_reset"] = torch.tensor([[True], [False], [False], [False]])
    reset = env.reset(td)
    assert env.core.step_count.tolist() == [0, 6, 6, 6]
    for key in [("agents", "observation"), "state"]:
        assert torch.equal(reset[key][1:], before[key][1:])
        assert not torch.equal(reset[key][0], before[key][0])
    assert not reset["done"].any()


def test_set_seed_and_reproducibility_without_the_global_rng():
    a, b = SkirmishEnv("2s3z_vs_2s3z", batch_size=[2]), SkirmishEnv("2s3z_vs_2s3z", batch_size=[2])
    a.set_seed(3)
    b.set_seed(3)
    state = torch.random.get_rng_state()
    ta, tb = a.reset(), b.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        assert torch.equal(ta["state"], tb["state"])
        ta[ACTION] = tb[ACTION] = masked_random(ta["agents", "action_mask"], g)
        ta, tb = a.step(ta)["next"], b.step(tb)["next"]
    assert torch.equal(torch.random.get_rng_state(), state)
    b.set_seed(4)
    assert not torch.equal(b.reset()["state"], a.reset()["state"])


def test_adjacency_feeds_the_coordination_graph_edge_mask():
    env = SkirmishEnv("2s3z_vs_2s3z", batch_size=[2])
    adj = env.reset()["agents", "adjacency"]
    assert torch.equal(adj, adj.transpose(-1, -2)) and not adj.diagonal(dim1=-2, dim2=-1).any()
    mask = edge_mask_from_adjacency(adj, CoordinationGraph.full(5))
    assert mask.shape == (2, 10) and mask.all(), "the spawn formation is within 9 units"


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (torch.ones(2, 4, dtype=torch.long), r"\('agents', 'action'\) has shape \(2, 4\); expected \(2, 5\)"),
        (
            torch.full((2, 5), 99),
            r"\('agents', 'action'\)\[0, 0\] = 99 is out of range; expected an action in \[0, 11\)",
        ),
        (
            torch.full((2, 5), 6),
            r"\('agents', 'action'\)\[0, 0\] = 6 is not available to agent 0 of battle 0",
        ),
    ],
)
def test_torchrl_bad_actions_raise(action, match):
    env = SkirmishEnv("2s3z_vs_2s3z", batch_size=[2])
    env.reset()
    td = TensorDict({"agents": TensorDict({"action": action}, batch_size=[2])}, batch_size=[2])
    with pytest.raises(ValueError, match=match):
        env.step(td)


def test_torchrl_bad_constructor_arguments_raise():
    with pytest.raises(ValueError, match=r"batch_size=\[2, 3\]; expected \[\] or \[B\]"):
        SkirmishEnv("2s3z_vs_2s3z", batch_size=[2, 3])
    with pytest.raises(ValueError, match="name='3m'"):
        SkirmishEnv("3m")


# ---------------------------------------------------------------------------- PettingZoo front-end
# The last step's infos go to every agent of the episode, the dead too (issue 12: callers read
# infos["agent_0"]["win"] after agent_0 died). PettingZoo's test only warns on that extra key.
@pytest.mark.filterwarnings("ignore:Agent was given info but was dead last turn:UserWarning")
@pytest.mark.parametrize("kwargs", [{}, {"max_allies": 6, "max_enemies": 7}])
def test_parallel_api(kwargs):
    parallel_api_test(SkirmishParallelEnv("2s3z_vs_2s3z", **kwargs), num_cycles=300)


def test_parallel_seed_test_with_tolerated_invalid_actions():
    # parallel_seed_test samples unmasked actions (and stops after one step): tolerate them.
    parallel_seed_test(lambda: SkirmishParallelEnv("2s3z_vs_2s3z", invalid_action="stop"))


def test_pettingzoo_is_deterministic_over_whole_episodes():
    a, b = SkirmishParallelEnv("3s2z_vs_3s3z"), SkirmishParallelEnv("3s2z_vs_3s3z")
    oa, _ = a.reset(seed=9)
    ob, _ = b.reset(seed=9)
    rng = np.random.default_rng(0)
    compared, episodes = 0, 0
    while episodes < 2:
        for agent in a.agents:
            assert np.array_equal(oa[agent]["observation"], ob[agent]["observation"])
        acts = {ag: int(rng.choice(np.flatnonzero(oa[ag]["action_mask"]))) for ag in a.agents}
        oa, ra, ta, ua, _ = a.step(acts)
        ob, rb, tb, ub, _ = b.step(dict(acts))
        assert (ra, ta, ua) == (rb, tb, ub)
        compared += 1
        if not a.agents:
            episodes += 1
            oa, _ = a.reset()
            ob, _ = b.reset()
    assert compared > 40


def test_pettingzoo_and_torchrl_front_ends_agree():
    pz = SkirmishParallelEnv("1s4z_vs_2s3z", seed=4)
    trl = SkirmishEnv("1s4z_vs_2s3z", seed=4)
    obs, _ = pz.reset()
    td = trl.reset()
    g = torch.Generator().manual_seed(1)
    compared = 0
    while pz.agents:
        for agent in pz.agents:
            i = int(agent.split("_")[1])
            assert np.array_equal(obs[agent]["observation"], td["agents", "observation"][i].numpy())
            assert np.array_equal(obs[agent]["action_mask"], td["agents", "action_mask"][i].numpy())
        assert np.array_equal(pz.state(), td["state"].numpy())
        action = masked_random(td["agents", "action_mask"], g)
        td[ACTION] = action
        out = trl.step(td)["next"]
        obs, rewards, terms, truncs, infos = pz.step(
            {a: int(action[int(a.split("_")[1])]) for a in pz.agents}
        )
        assert all(r == pytest.approx(out["reward"].item()) for r in rewards.values())
        if out["done"].item():
            assert all(terms[a] or truncs[a] for a in rewards)
            assert all(info["win"] == out["win"].item() for info in infos.values())
        td = out
        compared += 1
    assert compared > 10 and out["done"].item()


def test_pettingzoo_dead_agents_leave_and_report_terminated():
    env = SkirmishParallelEnv("2s3z_vs_2s3z")
    obs, _ = env.reset(seed=0)
    left = []
    rng = np.random.default_rng(0)
    while env.agents:
        acting = list(env.agents)
        obs, _, terms, truncs, _ = env.step(
            {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in acting}
        )
        gone = [a for a in acting if a not in env.agents]
        assert all(terms[a] or truncs[a] for a in gone)
        left += gone
    assert sorted(left) == sorted(env.possible_agents)


@pytest.mark.parametrize(
    ("actions", "match"),
    [
        ({"agent_0": 1}, r"expected every live agent .* missing: \['agent_1'"),
        ({**{f"agent_{i}": 1 for i in range(5)}, "bob": 1}, r"unknown: \['bob'\]"),
        (
            {**{f"agent_{i}": 1 for i in range(5)}, "agent_0": 6},
            r"actions\['agent_0'\]=6 is not available; expected one of \[1, 2, 3, 4, 5\]",
        ),
        (
            {**{f"agent_{i}": 1 for i in range(5)}, "agent_2": 11},
            r"actions\['agent_2'\]=11 is out of range; expected an int in \[0, 11\)",
        ),
        (
            {**{f"agent_{i}": 1 for i in range(5)}, "agent_1": 1.0},
            r"actions\['agent_1'\]=1.0; expected an int",
        ),
    ],
)
def test_pettingzoo_bad_actions_raise(actions, match):
    env = SkirmishParallelEnv("2s3z_vs_2s3z")
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(actions)


def test_pettingzoo_bad_constructor_arguments_raise():
    with pytest.raises(ValueError, match="invalid_action='ignore'; expected 'raise' or 'stop'"):
        SkirmishParallelEnv("2s3z_vs_2s3z", invalid_action="ignore")
    with pytest.raises(ValueError, match="render_mode='human'; expected None or 'rgb_array'"):
        SkirmishParallelEnv("2s3z_vs_2s3z", render_mode="human")


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested using version:UserWarning")
def test_torchrl_pettingzoo_wrapper_runs_the_parallel_env():
    from torchrl.envs import PettingZooWrapper

    env = PettingZooWrapper(
        SkirmishParallelEnv("2s3z_vs_2s3z"), use_mask=True, done_on_any=False, return_state=True
    )
    torch.manual_seed(0)
    rollout = env.rollout(200)
    assert rollout["next", "done"][-1].item() and rollout.shape[0] < 200
    assert rollout["agent", "observation", "observation"].shape[-2:] == (5, 80)


# ---------------------------------------------------------------------------- registry hooks
def test_registry_tasks_and_sequences():
    assert set(skirmish_tasks.TASKS) == {n for names in skirmish_tasks.GROUPS.values() for n in names}
    assert len(skirmish_tasks.TASKS) == 9
    keys = sorted(skirmish_tasks.SEQUENCES)
    assert len(keys) == 9 and {k.split(":")[0] for k in keys} == {"symmetric", "asymmetric_1", "asymmetric_2"}
    for key in keys:
        seq = task_sequence("skirmish", key)
        group, held_out = key.split(":")
        assert seq.test_task.name == held_out
        assert sorted([t.name for t in seq.train_tasks] + [held_out]) == sorted(skirmish_tasks.GROUPS[group])
        assert pickle.loads(pickle.dumps(seq)) == seq


@pytest.mark.parametrize("group", ["symmetric", "asymmetric_1", "asymmetric_2"])
def test_every_sequence_shares_one_layout(group):
    first = skirmish_tasks.GROUPS[group][0]
    seq = task_sequence("skirmish", f"{group}:{first}")
    shapes = set()
    for task in (*seq.train_tasks, seq.test_task):
        env = task.make_env()
        spec = env.observation_spec
        shapes.add(
            (spec["agents", "observation"].shape, spec["state"].shape, env.full_action_spec[ACTION].space.n)
        )
    assert len(shapes) == 1
    expected = ((5, 80), (120,), 11) if group != "asymmetric_2" else ((5, 88), (131,), 12)
    assert shapes == {(torch.Size(expected[0]), torch.Size(expected[1]), expected[2])}


def test_padding_across_groups_through_task_kwargs():
    env = make_task("skirmish", "2s3z_vs_2s3z", max_enemies=6).make_env(batch_size=[2])
    other = make_task("skirmish", "2s3z_vs_2s4z", max_enemies=6).make_env(batch_size=[2])
    assert (
        env.observation_spec["agents", "observation"].shape
        == other.observation_spec["agents", "observation"].shape
    )
    check_env_specs(env)
    assert not env.reset()["agents", "action_mask"][..., 6 + 5].any(), "the padded enemy is never attackable"


def test_substitute_replaces_a_slot_type():
    config = skirmish_tasks.TASKS["2s3z_vs_2s3z"]
    new = skirmish_tasks.substitute(config, 1, "zealot")
    assert new.allies == ("stalker", "zealot", "zealot", "zealot", "zealot") and new.name == "1s4z_vs_2s3z"
    assert config.allies[1] == "stalker", "configs are immutable"
    env = skirmish_tasks.make_env(new)
    assert env.reset()["agents", "robot_type"].tolist() == [0, 1, 1, 1, 1]
    with pytest.raises(ValueError, match=r"slot=7; expected an int in \[0, 5\)"):
        skirmish_tasks.substitute(config, 7, "zealot")
    with pytest.raises(ValueError, match="config='2s3z'; expected a SkirmishScenario"):
        skirmish_tasks.make_env("2s3z")


# ---------------------------------------------------------------------------- rendering
def test_render_draws_units_bars_attacks_and_the_dead():
    env = SkirmishEnv(
        SkirmishScenario(
            allies=("stalker", "zealot"),
            enemies=("stalker",),
            ally_positions=((10, 16), (5, 10)),
            enemy_positions=((15, 16),),
            attack_point=(15, 16),
            spawn_noise=0.0,
        )
    )
    td = env.reset()
    img = env.render()
    assert img.shape == (512, 512, 3) and img.dtype == np.uint8
    colours = {tuple(c) for c in img.reshape(-1, 3)}
    assert {(214, 60, 52), (52, 104, 214), (70, 200, 80), (80, 220, 230)} <= colours  # teams, hp, shield
    td[ACTION] = torch.tensor([6, 1])
    env.step(td)
    assert (250, 225, 60) in {tuple(c) for c in env.render().reshape(-1, 3)}, "the ally's attack line"
    env.core.hp[0, 1] = 0.0
    assert (120, 120, 120) in {tuple(c) for c in env.render().reshape(-1, 3)}, "a dead unit's cross"
    with pytest.raises(ValueError, match=r"index=1; expected an int in \[0, 1\)"):
        render_battle(env.core, 1)
    pz = SkirmishParallelEnv("2s3z_vs_2s3z", render_mode="rgb_array")
    pz.reset()
    assert pz.render().shape == (512, 512, 3)
    assert SkirmishParallelEnv("2s3z_vs_2s3z").render() is None


# ---------------------------------------------------------------------------- GPU
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cpu, gpu = (
        SkirmishEnv("2s3z_vs_2s3z", batch_size=[16]),
        SkirmishEnv("2s3z_vs_2s3z", batch_size=[16], device="cuda"),
    )
    tc, tg = cpu.reset(), gpu.reset()
    g = torch.Generator().manual_seed(0)
    compared = 0
    for _ in range(60):
        torch.testing.assert_close(tc["state"], tg["state"].cpu(), atol=1e-4, rtol=0)
        if not torch.equal(tc["agents", "action_mask"], tg["agents", "action_mask"].cpu()):
            break  # float differences flipped a range test: the trajectories may now diverge
        action = masked_random(tc["agents", "action_mask"], g)
        tc[ACTION], tg[ACTION] = action, action.cuda()
        (_, tc), (_, tg) = cpu.step_and_maybe_reset(tc), gpu.step_and_maybe_reset(tg)
        compared += 1
    assert compared >= 20


def test_the_last_infos_carry_the_episode_metrics_for_agents_that_died_earlier():
    # Find a battle (fixed seeds, random available actions) in which agent_0 dies before the end.
    for seed in range(50):
        env = SkirmishParallelEnv("2s3z_vs_2s3z")
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        died_early = False
        while env.agents:
            obs = env._observations(env.agents)
            actions = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in env.agents}
            _, _, terms, truncs, infos = env.step(actions)
            if env.agents and "agent_0" not in env.agents:
                died_early = True
        if died_early:
            break
    assert died_early, "no battle in which agent_0 died before the end"
    assert set(infos) == set(env.possible_agents)
    metrics = {(i["win"], i["ally_hp_loss"], i["enemy_hp_loss"]) for i in infos.values()}
    assert len(metrics) == 1  # the team's metrics, the same for every agent
    assert infos["agent_0"]["win"] in (True, False)
