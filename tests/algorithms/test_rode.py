"""RODE: k-means against brute force, the role spaces by hand, acting step by step (roles held c
steps, actions within the role), both TD terms against loops over the step-by-step network, the
clustering's bookkeeping, roles carried by the parameters; the shared contract is in
``test_conformance.py``."""

import itertools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from c3f.algorithms import make_algorithm
from c3f.envs import make_task
from c3f.meta import PopulationTrainer, SubTaskTrainer, TrainerConfig
from c3f.meta.training import make_target_updater
from c3f.modules.rode import actions_in_no_role, kmeans, other_agents_actions, role_action_spaces

TASK = make_task("skirmish", "2s3z_vs_2s3z").replace_config(episode_limit=12)
TRAINER = TrainerConfig(batch_episodes=2, buffer_episodes=8, episodes_per_poll=2, target_update="polyak")


def rode(**config):
    return make_algorithm("rode", hidden_size=8, **config)


def _sse(points, labels):
    return sum(((points[labels == j] - points[labels == j].mean(0)) ** 2).sum() for j in set(labels.tolist()))


@pytest.mark.parametrize("seed", range(4))
def test_kmeans_finds_the_brute_force_partition_of_separated_groups(seed):
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]])
    sizes = (3, 2, 2)
    points = torch.cat(
        [c + 0.5 * torch.randn(n, 2, generator=g) for c, n in zip(centres, sizes, strict=True)]
    )
    labels = kmeans(points, 3, seed=seed)
    best = min(
        (torch.tensor(lab) for lab in itertools.product(range(3), repeat=7) if len(set(lab)) == 3),
        key=lambda lab: float(_sse(points.double(), lab)),
    )
    same = labels[:, None] == labels[None, :]
    torch.testing.assert_close(same, best[:, None] == best[None, :])
    rng = torch.random.get_rng_state()
    assert torch.equal(kmeans(points, 3, seed=seed), labels)  # deterministic
    assert torch.equal(torch.random.get_rng_state(), rng)  # the global RNG is not touched
    with pytest.raises(ValueError, match=r"k=10; expected an int in \[1, 7\]"):
        kmeans(points, 10)


@pytest.mark.parametrize("seed", range(3))
def test_kmeans_ends_at_a_fixed_point_of_lloyds_steps(seed):
    # unstructured points: every point is nearest to the mean of its own cluster
    points = torch.rand(40, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    labels = kmeans(points, 4, seed=seed)
    means = torch.stack([points[labels == j].mean(0) for j in range(4)])
    assert torch.equal(torch.cdist(points, means).argmin(1), labels)


def test_role_action_spaces_by_hand():
    # SMAC layout: 0 no-op, 1 stop, 2-5 moves, 6-10 attacks
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 2, 2, 3, 3, 3])
    spaces = role_action_spaces(labels, 4, "smac").int().tolist()
    # {no-op, stop}: nothing beyond them, dropped; {north, south}: two, kept (+ no-op);
    # {east, west, attack 0, 1}: four, + no-op/stop/moves; {attacks 2-4}: three, + no-op/stop/moves
    assert spaces == [
        [1, 0, 1, 1, 0, 0, 0, 0, 0, 0, 0],
        [1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0],
        [1, 1, 1, 1, 1, 1, 0, 0, 1, 1, 1],
    ]
    # the plain clusters, repeated up to three roles as RODE repeats them
    assert role_action_spaces(torch.tensor([0, 0, 1, 1, 1]), 2, "clusters").int().tolist() == [
        [1, 1, 0, 0, 0],
        [0, 0, 1, 1, 1],
        [1, 1, 0, 0, 0],
        [0, 0, 1, 1, 1],
    ]
    # nothing beyond no-op and stop anywhere: one role of every action
    assert role_action_spaces(torch.tensor([0, 0, 1, 1, 1, 1]), 2, "smac").int().tolist() == [[1] * 6] * 4
    with pytest.raises(ValueError, match="rule='kmeans'; expected one of"):
        role_action_spaces(labels, 4, "kmeans")


@pytest.mark.parametrize("seed", range(5))
def test_actions_in_no_role_against_a_loop_over_the_actions(seed):
    g = torch.Generator().manual_seed(seed)
    spaces = (torch.rand(5, 9, generator=g) < 0.3).float()
    active = (torch.rand(5, generator=g) < 0.6).float()
    expected = [a for a in range(9) if not any(spaces[r, a] == 1 and active[r] == 1 for r in range(5))]
    assert actions_in_no_role(spaces, active) == expected


def test_the_smac_rule_leaves_a_single_attack_in_no_role():
    # the attack on enemy 2 (action 8) is a cluster of its own: the smac rule drops it, the plain
    # clusters keep it
    labels = torch.tensor([0, 0, 1, 1, 1, 1, 2, 2, 3, 2, 2])
    for rule, uncovered in (("smac", [8]), ("clusters", [])):
        spaces = role_action_spaces(labels, 4, rule)
        assert actions_in_no_role(spaces, torch.ones(spaces.shape[0])) == uncovered, rule
    with pytest.raises(ValueError, match=r"role_active of shape \(2,\); expected \[R, A\] and \[R\]"):
        actions_in_no_role(torch.ones(3, 4), torch.ones(2))


def test_other_agents_actions_in_slot_order():
    one_hot = torch.eye(4)[torch.tensor([[3, 1, 0]])]  # [1, 3 agents, 4 actions]
    out = other_agents_actions(one_hot)
    assert out.shape == (1, 3, 8)
    for i in range(3):
        expected = torch.cat([one_hot[0, j] for j in range(3) if j != i])
        assert torch.equal(out[0, i], expected)


def _clustered(parts, seed=0):
    """Gives the components three distinct roles (as after a clustering): a restricted action space
    per role, so acting has something to restrict."""
    agents = parts.loss.value_network_params.data.get("agents")
    torch.manual_seed(seed)
    slots, d = agents.get("role_latent").shape
    spaces = torch.ones(slots, 11)
    spaces[:3] = 0.0
    spaces[0, [0, 1, 2, 3]] = 1.0  # no-op, stop, north, south
    spaces[1, [0, 1, 4, 5, 6, 7]] = 1.0
    spaces[2, [0, 8, 9, 10]] = 1.0
    agents.get("role_spaces").copy_(spaces)
    agents.get("role_latent").copy_(torch.randn(slots, d))
    agents.get("action_repr").copy_(torch.randn(11, d))
    agents.get("role_active").copy_((torch.arange(slots) < 3).float())
    parts.loss.value_network_params.data.get(("clustering", "clustered")).fill_(1.0)


def test_acting_holds_each_role_c_steps_and_acts_within_it():
    torch.manual_seed(0)
    parts = rode(role_interval=3).build(TASK.make_env())
    _clustered(parts)
    env = parts.acting_env(TASK.make_env(batch_size=[3], seed=4), 12)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(12, parts.policy, break_when_any_done=False)
    role, value = td["agents", "role"], td["agents", "role_value"]  # [3, 12, 5], [3, 12, 5, 4]
    chosen = td["role_selected"].squeeze(-1)
    first = td["is_init"].squeeze(-1)
    for b in range(3):
        since = 0
        for t in range(12):
            since = 0 if first[b, t] else since + 1
            assert bool(chosen[b, t]) == (since % 3 == 0), (b, t)
            if chosen[b, t]:  # the greedy role among the existing three
                assert torch.equal(role[b, t], value[b, t].argmax(-1)) and int(role[b, t].max()) <= 2
            else:
                assert torch.equal(role[b, t], role[b, t - 1])
    spaces = parts.params["agents", "role_spaces"] > 0.5
    available = td["agents", "action_mask"]
    allowed = spaces[role] & available
    allowed = torch.where(allowed.any(-1, keepdim=True), allowed, available)
    action = td["agents", "action"]
    assert allowed.gather(-1, action.unsqueeze(-1)).all()
    # greedy within the allowed actions, on the acting role's values
    values = (
        td["agents", "role_action_values"]
        .gather(-2, role[..., None, None].expand(*role.shape, 1, 11))
        .squeeze(-2)
    )
    torch.testing.assert_close(values, td["agents", "action_value"])
    assert torch.equal(action, values.masked_fill(~allowed, float("-inf")).argmax(-1))
    # exploring with epsilon 1: random roles, but only existing ones, still held between choices
    parts.exploration.eps.fill_(1.0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(12, parts.policy, break_when_any_done=False)
    roles = td["agents", "role"]
    assert set(roles.unique().tolist()) == {0, 1, 2}
    held = ~td["role_selected"].squeeze(-1)[:, 1:]
    assert torch.equal(roles[:, 1:][held], roles[:, :-1][held])


def test_an_agent_whose_role_leaves_no_available_action_chooses_among_all_available():
    from c3f.modules.rode import RoleActionValues

    torch.manual_seed(0)
    parts = rode().build(TASK.make_env())
    _clustered(parts)
    agents = parts.policy.value_network.module[0]
    module = RoleActionValues(agents, ("agents", "action_mask"))
    available = torch.zeros(2, 11, dtype=torch.bool)
    available[:, 1:6] = True  # alive, no enemy in range
    td = TensorDict(
        {
            "agents": TensorDict(
                {
                    "role": torch.tensor([2, 0]),
                    "action_mask": available,
                    "role_action_values": torch.randn(2, 5, 11),
                },
                [2],
            )
        },
        [],
    )
    allowed = module(td)["agents", "role_action_mask"]
    assert torch.equal(allowed[0], available[0])  # role 2: attacks 2-4 and the no-op, none available
    assert allowed[1].tolist() == [False, True, True, True] + [False] * 7  # role 0 within the available


def _oracle(parts, batch, gamma, c):
    """Both TD terms by loops: the network stepped one step at a time from each episode's start."""
    net = parts.loss.value_network
    agents, mixer, role_mixer = net.agents, net.mixer, net.role_mixer
    mask = batch["collector", "mask"]
    action_errors, role_errors = [], []
    with torch.no_grad():
        for b in range(batch.shape[0]):
            ep = batch[b]
            length = int(mask[b].sum())
            h = torch.zeros(5, agents.encoder.hidden_size)
            hr = torch.zeros_like(h)
            now, after = [], []
            for t in range(length):
                step = TensorDict(
                    {
                        "agents": TensorDict(
                            {
                                "observation": ep["agents", "observation"][t],
                                "prev_action": ep["agents", "prev_action"][t],
                                "rnn_hidden": h,
                                "role_rnn_hidden": hr,
                            },
                            [5],
                        ),
                        "is_init": ep["is_init"][t],
                    },
                    [],
                )
                out = agents(step)
                h, hr = out["next", "agents", "rnn_hidden"], out["next", "agents", "role_rnn_hidden"]
                now.append(out)
                nxt = TensorDict(
                    {
                        "agents": TensorDict(
                            {
                                "observation": ep["next", "agents", "observation"][t],
                                "prev_action": ep["next", "agents", "prev_action"][t],
                                "rnn_hidden": h,
                                "role_rnn_hidden": hr,
                            },
                            [5],
                        ),
                        "is_init": torch.zeros(1, dtype=torch.bool),
                    },
                    [],
                )
                after.append(agents(nxt))
            role, action = ep["agents", "role"], ep["agents", "action"]
            reward = ep["next", "reward"].squeeze(-1)
            term = ep["next", "terminated"].squeeze(-1)
            for t in range(length):
                rav = now[t]["agents", "role_action_values"]  # [5, R, A]
                q = torch.stack([rav[i, role[t, i], action[t, i]] for i in range(5)])
                q_tot = mixer(q, ep["state"][t])
                next_role = role[t + 1] if t + 1 < length else role[t]
                nrav = after[t]["agents", "role_action_values"]
                avail = ep["next", "agents", "action_mask"][t]
                v = torch.stack(
                    [nrav[i, next_role[i]].masked_fill(~avail[i], -torch.inf).max() for i in range(5)]
                )
                y = reward[t] + gamma * (~term[t]) * mixer(v, ep["next", "state"][t])
                action_errors.append((q_tot - y) ** 2)
                if ep["role_selected"][t]:
                    n = min(c, length - t)
                    g = sum(gamma**j * reward[t + j] for j in range(n))
                    last = t + n - 1
                    best = after[last]["agents", "role_value"].max(-1).values  # [5]
                    boot = role_mixer(best, ep["next", "state"][last])
                    rq = torch.stack([now[t]["agents", "role_value"][i, role[t, i]] for i in range(5)])
                    y_role = g + gamma**n * (~term[last]) * boot
                    role_errors.append((role_mixer(rq, ep["state"][t]) - y_role) ** 2)
    return torch.stack(action_errors).mean(), torch.stack(role_errors).mean()


@pytest.mark.parametrize("c", [1, 5, 7])
def test_both_td_terms_against_loops_over_the_stepped_network(c):
    algorithm = rode(role_interval=c, gamma=0.9)
    result = SubTaskTrainer(TASK, algorithm, TRAINER, episodes=4, seed=1).run()
    batch = result.replay_buffer[:4].clone()
    # episodes of different lengths (padding after them), one ending in a defeat or win at step 6
    batch["collector", "mask"][1, 7:] = False
    batch["collector", "mask"][2, 10:] = False
    for key in ("terminated", "done"):
        batch["next", key][1, 6] = True
    torch.manual_seed(0)
    parts = algorithm.build(TASK.make_env())
    make_target_updater(parts.loss, TRAINER)
    _clustered(parts, seed=2)  # three restricted roles, as after a clustering
    parts.load_params(result.params.exclude("agents", "clustering"))  # ... and the trained mixers
    parts.target_params.data.update_(parts.params.data)  # online == target: the oracle has one network
    out = parts.loss(batch)
    action_loss, role_loss = _oracle(parts, batch, 0.9, c)
    torch.testing.assert_close(out["loss_role"], role_loss, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(
        out["loss"] - out["loss_role"] - out["loss_action_model"], action_loss, rtol=1e-4, atol=1e-6
    )
    assert out["loss_action_model"] == 0  # clustered: the representations are no longer trained


def test_the_clustering_runs_once_after_its_steps_and_reaches_the_targets():
    torch.manual_seed(0)
    parts = rode(role_update_steps=100).build(TASK.make_env())
    make_target_updater(parts.loss, TRAINER)
    params, target = parts.params.data, parts.target_params.data
    before = params.clone()
    parts.collected(60)
    assert params["clustering", "frames_seen"] == 60 and params["clustering", "clustered"] == 0
    assert torch.equal(params["agents", "role_spaces"], before["agents", "role_spaces"])
    parts.collected(50)  # 110 >= 100: cluster now
    assert params["clustering", "clustered"] == 1 and target["clustering", "clustered"] == 1
    reps = parts.loss.value_network.action_model.representations()
    torch.testing.assert_close(params["agents", "action_repr"], reps)
    spaces, active = params["agents", "role_spaces"], params["agents", "role_active"]
    r = int(active.sum())
    assert r >= 3 and spaces[:r, 0].all()  # every role has the no-op
    torch.testing.assert_close(
        params["agents", "role_latent"][:r], spaces[:r] @ reps / spaces[:r].sum(-1, keepdim=True)
    )
    for key in ("action_repr", "role_latent", "role_spaces", "role_active"):
        assert torch.equal(target["agents", key], params["agents", key])
    snapshot = params.clone()
    with torch.no_grad():
        for p in parts.loss.value_network.action_model.parameters():
            p.add_(1.0)  # new representations would cluster differently ...
    parts.collected(1000)  # ... but the clustering ran already
    assert torch.equal(params["agents", "role_spaces"], snapshot["agents", "role_spaces"])
    assert torch.equal(params["agents", "role_latent"], snapshot["agents", "role_latent"])


def test_the_roles_travel_with_the_parameters():
    algorithm = rode(role_update_steps=30)
    result = SubTaskTrainer(TASK, algorithm, TRAINER, episodes=4, seed=3).run()
    assert result.params["clustering", "clustered"] == 1
    fresh = algorithm.build(TASK.make_env())
    make_target_updater(fresh.loss, TRAINER)
    fresh.load_params(result.params)
    # the acting modules read the loaded roles (the policy and the loss share the buffers)
    acting = fresh.policy.value_network
    assert torch.equal(acting.module[0].role_spaces, result.params["agents", "role_spaces"])
    assert torch.equal(acting.module[2].agents_ref[0].role_spaces, result.params["agents", "role_spaces"])


def test_population_training_refuses_rode():
    with pytest.raises(ValueError, match="algorithm='rode' cannot be trained as a population"):
        PopulationTrainer(TASK, rode(), TRAINER, episodes=2, seeds=[0, 1])
    from c3f.envs import task_sequence
    from c3f.meta import PopulationMetaLearner

    with pytest.raises(ValueError, match="algorithm='rode' cannot be trained as a population"):
        PopulationMetaLearner(task_sequence("skirmish", "symmetric:2s3z_vs_2s3z"), rode(), seeds=[0, 1])
