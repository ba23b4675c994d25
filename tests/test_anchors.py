"""The TorchRL VDN / QMIX anchor: config checks, the VDN loss against a hand computation, exploration
within the action mask, determinism, evaluation schedule and the greedy return."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import ExplorationType, RenameTransform, exploration_type

from c3f.anchors import (
    VDNAnchorConfig,
    build_anchor,
    greedy_outcomes,
    greedy_return,
    replay_batch,
    train_anchor,
)
from c3f.envs import Task, make_task
from c3f.envs.navigation.tasks import team_task

# 1 TurtleBot3, 1 target, 10-step episodes; 4 worlds x 5 steps = 20 frames per batch.
TINY_TASK = Task("navigation", "tiny", team_task(1, 0, 1, max_steps=10))
PAIR_TASK = Task("navigation", "pair", team_task(1, 1, 2, max_steps=10))
TINY = {"worlds": 4, "steps_per_batch": 5, "batch_size": 16, "updates_per_batch": 3, "hidden_size": 16}


def _train(task=TINY_TASK, total_frames=60, seed=0, eval_every_frames=20, evaluate="greedy", **changes):
    if evaluate == "greedy":

        def evaluate(policy):
            return greedy_return(policy, task, worlds=2, seed=99)

    return train_anchor(
        task,
        VDNAnchorConfig(**{**TINY, **changes}),
        total_frames=total_frames,
        seed=seed,
        eval_every_frames=eval_every_frames,
        evaluate=evaluate,
    )


def _state(result):
    return {k: v.clone() for k, v in result.parts.loss.state_dict().items()}


# -- config ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("mixer", "qtran"),
        ("activation", "gelu"),
        ("loss_function", "huber"),
        ("hidden_size", 0),
        ("depth", 1.5),
        ("worlds", 0),
        ("steps_per_batch", True),
        ("buffer_size", -1),
        ("batch_size", 0),
        ("updates_per_batch", 0),
        ("eps_anneal_frames", 0),
        ("lr", 0.0),
        ("lr", math.nan),
        ("reward_scale", -1.0),
        ("reward_loc", math.inf),
        ("max_grad_norm", 0.0),
        ("gamma", 1.5),
        ("eps_start", -0.1),
        ("eps_end", 2.0),
        ("tau", 0.0),
        ("tau", 1.5),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}={value!r}; expected"):
        VDNAnchorConfig(**{field: value})


def test_config_cross_field_checks():
    with pytest.raises(ValueError, match="^eps_end=0.5; expected <= eps_start=0.2"):
        VDNAnchorConfig(eps_start=0.2, eps_end=0.5)
    with pytest.raises(ValueError, match="^buffer_size=10; expected >= batch_size=256"):
        VDNAnchorConfig(buffer_size=10)


def test_config_defaults_are_the_studys():
    cfg = VDNAnchorConfig()
    assert (cfg.mixer, cfg.worlds, cfg.steps_per_batch, cfg.frames_per_batch) == ("vdn", 16, 25, 400)
    assert (cfg.batch_size, cfg.updates_per_batch, cfg.buffer_size) == (256, 100, 100_000)
    assert (cfg.lr, cfg.gamma, cfg.tau, cfg.loss_function) == (5e-4, 0.95, 0.005, "l2")
    assert (cfg.eps_start, cfg.eps_end, cfg.eps_anneal_frames) == (1.0, 0.05, 20_000)
    assert (cfg.reward_loc, cfg.reward_scale) == (50.0, 10.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"total_frames": 30}, "^total_frames=30; expected a positive multiple of frames_per_batch=20"),
        ({"total_frames": 0}, "^total_frames=0; expected"),
        ({"eval_every_frames": 10}, "^eval_every_frames=10; expected a positive multiple"),
        ({"seed": -1}, "^seed=-1; expected an int >= 0"),
        ({"evaluate": 3}, "^evaluate=3; expected a callable"),
    ],
)
def test_train_anchor_rejects_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        _train(**{"total_frames": 20, **kwargs})


# -- modules and loss ------------------------------------------------------------------------------
def _hand_batch(n=6, seed=1):
    """A hand-made transition batch for PAIR_TASK (2 agents, 5 actions, F = 83): some actions
    masked, the taken actions available; a terminal, a time-limit end and ordinary steps."""
    g = torch.Generator().manual_seed(seed)
    n_agents, n_actions, obs_size = 2, 5, 83

    def mask():
        m = torch.rand(n, n_agents, n_actions, generator=g) < 0.5
        m[..., 0] = True
        return m

    now_mask, next_mask = mask(), mask()
    action = torch.stack(
        [
            torch.multinomial(now_mask[b, i].float(), 1, generator=g)[0]
            for b in range(n)
            for i in range(n_agents)
        ]
    ).reshape(n, n_agents)
    terminated = torch.tensor([False, True, False, False, False, False])[:, None]
    truncated = torch.tensor([False, False, True, False, False, False])[:, None]
    return TensorDict(
        {
            "agents": {
                "observation": torch.randn(n, n_agents, obs_size, generator=g),
                "action_mask": now_mask,
                "action": action,
            },
            "next": {
                "agents": {
                    "observation": torch.randn(n, n_agents, obs_size, generator=g),
                    "action_mask": next_mask,
                },
                "reward": torch.randn(n, 1, generator=g),
                "terminated": terminated,
                "done": terminated | truncated,
            },
        },
        [n],
    )


def test_vdn_mixer_joint_q_is_the_sum_of_the_agents_chosen_qs():
    env = PAIR_TASK.make_env(batch_size=[2], seed=0)
    parts = build_anchor(env, VDNAnchorConfig(hidden_size=16))
    chosen = torch.tensor([[[1.5], [-0.25]], [[3.0], [4.0]], [[0.0], [-7.0]]])  # [B, N, 1]
    td = TensorDict({"agents": TensorDict({"chosen_action_value": chosen}, [3, 2])}, [3])
    out = parts.mixer(td)["chosen_action_value"]
    assert torch.equal(out, torch.tensor([[1.25], [7.0], [-7.0]]))


def test_vdn_loss_equals_the_hand_computed_td0_error():
    gamma = 0.9
    env = PAIR_TASK.make_env(batch_size=[2], seed=0)
    parts = build_anchor(env, VDNAnchorConfig(hidden_size=16, gamma=gamma))
    batch = _hand_batch()
    mlp = parts.qnet[0].module  # the shared MultiAgentMLP; target params equal online ones at init

    with torch.no_grad():
        q = mlp(batch["agents", "observation"])  # [B, N, A]
        q_taken = q.gather(-1, batch["agents", "action"].unsqueeze(-1)).squeeze(-1).sum(-1)  # VDN: sum
        q_next = mlp(batch["next", "agents", "observation"])
        q_next = q_next.masked_fill(~batch["next", "agents", "action_mask"], -math.inf).amax(-1).sum(-1)
        not_terminal = (~batch["next", "terminated"]).float().squeeze(-1)  # the time-limit end bootstraps
        target = batch["next", "reward"].squeeze(-1) + gamma * not_terminal * q_next
        expected = (q_taken - target).pow(2).mean()

    out = parts.loss(batch)
    torch.testing.assert_close(out["loss"], expected)
    torch.testing.assert_close(batch["td_error"].squeeze(-1), (q_taken - target).pow(2))
    out["loss"].backward()
    grads = [p.grad for p in parts.loss.parameters()]
    assert grads and all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_iql_loss_is_each_agents_own_hand_computed_td0_error_on_the_team_reward():
    gamma = 0.9
    env = PAIR_TASK.make_env(batch_size=[2], seed=0)
    cfg = VDNAnchorConfig(mixer="iql", hidden_size=16, gamma=gamma, reward_loc=0.0, reward_scale=1.0)
    parts = build_anchor(env, cfg)
    assert parts.mixer is None
    hand = _hand_batch()
    batch = replay_batch(hand, [k for k in hand.keys(True, True)], cfg)  # the per-agent copies
    mlp = parts.qnet[0].module

    with torch.no_grad():
        q = mlp(batch["agents", "observation"])  # [B, N, A]
        q_taken = q.gather(-1, batch["agents", "action"].unsqueeze(-1)).squeeze(-1)  # [B, N]: no sum
        q_next = mlp(batch["next", "agents", "observation"])
        q_next = q_next.masked_fill(~batch["next", "agents", "action_mask"], -math.inf).amax(-1)  # [B, N]
        not_terminal = (~hand["next", "terminated"]).float()  # [B, 1]: the same for both agents
        target = hand["next", "reward"] + gamma * not_terminal * q_next  # the team reward, each agent
        expected = (q_taken - target).pow(2).mean()

    torch.testing.assert_close(parts.loss(batch)["loss"], expected)


def test_replay_batch_copies_the_team_reward_and_ends_to_every_agent_for_iql():
    env = PAIR_TASK.make_env(batch_size=[2], seed=0)
    cfg = VDNAnchorConfig(mixer="iql", reward_loc=40.0, reward_scale=4.0)
    parts = build_anchor(env, cfg)
    data = env.rollout(3, parts.policy, break_when_any_done=False)  # [2, 3]
    flat = replay_batch(data, parts.replay_keys, cfg)
    signal = (data["next", "reward"].reshape(6, 1) - 40.0) / 4.0
    torch.testing.assert_close(flat["next", "agents", "reward"], signal[:, None].expand(6, 2, 1))
    for key in ("done", "terminated"):
        assert torch.equal(
            flat["next", "agents", key], data["next", key].reshape(6, 1)[:, None].expand(6, 2, 1)
        )
    assert ("agents", "reward") not in data["next"].keys(True)  # data itself is left unchanged


def test_iql_anchor_trains_and_is_reproducible():
    a = _train(task=PAIR_TASK, mixer="iql", seed=2)
    b = _train(task=PAIR_TASK, mixer="iql", seed=2)
    assert a.evaluations == b.evaluations and [m["loss"] for m in a.metrics] == [m["loss"] for m in b.metrics]
    assert all(math.isfinite(m["loss"]) and math.isfinite(m["q_tot"]) for m in a.metrics)


def test_exploration_stays_within_the_action_mask():
    env = PAIR_TASK.make_env(batch_size=[64], seed=0)
    parts = build_anchor(env, VDNAnchorConfig(hidden_size=16))  # eps = 1: every action random
    td = env.reset()
    mask = torch.zeros(64, 2, 5, dtype=torch.bool)
    mask[..., 3] = True
    mask[:, 1, 1] = True
    td["agents", "action_mask"] = mask
    action = parts.policy(td)["agents", "action"]
    assert (action[:, 0] == 3).all()
    assert set(action[:, 1].tolist()) == {1, 3}
    greedy = parts.qnet(td.clone())["agents", "action"]
    assert mask.gather(-1, greedy.unsqueeze(-1)).all()


def test_replay_batch_scales_the_reward_and_keeps_only_the_replay_keys():
    env = TINY_TASK.make_env(batch_size=[2], seed=0)
    cfg = VDNAnchorConfig(reward_loc=40.0, reward_scale=4.0)
    parts = build_anchor(env, cfg)
    data = env.rollout(3, parts.policy, break_when_any_done=False)  # [2, 3]
    raw = data["next", "reward"].clone()
    flat = replay_batch(data, parts.replay_keys, cfg)
    assert flat.batch_size == torch.Size([6])
    assert set(flat.keys(True, True)) == set(parts.replay_keys)
    torch.testing.assert_close(flat["next", "reward"], ((raw - 40.0) / 4.0).reshape(6, 1))
    assert torch.equal(data["next", "reward"], raw)  # the collector's data keep the raw reward


def test_qmix_mixer_reads_the_state_and_trains():
    result = _train(mixer="qmix", total_frames=40, eval_every_frames=None, evaluate=None)
    mixer = result.parts.mixer
    assert "state" in mixer.in_keys and ("next", "state") in result.parts.replay_keys
    assert [m["frames"] for m in result.metrics] == [20, 40]
    assert all(math.isfinite(m["loss"]) for m in result.metrics)


def test_build_anchor_rejects_an_env_without_the_needed_entries():
    env = TINY_TASK.make_env(batch_size=[2], seed=0).append_transform(
        RenameTransform(in_keys=["reward"], out_keys=["team_reward"])
    )
    with pytest.raises(ValueError, match="root team reward 'reward'"):
        build_anchor(env, VDNAnchorConfig())
    with pytest.raises(ValueError, match="expected a VDNAnchorConfig"):
        build_anchor(TINY_TASK.make_env(), {"mixer": "vdn"})


# -- training runs ---------------------------------------------------------------------------------
def test_same_seed_gives_identical_evaluations_and_parameters():
    a, b = _train(seed=3), _train(seed=3)
    assert a.evaluations == b.evaluations
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [m["loss"] for m in a.metrics] == [m["loss"] for m in b.metrics]
    c = _train(seed=4)
    assert any(not torch.equal(sa[k], _state(c)[k]) for k in sa)


def test_training_changes_the_greedy_policy_and_anneals_epsilon():
    env = TINY_TASK.make_env(batch_size=[2], seed=0)
    torch.manual_seed(3)
    init = {k: v.clone() for k, v in build_anchor(env, VDNAnchorConfig(**TINY)).loss.state_dict().items()}
    result = _train(seed=3, eps_anneal_frames=40)
    final = _state(result)
    online = [k for k in init if "target" not in k]
    assert online and all(not torch.equal(init[k], final[k]) for k in online if k.endswith("weight"))
    assert result.policy is result.parts.qnet
    assert [round(m["eps"], 6) for m in result.metrics] == [0.525, 0.05, 0.05]


def test_evaluation_runs_at_zero_every_eval_every_frames_and_at_the_end():
    calls = []

    def evaluate(policy):
        # greedy, no grad, on a forked RNG: drawing from it must not change the training run
        calls.append((exploration_type(), torch.is_grad_enabled(), policy))
        torch.rand(1000)
        return float(len(calls))

    result = _train(total_frames=100, eval_every_frames=40, evaluate=evaluate)
    assert [(f, e) for f, e, _ in result.evaluations] == [(0, 0), (40, 4), (80, 8), (100, 8)]
    assert [v for _, _, v in result.evaluations] == [1.0, 2.0, 3.0, 4.0]
    assert all(t == ExplorationType.DETERMINISTIC and not grad for t, grad, _ in calls)
    assert all(p is result.policy for _, _, p in calls)
    assert [m["frames"] for m in result.metrics] == [20, 40, 60, 80, 100]
    assert [m["episodes"] for m in result.metrics] == [0, 4, 4, 8, 8]
    assert math.isnan(result.metrics[0]["train_return"]) and math.isfinite(result.metrics[1]["train_return"])

    quiet = _train(total_frames=100, eval_every_frames=40, evaluate=None)
    assert quiet.evaluations == []
    sa, sb = _state(result), _state(quiet)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # evaluations do not perturb training


def test_training_on_task_i():
    task = make_task("navigation", "I")
    result = _train(task=task, total_frames=40, eval_every_frames=None, evaluate=None)
    assert [m["frames"] for m in result.metrics] == [20, 40]
    assert all(math.isfinite(m["loss"]) and math.isfinite(m["q_tot"]) for m in result.metrics)


# -- greedy return ---------------------------------------------------------------------------------
def _stop_policy():
    return TensorDictModule(
        lambda obs: torch.zeros(obs.shape[:-1], dtype=torch.long),
        in_keys=[("agents", "observation")],
        out_keys=[("agents", "action")],
    )


def test_greedy_return_is_deterministic_and_leaves_the_global_rng_alone():
    env = PAIR_TASK.make_env(batch_size=[2], seed=0)
    policy = build_anchor(env, VDNAnchorConfig(hidden_size=16)).qnet
    state = torch.random.get_rng_state()
    a = greedy_return(policy, PAIR_TASK, worlds=3, seed=7)
    b = greedy_return(policy, PAIR_TASK, worlds=3, seed=7)
    assert a == b and math.isfinite(a)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert greedy_return(policy, PAIR_TASK, worlds=3, seed=8) != a


def test_greedy_return_is_the_mean_return_of_the_first_episode():
    worlds, seed = 3, 5
    env = PAIR_TASK.make_env(batch_size=[worlds], seed=seed)
    with torch.no_grad():
        td = env.rollout(10, _stop_policy(), break_when_any_done=False)
    assert td["next", "done"][:, -1].all() and not td["next", "done"][:, :-1].any()
    expected = float(td["next", "reward"].sum(-2).mean())
    got = greedy_return(_stop_policy(), PAIR_TASK, worlds=worlds, seed=seed)
    assert got == pytest.approx(expected, rel=1e-6)
    # steps past the episode limit belong to a second episode: not counted
    longer = greedy_return(_stop_policy(), PAIR_TASK, worlds=worlds, seed=seed, max_steps=15)
    assert longer == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError, match="^worlds=0; expected an int >= 1"):
        greedy_return(_stop_policy(), PAIR_TASK, worlds=0)


def _charge_policy():
    """Each live agent attacks the highest-slot enemy in range, else walks east (toward the enemy
    side), else stops; a dead one takes the no-op."""

    def act(mask):
        preference = torch.zeros(mask.shape[-1])
        preference[:4] = torch.tensor([1.0, 2.0, 0.0, 0.0])  # no-op, stop, north, south
        preference[4] = 3.0  # east
        preference[6:] = 4.0 + torch.arange(mask.shape[-1] - 6)  # attacks
        return torch.where(mask, preference, -1.0).argmax(-1)

    return TensorDictModule(act, in_keys=[("agents", "action_mask")], out_keys=[("agents", "action")])


def test_greedy_outcomes_match_battles_played_one_at_a_time():
    """Oracle: each world replayed alone (unbatched env of seed ``seed + b``), step by step to its
    first end. World ``b`` of the batch is the battle of seed ``seed + b``."""
    from c3f.envs.skirmish.torchrl_env import SkirmishEnv

    task, worlds, seed = make_task("skirmish", "2s3z_vs_2s3z"), 3, 40
    keys = [("next", "win"), ("next", "ally_hp_loss")]
    policy = _charge_policy()
    got = greedy_outcomes(policy, task, worlds=worlds, seed=seed, final_keys=keys)
    expected = {"return": [], **{k: [] for k in keys}}
    ended = []
    for b in range(worlds):
        env = SkirmishEnv("2s3z_vs_2s3z", seed=seed + b)
        td, total = env.reset(), 0.0
        for _ in range(120):
            td = env.step(policy(td))
            total += float(td["next", "reward"])
            if td["next", "done"].item():
                break
            td = td["next"]
        ended.append(td["next", "done"].item())
        expected["return"].append(total)
        for k in keys:
            expected[k].append(float(td[k]))
    assert all(ended)  # the battles end, so the last-step values are the ends' metrics
    assert got["return"] == pytest.approx(expected["return"], rel=1e-5, abs=1e-5)
    for k in keys:
        assert got[k] == pytest.approx(expected[k], abs=1e-6)
    first = SkirmishEnv("2s3z_vs_2s3z", batch_size=[worlds], seed=seed).reset()
    assert all(
        torch.equal(first["state"][b], SkirmishEnv("2s3z_vs_2s3z", seed=seed + b).reset()["state"])
        for b in range(worlds)
    )
    assert greedy_return(policy, task, worlds=worlds, seed=seed) == pytest.approx(
        sum(got["return"]) / worlds, rel=1e-6
    )


def test_a_requested_stop_ends_the_anchor_after_its_poll():
    from c3f.stopping import StopRequested, clear_stop, request_stop

    polls = []

    def evaluate(policy):  # at frame 0: the stop is asked for before the first poll
        polls.append(len(polls))
        request_stop()
        return 0.0

    try:
        with pytest.raises(StopRequested, match="stopped the anchor after 20 of 60 frames"):
            _train(evaluate=evaluate)
    finally:
        clear_stop()
    assert polls == [0, 1]  # the first poll ran to its end (and its evaluation at 20 frames)
