"""The conformance suite: what every algorithm of the registry must do, run for each of them.

A new algorithm is registered in ``c3f.algorithms.ALGORITHMS`` and gets all of these for free:
key renaming via ``set_keys``, an input the loss does not mutate, target parameters without
gradient, a state_dict round trip, ``functional_loss`` equal to ``forward`` (what MAML calls),
parameter groups that cover every parameter once, a short Collector run with valid actions, a
resume that is bit-identical to an uninterrupted run, and a learning smoke test on one robot.
"""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType

from c3f.algorithms import ALGORITHMS, Algorithm, make_algorithm
from c3f.envs import make_task
from c3f.envs.navigation.policies import reference_returns
from c3f.evaluation import normalised_score
from c3f.meta import SubTaskTrainer, TrainerConfig, greedy_returns
from c3f.meta.maml import parameter_group_map
from c3f.meta.presets import navigation_q_learning_settings, navigation_trainer_config
from c3f.meta.training import episode_collector, make_target_updater
from c3f.testing import params_equal

NAMES = sorted(ALGORITHMS)
TASK = make_task("navigation", "2x2").replace_config(max_steps=6)
TRAINER = TrainerConfig(batch_episodes=2, buffer_episodes=8, episodes_per_poll=2, target_update="polyak")


def build(name: str, seed: int = 0, **config):
    torch.manual_seed(seed)
    algorithm = make_algorithm(name, hidden_size=8, **config)
    parts = algorithm.build(TASK.make_env())
    make_target_updater(parts.loss, TRAINER)
    return algorithm, parts


def replay_batch(name: str) -> torch.Tensor:
    """Two stored episodes, as the trainer stores them."""
    result = SubTaskTrainer(TASK, make_algorithm(name, hidden_size=8), TRAINER, episodes=2, seed=3).run()
    return result.replay_buffer[:2]


@pytest.fixture(scope="module", params=NAMES)
def name_and_batch(request):
    return request.param, replay_batch(request.param)


def test_registry_names_match_classes():
    for name, cls in ALGORITHMS.items():
        assert issubclass(cls, Algorithm) and cls.name == name
        assert type(cls().config) is cls.config_class


def test_set_keys_renames_what_the_loss_reads(name_and_batch):
    name, batch = name_and_batch
    _, parts = build(name)
    expected = parts.loss(batch)["loss"]
    renamed = batch.clone()
    renamed.rename_key_(("next", "reward"), ("next", "team_reward"))
    renamed.rename_key_(("collector", "mask"), ("collector", "valid"))
    parts.loss.set_keys(reward="team_reward", mask=("collector", "valid"))
    assert ("next", "team_reward") in parts.loss.in_keys
    torch.testing.assert_close(parts.loss(renamed)["loss"], expected)


def test_loss_does_not_mutate_its_input(name_and_batch):
    name, batch = name_and_batch
    _, parts = build(name)
    before = batch.clone()
    parts.loss(batch)
    assert set(batch.keys(True, True)) == set(before.keys(True, True))
    assert all(torch.equal(batch[k], before[k]) for k in before.keys(True, True))


def test_target_parameters_get_no_gradient(name_and_batch):
    name, batch = name_and_batch
    _, parts = build(name)
    parts.loss(batch)["loss"].backward()
    assert all(p.grad is None for p in parts.target_params.values(True, True))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in parts.params.values(True, True))


def test_state_dict_round_trip(name_and_batch):
    name, batch = name_and_batch
    _, parts = build(name, seed=0)
    _, other = build(name, seed=1)
    assert not torch.isclose(parts.loss(batch)["loss"], other.loss(batch)["loss"])
    other.loss.load_state_dict(parts.loss.state_dict())
    torch.testing.assert_close(other.loss(batch)["loss"], parts.loss(batch)["loss"])


def test_functional_loss_is_forward(name_and_batch):
    name, batch = name_and_batch
    _, parts = build(name)
    direct = parts.loss(batch)["loss"]
    functional = parts.loss.functional_loss(batch, parts.params, parts.target_params.data)["loss"]
    torch.testing.assert_close(functional, direct)


def test_parameter_groups_cover_every_parameter(name_and_batch):
    name, _ = name_and_batch
    _, parts = build(name)
    groups = parameter_group_map(parts.loss)
    assert set(groups) == set(parts.params.keys(True, True))
    assert {"encoder", "utility"} <= set(groups.values())


def test_a_short_collector_run_takes_valid_actions(name_and_batch):
    name, _ = name_and_batch
    _, parts = build(name)
    env = TASK.make_env(batch_size=[2])
    for exploration in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        collector = episode_collector(parts, env, 6, 2, exploration_type=exploration)
        data = next(iter(collector))
        collector.shutdown()
        assert data.shape == (2, 6)
        action, available = data["agents", "action"], data["agents", "action_mask"]
        assert available.gather(-1, action.unsqueeze(-1)).all()


def test_resume_is_bit_identical(name_and_batch, tmp_path):
    name, _ = name_and_batch
    algorithm = make_algorithm(name, hidden_size=8)
    straight = SubTaskTrainer(TASK, algorithm, TRAINER, episodes=6, seed=5).run()
    path = tmp_path / "run.pt"
    SubTaskTrainer(TASK, algorithm, TRAINER, episodes=4, seed=5, checkpoint_path=path).run()
    resumed = SubTaskTrainer(TASK, algorithm, TRAINER, episodes=6, seed=5, checkpoint_path=path).run()
    assert params_equal(straight.params, resumed.params)
    assert straight.episode_returns == resumed.episode_returns


def test_compatible_and_replace(name_and_batch):
    name, _ = name_and_batch
    algorithm = make_algorithm(name, hidden_size=8)
    assert algorithm.compatible(algorithm.replace(eps_start=0.3))
    assert not algorithm.compatible(algorithm.replace(hidden_size=16))
    with pytest.raises(ValueError, match="not fields of"):
        algorithm.replace(no_such_field=1)


# UPDeT steps its transformer through time in Python (its hidden token is recurrent): ~1.4 s per
# episode here; RODE runs two GRUs, two mixers and its representation model (~57 s for the test,
# twice the others'). Their learning tests run with the slow tests, and so do IQL's, VDN's,
# QTRAN's and DICG's (20-30 s each), to keep the default run under 10 minutes: DCG (what C3F
# meta-learns) and QMIX stay in it.
DEFAULT_LEARNERS = ("dcg", "qmix")


@pytest.mark.parametrize(
    "name", [n if n in DEFAULT_LEARNERS else pytest.param(n, marks=pytest.mark.slow) for n in NAMES]
)
def test_learns_one_robot_to_one_target(name):
    # 1x1 with 30-step episodes: every algorithm reduces to a DRQN here, so each must learn it.
    task = make_task("navigation", "1x1").replace_config(max_steps=30)
    # RODE acts on equal action values until its roles are clustered (after 50,000 env steps by
    # default): here after 600, into two plain clusters (navigation's 5 actions are not SMAC's; 5
    # clusters of 5 actions would be 5 one-action roles).
    extra = (
        {"role_update_steps": 600, "role_space_rule": "clusters", "n_role_clusters": 2}
        if name == "rode"
        else {}
    )
    algorithm = make_algorithm(
        name, hidden_size=32, **{**navigation_q_learning_settings(), "eps_anneal_steps": 600, **extra}
    )
    trainer = navigation_trainer_config(task.config)
    refs = reference_returns(task, episodes=8, seed=12345)
    torch.manual_seed(0)
    before = greedy_returns(
        algorithm, algorithm.build(task.make_env()).get_params(), task, worlds=8, seed=12345
    )
    # The mean over two seeds: one seed's score moves by a few hundredths with float-level changes
    # (QTRAN's seed 0 scored 0.577 and, after the one-pass values, 0.547; seeds 0-4: 0.55-0.98).
    ends = []
    for seed in (0, 1):
        result = SubTaskTrainer(task, algorithm, trainer, episodes=120, seed=seed).run()
        after = greedy_returns(algorithm, result.params, task, worlds=8, seed=12345)
        ends.append(normalised_score(np.mean(after), refs["stop"], refs["scripted"]))
    start = normalised_score(np.mean(before), refs["stop"], refs["scripted"])
    end = float(np.mean(ends))
    assert end > 0.5 and end > start + 0.5, (start, ends)


def test_make_algorithm_bad_input():
    with pytest.raises(ValueError, match="name='ppo'; expected one of .*'updet'"):
        make_algorithm("ppo")
    with pytest.raises(ValueError, match="mixer='sum'; expected 'qmix' or 'vdn'"):
        make_algorithm("updet", mixer="sum")
    with pytest.raises(ValueError, match="config is a VDNConfig; expected a DCGConfig"):
        ALGORITHMS["dcg"](ALGORITHMS["vdn"].config_class())
    with pytest.raises(ValueError, match="hidden_size=0"):
        make_algorithm("qmix", hidden_size=0)


def test_on_one_agent_iql_vdn_and_dcg_are_the_same_learner():
    # One robot: no edge for DCG's payoffs, a sum of one for VDN, so all three are the same DRQN,
    # built from the same seed in the same order: their encoder and utility parameters must agree.
    task = make_task("navigation", "1x1").replace_config(max_steps=6)
    params = {}
    for name in ("dcg", "iql", "vdn"):
        algorithm = make_algorithm(name, hidden_size=8)
        result = SubTaskTrainer(task, algorithm, TRAINER, episodes=6, seed=2).run()
        torch.manual_seed(0)
        loss = algorithm.build(task.make_env()).loss
        groups = parameter_group_map(loss)
        params[name] = [
            result.params[k] for k in sorted(groups, key=str) if groups[k] in ("encoder", "utility")
        ]
    assert len(params["dcg"]) == len(params["vdn"]) == 8  # embedding, GRU cell, head
    for name in ("iql", "vdn"):
        assert all(torch.equal(a, b) for a, b in zip(params["dcg"], params[name], strict=True)), name


@pytest.mark.parametrize("name", NAMES)
def test_c3f_meta_update_steps_every_algorithm_s_groups_at_their_rates(name):
    # "C3F with QMIX" is a configuration: the meta-learner runs MAML over the algorithm's groups.
    from c3f.envs import task_sequence
    from c3f.meta import MetaLearner, MetaRates

    seq = task_sequence("navigation", 1)
    cut = lambda t: t.replace_config(max_steps=4)  # noqa: E731
    seq = type(seq)(
        **{**seq.__dict__, "train_tasks": tuple(map(cut, seq.train_tasks)), "test_task": cut(seq.test_task)}
    )
    algorithm = make_algorithm(name, hidden_size=8)
    learner = MetaLearner(
        seq,
        algorithm,
        trainer=TRAINER,
        mode="maml",
        rates=MetaRates(alpha=0.1, beta=0.5, groups={"utility": 0.0}),
        meta_train_episodes=4,
        meta_test_episodes=2,
        eval_every=2,
        eval_episodes=1,
        support_batch_episodes=1,
        query_batch_episodes=1,
        seed=0,
    )
    results = learner.meta_train()
    theta = learner.meta_update(results)
    mean = {k: torch.stack([r.params[k] for r in results]).mean(0) for k in theta.keys(True, True)}
    groups = parameter_group_map(algorithm.build(seq.test_task.make_env()).loss)
    # The utility group's rate is 0: it stays at the sub-tasks' mean; every other group moves.
    moved = {}
    for key, group in groups.items():
        moved.setdefault(group, []).append(not torch.equal(theta[key], mean[key]))
    assert not any(moved.pop("utility"))
    assert moved and all(any(flags) for flags in moved.values()), moved
