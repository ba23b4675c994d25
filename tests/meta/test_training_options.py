"""The trainer options a short budget needs, each against a hand-computed or independent case:
n-step targets, k episodes per poll, gradient steps per episode, Polyak / hard target updates,
optimiser, DCG-S, potential-based shaping, greedy evaluation, bad values."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExcludeTransform
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import HardUpdate, SoftUpdate, ValueEstimators

from c3f.algorithms import DCG, DCGConfig
from c3f.envs import make_task
from c3f.meta import SubTaskTrainer, TrainerConfig, episode_seed, greedy_returns
from c3f.meta.training import make_target_updater, replay_item
from c3f.modules import CoordinationGraph, DCGValueNetwork
from c3f.objectives import DCGLoss
from c3f.objectives.dcg import n_step_target
from c3f.testing import RecordingDCG, fake_dcg_batch, params_equal

TINY = {"hidden_size": 8, "eps_anneal_steps": 50}  # the algorithm's
TINY_TRAINER = {"batch_episodes": 2, "buffer_episodes": 8, "target_update_episodes": 3}


def _nav(max_steps=5, name="I"):
    task = make_task("navigation", name)
    return task.replace_config(max_steps=max_steps)


def _dcg(**changes):
    return DCG(DCGConfig(**{**TINY, **changes}))


def _config(**changes):
    return TrainerConfig(**{**TINY_TRAINER, **changes})


# -- bad values --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("optimizer", "sgd"),
        ("value_estimator", "td2"),
        ("n_steps", 0),
        ("td_lambda", 1.5),
        ("state_value", 1),
        ("compile_max_plus", 1),
    ],
)
def test_bad_option_raises_naming_it(field, value):
    with pytest.raises(ValueError, match=field):
        DCGConfig(**{**TINY, field: value})


@pytest.mark.parametrize(
    "field, value",
    [
        ("episodes_per_poll", 0),
        ("updates_per_episode", 0),
        ("updates_per_episode", 1.5),
        ("target_update", "soft"),
        ("polyak_tau", 0.0),
        ("polyak_tau", 1.5),
        ("potential_shaping", -1.0),
        ("potential_shaping", float("nan")),
    ],
)
def test_bad_trainer_option_raises_naming_it(field, value):
    with pytest.raises(ValueError, match=field):
        TrainerConfig(**{**TINY_TRAINER, field: value})


def test_episodes_must_be_a_multiple_of_episodes_per_poll():
    with pytest.raises(ValueError, match=r"episodes=5; expected a multiple of episodes_per_poll=2"):
        SubTaskTrainer(_nav(), _dcg(), _config(episodes_per_poll=2), episodes=5, seed=0)


def test_shaping_needs_a_potential():
    with pytest.raises(ValueError, match="potential_shaping=1.0"):
        SubTaskTrainer(
            make_task("matrix", "climbing"), _dcg(), _config(potential_shaping=1.0), episodes=1, seed=0
        ).run()


def test_dcg_s_needs_a_state():
    with pytest.raises(ValueError, match="state_value=True"):
        _dcg(state_value=True).build(_nav().make_env().append_transform(ExcludeTransform("state")))


# -- n-step targets ---------------------------------------------------------------------------------
def test_n_step_target_on_a_three_step_episode_by_hand():
    g = 0.5
    r = torch.tensor([1.0, 2.0, 4.0])
    v = torch.tensor([10.0, 20.0, 40.0])  # V(s_1), V(s_2), V(s_3)
    truncated = torch.tensor([False, False, True])
    none = torch.zeros(3, dtype=torch.bool)
    # truncated end: bootstraps from V(s_3)
    y = n_step_target(r, v, truncated, none, gamma=g, n_steps=2)
    assert y.tolist() == [1 + g * 2 + g**2 * 20, 2 + g * 4 + g**2 * 40, 4 + g * 40]
    # terminated end: no bootstrap at the end
    y = n_step_target(r, v, truncated, truncated, gamma=g, n_steps=2)
    assert y.tolist() == [1 + g * 2 + g**2 * 20, 2 + g * 4, 4]
    # n = 1 is TD(0); n >= T is the Monte-Carlo return (+ bootstrap of a truncated end)
    assert n_step_target(r, v, truncated, none, gamma=g, n_steps=1).tolist() == (r + g * v).tolist()
    y = n_step_target(r, v, truncated, none, gamma=g, n_steps=7)
    assert y.tolist() == [1 + g * 2 + g**2 * 4 + g**3 * 40, 2 + g * 4 + g**2 * 40, 4 + g * 40]


def test_n_step_target_stops_at_an_episode_end_inside_the_sequence():
    g = 0.9
    r = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    v = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    done = torch.tensor([[False, True, False, False]])  # episode 1: steps 0-1 (terminated), episode 2: 2-3
    y = n_step_target(r, v, done, done, gamma=g, n_steps=3)
    expected = [1 + g * 2, 2, 3 + g * 4 + g**2 * 40, 4 + g * 40]
    assert torch.allclose(y, torch.tensor([expected]))


def test_n_step_target_bad_inputs():
    r = torch.zeros(3)
    b = torch.zeros(3, dtype=torch.bool)
    with pytest.raises(ValueError, match="n_steps=0"):
        n_step_target(r, r, b, b, gamma=0.9, n_steps=0)
    with pytest.raises(ValueError, match="done has shape"):
        n_step_target(r, r, b[:2], b, gamma=0.9, n_steps=2)
    with pytest.raises(ValueError, match="terminated has dtype"):
        n_step_target(r, r, b, r, gamma=0.9, n_steps=2)


def _loss(value_type, **hp):
    torch.manual_seed(0)
    net = DCGValueNetwork(4, 3, CoordinationGraph.full(3), hidden_size=8)
    loss = DCGLoss(net, delay_value=False)  # bootstraps from the online parameters
    loss.make_value_estimator(value_type, gamma=0.9, **hp)
    return loss


def test_dcg_loss_nstep_1_is_td0_and_nstep_T_is_td1():
    torch.manual_seed(1)
    batch = fake_dcg_batch(3, 5, n_agents=3, n_actions=3, observation_size=4)
    td0 = _loss(ValueEstimators.TD0)(batch.clone())
    one = _loss("nstep", n_steps=1)(batch.clone())
    assert torch.allclose(td0["loss"], one["loss"]) and torch.allclose(
        td0["target_value"], one["target_value"]
    )
    td1 = _loss(ValueEstimators.TD1)(batch.clone())
    full = _loss("nstep", n_steps=5)(batch.clone())
    assert torch.allclose(td1["loss"], full["loss"]) and torch.allclose(
        td1["target_value"], full["target_value"]
    )
    three = _loss("nstep", n_steps=3)(batch.clone())
    assert not torch.allclose(three["target_value"], one["target_value"])


@pytest.mark.parametrize("estimator", ["td0", "nstep", "td_lambda"])
def test_config_reaches_the_value_estimator(estimator):
    parts = _dcg(value_estimator=estimator, n_steps=4, td_lambda=0.7).build(_nav().make_env())
    est = parts.loss.value_estimator
    if estimator == "nstep":
        assert est.n_steps == 4 and est.gamma == 0.99
    elif estimator == "td_lambda":
        assert type(est).__name__ == "TDLambdaEstimator" and float(est.lmbda) == pytest.approx(0.7)
    else:
        assert type(est).__name__ == "TD0Estimator"


# -- k episodes per poll ------------------------------------------------------------------------------
def test_k_episodes_per_poll_equal_k_single_polls_on_the_same_seeds():
    """A poll of k worlds (world i seeded episode_seed(seed, first) + i) == k one-world episodes
    on those seeds, with the same (greedy, not yet trained) policy."""
    task = _nav(6)
    greedy = {"eps_start": 0.0, "eps_end": 0.0}
    algorithm = _dcg(**greedy)
    config = _config(batch_episodes=8, episodes_per_poll=3)  # no learning within 6 episodes
    result = SubTaskTrainer(task, algorithm, config, episodes=6, seed=0).run()
    stored = result.replay_buffer.storage[:6]
    torch.manual_seed(0)  # the trainer builds its components right after seeding with its seed
    parts = _dcg(**greedy).build(task.make_env())
    assert params_equal(parts.loss.value_network_params.data, result.params)
    for episode in range(6):
        first, i = divmod(episode, 3)
        env = parts.acting_env(task.make_env(), 6)
        env.set_seed(episode_seed(0, 3 * first) + i)
        with set_exploration_type(ExplorationType.RANDOM):  # as the collector; epsilon is 0
            rollout = env.rollout(6, parts.policy, break_when_any_done=False)
        assert torch.equal(rollout["agents", "action"], stored["agents", "action"][episode])
        assert torch.allclose(rollout["next", "reward"].sum(), torch.tensor(result.episode_returns[episode]))


def test_k_per_poll_metrics_epsilon_and_checkpoint_resume(tmp_path):
    algorithm = _dcg()
    config = _config(episodes_per_poll=2, updates_per_episode=2, target_update="polyak", polyak_tau=0.1)
    full = SubTaskTrainer(_nav(), algorithm, config, episodes=8, seed=1).run()
    rows = full.episode_metrics
    assert len(rows) == 8 and [r["length"] for r in rows] == [5.0] * 8
    # epsilon is that of the poll: 1 - 0.95 * (10 steps per poll) / 50
    assert [round(r["epsilon"], 3) for r in rows[::2]] == [1.0, 0.81, 0.62, 0.43]
    assert rows[0]["epsilon"] == rows[1]["epsilon"]
    # learning starts once 2 episodes are stored, i.e. in the first poll
    assert all(r["q_value"] == r["q_value"] and r["grad_norm"] > 0 for r in rows)
    path = tmp_path / "ck.pt"
    SubTaskTrainer(
        _nav(), algorithm, config, episodes=4, seed=1, checkpoint_path=path, checkpoint_every=2
    ).run()
    resumed = SubTaskTrainer(
        _nav(), algorithm, config, episodes=8, seed=1, checkpoint_path=path, checkpoint_every=2
    ).run()
    assert params_equal(full.params, resumed.params) and full.episode_returns == resumed.episode_returns


# -- gradient steps per episode ---------------------------------------------------------------------------
@pytest.mark.parametrize("k, updates", [(1, 3), (2, 2)])
def test_gradient_steps_per_episode(k, updates):
    algorithm = RecordingDCG(DCGConfig(**TINY))
    SubTaskTrainer(
        _nav(), algorithm, _config(episodes_per_poll=k, updates_per_episode=updates), episodes=6, seed=0
    ).run()
    polls_learning = [first for first in range(0, 6, k) if first + k >= TINY_TRAINER["batch_episodes"]]
    assert algorithm.loss_calls == len(polls_learning) * k * updates


def test_more_gradient_steps_change_the_result():
    one = SubTaskTrainer(_nav(), _dcg(), _config(), episodes=4, seed=0).run()
    two = SubTaskTrainer(_nav(), _dcg(), _config(updates_per_episode=2), episodes=4, seed=0).run()
    assert not params_equal(one.params, two.params)


# -- target updates -----------------------------------------------------------------------------------------
def test_polyak_tau_1_equals_a_hard_copy_every_episode():
    hard, polyak = RecordingDCG(DCGConfig(**TINY)), RecordingDCG(DCGConfig(**TINY))
    a = SubTaskTrainer(_nav(), hard, _config(target_update_episodes=1), episodes=5, seed=0).run()
    polyak_config = _config(target_update="polyak", polyak_tau=1.0)
    b = SubTaskTrainer(_nav(), polyak, polyak_config, episodes=5, seed=0).run()
    assert params_equal(a.params, b.params)
    assert params_equal(
        hard.parts.loss.target_value_network_params.data, polyak.parts.loss.target_value_network_params.data
    )
    assert params_equal(polyak.parts.loss.target_value_network_params.data, b.params)


def test_polyak_moves_the_target_by_tau():
    """After one gradient step, target = (1 - tau) * init + tau * online."""
    tau = 0.25
    config = _config(batch_episodes=2, target_update="polyak", polyak_tau=tau)
    algorithm = RecordingDCG(DCGConfig(**TINY))
    result = SubTaskTrainer(
        _nav(), algorithm, config, episodes=2, seed=0
    ).run()  # one gradient step, at episode 2
    assert algorithm.loss_calls == 1
    torch.manual_seed(0)
    init = _dcg().build(_nav().make_env()).loss.value_network_params.data
    target = algorithm.parts.loss.target_value_network_params.data
    for key in init.keys(True, True):
        assert torch.allclose(target[key], (1 - tau) * init[key] + tau * result.params[key], atol=1e-6)


def test_the_trainer_config_picks_the_target_updater():
    """The trainer builds the target schedule from its config (not the algorithm's components)."""
    parts = _dcg().build(_nav().make_env())
    hard = make_target_updater(parts.loss, _config(target_update_episodes=3))
    # torchrl's HardUpdate copies every (interval + 1) steps: a copy every 3 episodes
    assert isinstance(hard, HardUpdate) and hard.value_network_update_interval == 2
    soft = make_target_updater(parts.loss, _config(target_update="polyak", polyak_tau=0.25))
    assert isinstance(soft, SoftUpdate) and soft.eps == pytest.approx(1 - 0.25)


# -- optimiser and DCG-S --------------------------------------------------------------------------------------
def test_optimizer_choice():
    parts = _dcg(optimizer="adam", lr=1e-3, optim_eps=1e-6).build(_nav().make_env())
    assert isinstance(parts.optimizer, torch.optim.Adam)
    assert (parts.optimizer.param_groups[0]["lr"], parts.optimizer.param_groups[0]["eps"]) == (1e-3, 1e-6)
    adam = SubTaskTrainer(_nav(), _dcg(optimizer="adam"), _config(), episodes=3, seed=0).run()
    rms = SubTaskTrainer(_nav(), _dcg(), _config(), episodes=3, seed=0).run()
    assert not params_equal(adam.params, rms.params)


def test_dcg_s_state_value_head_is_trained():
    algorithm = RecordingDCG(DCGConfig(**{**TINY, "state_value": True}))
    result = SubTaskTrainer(_nav(), algorithm, _config(), episodes=3, seed=0).run()
    assert algorithm.parts.loss.value_network.state_value_head is not None
    names = algorithm.parts.loss.value_network.parameter_groups()["state_value"]
    state_keys = [tuple(name.split(".")) for name in names]
    assert state_keys and all(k in result.params.keys(True, True) for k in state_keys)
    torch.manual_seed(0)
    init = _dcg(state_value=True).build(_nav().make_env()).loss.value_network_params.data
    assert any(not torch.equal(init[k], result.params[k]) for k in state_keys)


# -- potential-based shaping ---------------------------------------------------------------------------------
def test_shaped_learning_signal_by_hand():
    """Stored reward = (r + k (gamma Phi(s') - Phi(s))) * scale + loc; Phi(s') = 0 at a termination;
    gamma is the algorithm's."""
    algorithm = _dcg(gamma=0.5)
    config = _config(potential_shaping=2.0, reward_scale=0.1, reward_loc=-1.0)
    parts = algorithm.build(_nav().make_env())
    episode = TensorDict(
        {
            "potential": torch.tensor([[-4.0], [-3.0], [-1.0]]),
            "next": TensorDict(
                {
                    "reward": torch.tensor([[10.0], [20.0], [30.0]]),
                    "potential": torch.tensor([[-3.0], [-1.0], [-7.0]]),
                    "terminated": torch.tensor([[False], [False], [True]]),
                    "truncated": torch.zeros(3, 1, dtype=torch.bool),
                },
                [3],
            ),
        },
        [3],
    )
    item = replay_item(episode, parts, config, algorithm.config.gamma, 5)
    shaped = [10 + 2 * (0.5 * -3 + 4), 20 + 2 * (0.5 * -1 + 3), 30 + 2 * (0 + 1)]
    expected = [x * 0.1 - 1 for x in shaped] + [0.0, 0.0]  # padded to 5
    assert torch.allclose(item["next", "reward"].squeeze(-1), torch.tensor(expected))


def test_shaping_keeps_the_recorded_returns_and_changes_learning():
    plain = SubTaskTrainer(_nav(name="1x1"), _dcg(), _config(), episodes=4, seed=0).run()
    shaped = SubTaskTrainer(
        _nav(name="1x1"), _dcg(), _config(potential_shaping=100.0), episodes=4, seed=0
    ).run()
    # the first two episodes are collected before any learning, with the same init and RNG
    assert plain.episode_returns[:2] == shaped.episode_returns[:2]
    assert not params_equal(plain.params, shaped.params)


# -- greedy evaluation ----------------------------------------------------------------------------------------
def test_greedy_returns_equal_one_world_greedy_rollouts():
    task = _nav(4)
    algorithm = _dcg()
    result = SubTaskTrainer(task, algorithm, _config(), episodes=3, seed=2).run()
    returns = greedy_returns(algorithm, result.params, task, worlds=3, seed=11)
    assert returns == greedy_returns(algorithm, result.params, task, worlds=3, seed=11)
    parts = algorithm.build(task.make_env())
    parts.loss.value_network_params.data.update_(result.params)
    for i in range(3):
        env = parts.acting_env(task.make_env(), 4)
        env.set_seed(11 + i)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(4, parts.policy, break_when_any_done=False)
        assert float(rollout["next", "reward"].sum()) == pytest.approx(returns[i], rel=1e-6)


def _ending_early(max_steps=5):
    """1 robot, random crashes, no substitute: episodes end early (terminated) and at different steps."""
    return make_task("navigation", "1x1").replace_config(
        max_steps=max_steps, crash_rate=0.4, substitute_type=None
    )


def test_episodes_that_end_early_leave_nothing_for_the_next_poll():
    task = _ending_early()
    greedy = {"eps_start": 0.0, "eps_end": 0.0}
    config = _config(batch_episodes=8, episodes_per_poll=2)  # no learning within 8 episodes
    result = SubTaskTrainer(task, _dcg(**greedy), config, episodes=8, seed=0).run()
    lengths = [int(m["length"]) for m in result.episode_metrics]
    assert min(lengths) < 5  # some episodes terminate early
    torch.manual_seed(0)
    parts = _dcg(**greedy).build(task.make_env())
    for episode in range(8):
        first, i = divmod(episode, 2)
        env = parts.acting_env(task.make_env(), 5)
        env.set_seed(episode_seed(0, 2 * first) + i)
        with set_exploration_type(ExplorationType.RANDOM):
            rollout = env.rollout(5, parts.policy, break_when_any_done=True)
        assert rollout.shape[0] == lengths[episode], episode


@pytest.mark.parametrize("k", [1, 2])
def test_resume_is_exact_with_episodes_that_end_early(tmp_path, k):
    algorithm, config = _dcg(), _config(episodes_per_poll=k)
    full = SubTaskTrainer(_ending_early(), algorithm, config, episodes=8, seed=3).run()
    path = tmp_path / "ck.pt"
    for stop in (2, 6, 8):
        part = SubTaskTrainer(
            _ending_early(), algorithm, config, episodes=stop, seed=3, checkpoint_path=path
        ).run()
    assert params_equal(full.params, part.params) and full.episode_returns == part.episode_returns


def test_a_checkpoint_of_another_poll_size_is_refused(tmp_path):
    path = tmp_path / "ck.pt"
    SubTaskTrainer(
        _nav(), _dcg(), _config(episodes_per_poll=2), episodes=2, seed=0, checkpoint_path=path
    ).run()
    with pytest.raises(ValueError, match="episodes_per_poll=2; this run has episodes_per_poll=1"):
        SubTaskTrainer(_nav(), _dcg(), _config(), episodes=4, seed=0, checkpoint_path=path).run()


def test_episode_collector_acts_with_the_policy_it_is_given():
    from tensordict.nn import TensorDictModuleBase, TensorDictSequential

    from c3f.meta.training import episode_collector

    class StopWorldZero(TensorDictModuleBase):
        in_keys = [("agents", "action")]
        out_keys = [("agents", "action")]

        def forward(self, td):
            action = td.get(("agents", "action")).clone()
            action[0] = 0
            return td.set(("agents", "action"), action)

    task = make_task("navigation", "2x2")
    algorithm = DCG(DCGConfig(hidden_size=8))  # epsilon 1 at the start: random actions
    env = task.make_env(batch_size=[3])
    parts = algorithm.build(env)
    for policy, stopped in ((None, False), (TensorDictSequential(parts.policy, StopWorldZero()), True)):
        torch.manual_seed(0)
        collector = episode_collector(parts, env, 10, 3, policy=policy)
        collector.env.set_seed(5, static_seed=True)
        data = next(iter(collector))
        collector.shutdown()
        actions = data["agents", "action"][0]
        assert bool((actions == 0).all()) is stopped
        # the env executed the actions: world 0's robots stay where they started iff they stop
        layout = task.config.state_layout()["robots"]
        start, end = data["state"][0, 0, layout], data["next", "state"][0, -1, layout]
        assert torch.equal(start, end) is stopped
        assert not (data["agents", "action"][1:] == 0).all()
