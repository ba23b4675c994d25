"""Population training: S runs in one process must be S independent learners.

Oracles: the separate run's own update (``SubTaskTrainer._learn`` on one member's components), the
member's own actor acting alone (batched == unbatched), per-member gradients of an explicit loop
(against vmap), runs of other populations that share a seed, and an uninterrupted run (resume).
"""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from c3f.algorithms import ALGORITHMS, make_algorithm
from c3f.checkpoint import CheckpointError
from c3f.envs import make_task
from c3f.envs.conventions import seed_worlds
from c3f.meta import PopulationTrainer, SubTaskTrainer, TrainerConfig
from c3f.meta.population import _StackedLearner
from c3f.meta.training import episode_collector, make_target_updater, replay_buffer
from c3f.modules import PopulationPolicy
from c3f.testing import params_equal

# RODE keeps per-run state beside its parameters and refuses population training (tested below)
NAMES = sorted(n for n, cls in ALGORITHMS.items() if cls.supports_population)
TASK = make_task("navigation", "2x2").replace_config(max_steps=6)
# grad_clip small enough to bind: the per-member clipping is part of what is compared
TRAINER = TrainerConfig(
    batch_episodes=2, buffer_episodes=8, episodes_per_poll=2, target_update="polyak", grad_clip=0.05
)


def tiny(name: str, **config):
    return make_algorithm(name, hidden_size=8, **config)


ONE_ROBOT = make_task("navigation", "1x1").replace_config(max_steps=6)  # DCG: no edge, payoffs unused


def population(name: str, seeds, episodes: int = 4, config: TrainerConfig = TRAINER, task=TASK, **kwargs):
    return PopulationTrainer(task, tiny(name, **kwargs), config, episodes=episodes, seeds=seeds)


def member_components(
    name: str, trainer: PopulationTrainer, s: int, config: TrainerConfig, task=TASK, **kwargs
):
    """A separate run's components holding member ``s``'s parameters and targets (fresh optimiser)."""
    parts = tiny(name, **kwargs).build(task.make_env())
    updater = make_target_updater(parts.loss, config)
    parts.params.data.update_(trainer.learner.params[s].detach())
    if parts.target_params is not None:
        parts.target_params.data.update_(trainer.learner.target[s])
    return parts, updater


@pytest.mark.parametrize(
    ("name", "optimizer", "task"),
    [(n, o, TASK) for n in NAMES for o in ("rmsprop", "adam")] + [("dcg", "adam", ONE_ROBOT)],
)
def test_two_updates_equal_separate_runs_updates(name, optimizer, task):
    # Episodes 0-3 fill each member's replay; learning is then replayed from the state it had.
    config = TrainerConfig(**{**TRAINER.__dict__, "updates_per_episode": 1})
    trainer = population(name, [0, 5, 9], episodes=4, config=config, task=task, optimizer=optimizer)
    results = trainer.run()
    # A fresh learner at the members' current parameters (fresh optimiser state on both sides).
    learner = type(trainer.learner)(
        tiny(name, optimizer=optimizer).build(task.make_env()),
        [r.params for r in results],
        config,
    )
    trainer.learner = learner
    separate = [member_components(name, trainer, s, config, task, optimizer=optimizer) for s in range(3)]
    batches = [[r.replay_buffer[:2], r.replay_buffer[2:4]] for r in results]
    for step in range(2):
        stacked_metrics = learner.step([b[step] for b in batches])
        for s, (parts, updater) in enumerate(separate):
            buffer = replay_buffer(config)
            buffer.extend(batches[s][step])
            metrics = SubTaskTrainer._learn(
                SubTaskTrainer(task, tiny(name), config, episodes=0, seed=0), parts, updater, buffer, 1
            )
            expected = torch.tensor([metrics[k] for k in ("loss", "td_error_abs", "q_value", "grad_norm")])
            torch.testing.assert_close(stacked_metrics[s].float(), expected.float(), rtol=1e-4, atol=1e-6)
            for key, value in parts.params.items(True, True):
                torch.testing.assert_close(
                    learner.params[s].get(key).detach(), value.detach(), rtol=1e-4, atol=1e-6
                )
            if parts.target_params is not None:
                for key, value in parts.target_params.items(True, True):
                    torch.testing.assert_close(
                        learner.target[s].get(key), value.detach(), rtol=1e-4, atol=1e-6
                    )


def test_members_learn_from_batches_cut_after_their_longest_episode(monkeypatch):
    """As a separate run does (``trim_padding``): tasks of 4 and 6 steps in one replay, padded to 6."""
    seen = []
    step = _StackedLearner.step

    def recording(self, batches):
        seen.extend(batch["collector", "mask"] for batch in batches)
        return step(self, batches)

    monkeypatch.setattr(_StackedLearner, "step", recording)
    tasks = [TASK.replace_config(max_steps=4), TASK]
    PopulationTrainer(tasks, tiny("dcg"), TRAINER, episodes=8, seeds=[0, 1]).run()
    assert seen and all(mask[:, -1].any() for mask in seen)
    assert {mask.shape[-1] for mask in seen} == {4, 6}


def test_clipping_binds_in_the_update_test():
    # Otherwise the equality above would not check the per-member clipping.
    trainer = population("dcg", [0, 1], episodes=4)
    results = trainer.run()
    norms = trainer.learner.step([r.replay_buffer[:2] for r in results])[:, 3]
    assert bool((norms > TRAINER.grad_clip).all())


@pytest.mark.parametrize(("k", "every"), [(2, 3), (1, 4), (4, 2)])
def test_hard_targets_copy_on_the_separate_runs_schedule(k, every):
    # Oracle: torchrl's HardUpdate stepped once per episode, as SubTaskTrainer steps it.
    config = TrainerConfig(
        batch_episodes=2, target_update="hard", target_update_episodes=every, episodes_per_poll=k
    )
    parts, updater = tiny("vdn").build(TASK.make_env()), None
    updater = make_target_updater(parts.loss, config)
    learner = _StackedLearner(tiny("vdn").build(TASK.make_env()), [parts.get_params()], config)
    for poll in range(8):
        with torch.no_grad():
            for p in (*parts.params.values(True, True), *learner.params.values(True, True)):
                p.add_(1.0)  # the poll's "update", the same on both sides
        for _ in range(k):
            updater.step()
        learner.count_episodes(poll * k, k)
        assert params_equal(learner.target[0], parts.get_params(target=True)), poll


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(("S", "k"), [(3, 2), (1, 2)])
def test_greedy_actions_equal_each_members_own_actor(name, S, k):
    env = TASK.make_env(batch_size=[S * k])
    members = []
    for s in range(S):
        torch.manual_seed(s)
        members.append(tiny(name).build(TASK.make_env()))
    template = tiny(name).build(TASK.make_env())
    params = torch.stack([m.get_params() for m in members])
    policy = PopulationPolicy(
        template.policy, template.loss, params, [torch.Generator() for _ in range(S)], k, 5
    )
    collector = episode_collector(
        template, env, 6, S * k, policy=policy, exploration_type=ExplorationType.DETERMINISTIC
    )
    seed_worlds(collector.env, list(range(100, 100 + S * k)))
    data = next(iter(collector))
    collector.shutdown()
    for s in range(S):
        alone = episode_collector(
            members[s], TASK.make_env(batch_size=[k]), 6, k, exploration_type=ExplorationType.DETERMINISTIC
        )
        seed_worlds(alone.env, list(range(100 + s * k, 100 + s * k + k)))
        expected = next(iter(alone))
        alone.shutdown()
        got = data[s * k : (s + 1) * k]
        assert torch.equal(got["agents", "action"], expected["agents", "action"])
        torch.testing.assert_close(got["next", "reward"], expected["next", "reward"])


def test_epsilon_is_per_member():
    S, k = 2, 4
    template = tiny("dcg").build(TASK.make_env())
    params = torch.stack([template.get_params()] * S)
    policy = PopulationPolicy(
        template.policy, template.loss, params, [torch.Generator().manual_seed(s) for s in range(S)], k, 5
    )
    policy.epsilon.copy_(torch.tensor([0.0, 1.0], dtype=torch.float64))
    env = template.acting_env(TASK.make_env(batch_size=[S * k]), 6)
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = policy(td.clone())["agents", "action"]
    picks = torch.stack([policy(td.clone())["agents", "action"] for _ in range(50)])  # [50, S * k, N]
    assert bool((picks[:, :k] == greedy[:k]).all())  # member 0: epsilon 0
    assert float((picks[:, k:] != greedy[k:]).float().mean()) > 0.5  # member 1: uniform over 5 actions


def test_a_member_does_not_depend_on_the_others():
    alone = population("dcg", [7]).run()[0]
    with_others = population("dcg", [3, 7, 11]).run()[1]
    assert alone.episode_returns == with_others.episode_returns
    for key, value in alone.params.items(True, True):
        torch.testing.assert_close(with_others.params.get(key), value, rtol=1e-5, atol=1e-6)


def test_same_seeds_same_results():
    first, again = population("qmix", [0, 1]).run(), population("qmix", [0, 1]).run()
    for a, b in zip(first, again, strict=True):
        assert a.episode_returns == b.episode_returns and params_equal(a.params, b.params)


def test_resume_is_exact(tmp_path):
    path = tmp_path / "population.pt"
    uninterrupted = population("dcg", [0, 1], episodes=8).run()
    PopulationTrainer(TASK, tiny("dcg"), TRAINER, episodes=4, seeds=[0, 1], checkpoint_path=path).run()
    resumed = PopulationTrainer(
        TASK, tiny("dcg"), TRAINER, episodes=8, seeds=[0, 1], checkpoint_path=path
    ).run()
    for a, b in zip(uninterrupted, resumed, strict=True):
        assert params_equal(a.params, b.params)
        assert [m["return"] for m in a.episode_metrics] == [m["return"] for m in b.episode_metrics]
    with pytest.raises(CheckpointError, match="seeds"):
        PopulationTrainer(TASK, tiny("dcg"), TRAINER, episodes=8, seeds=[0, 2], checkpoint_path=path).run()


def test_init_params_per_member():
    params = [tiny("dcg").build(TASK.make_env()).get_params() for _ in range(2)]
    trainer = PopulationTrainer(
        TASK, tiny("dcg"), TRAINER, episodes=0, seeds=[0, 1], init_params=torch.stack(params)
    )
    results = trainer.run()
    assert params_equal(results[0].params, params[0]) and params_equal(results[1].params, params[1])
    shared = PopulationTrainer(
        TASK, tiny("dcg"), TRAINER, episodes=0, seeds=[0, 1], init_params=params[1]
    ).run()
    assert params_equal(shared[0].params, params[1])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seeds": []}, "seeds=\\[\\]; expected a non-empty list"),
        ({"seeds": [1, 1]}, "distinct"),
        ({"seeds": [0, -1]}, "seeds="),
        ({"seeds": 3}, "seeds=3"),
        ({"episodes": 3}, "episodes=3; expected a multiple of episodes_per_poll=2"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PopulationTrainer(TASK, tiny("dcg"), TRAINER, **{"episodes": 4, "seeds": [0, 1], **kwargs})


def test_init_params_of_another_population_size_is_refused():
    params = torch.stack([tiny("dcg").build(TASK.make_env()).get_params()] * 3)
    with pytest.raises(ValueError, match="init_params is stacked for 3 members; expected 2"):
        PopulationTrainer(TASK, tiny("dcg"), TRAINER, episodes=4, seeds=[0, 1], init_params=params)


def test_an_env_without_per_world_seeds_is_refused():
    class OneSeedEnv:  # an env whose worlds share one seed stream
        batch_size = torch.Size([2])

    with pytest.raises(ValueError, match="OneSeedEnv, which cannot seed its worlds one by one"):
        seed_worlds(OneSeedEnv(), [0, 1])
    with pytest.raises(ValueError, match="cannot seed its worlds one by one"):
        PopulationTrainer(
            lambda **kw: _one_seed_env(**kw), tiny("dcg"), TRAINER, episodes=2, seeds=[0, 1]
        ).run()


def _one_seed_env(**kwargs):
    env = TASK.make_env(**kwargs)
    env.set_world_seeds = None  # as an env without per-world seeding
    return env


@pytest.mark.parametrize("name", NAMES)
def test_the_loss_is_vmap_safe(name):
    # What a vmapped population update would compute: per-member gradients, equal to a loop's.
    results = [SubTaskTrainer(TASK, tiny(name), TRAINER, episodes=2, seed=s).run() for s in range(2)]
    parts = tiny(name).build(TASK.make_env())
    make_target_updater(parts.loss, TRAINER)
    params = torch.stack([r.params for r in results])
    batches = torch.stack([r.replay_buffer[:2] for r in results])

    def loss(p, batch):
        return parts.loss.functional_loss(batch, p, p)["loss"]

    vmapped = torch.vmap(torch.func.grad(loss))(params, batches)
    for s in range(2):
        looped = torch.func.grad(loss)(params[s], batches[s])
        for key, value in looped.items(True, True):
            torch.testing.assert_close(vmapped[s].get(key), value, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("family", "name"), [("navigation", "2x2"), ("skirmish", "2s3z_vs_2s3z")])
def test_world_seeds_equal_set_seed(family, name):
    task = make_task(family, name)
    a = task.make_env(batch_size=[3])
    a.set_seed(10)
    b = task.make_env(batch_size=[2])
    seed_worlds(b, [12, 10])
    ra, rb = a.reset(), b.reset()
    assert (rb[0] == ra[2]).all() and (rb[1] == ra[0]).all()
    with pytest.raises(ValueError, match="expected a list of 2 ints"):
        seed_worlds(b, [1, 2, 3])


def test_a_requested_stop_writes_a_checkpoint_and_the_rerun_resumes_exactly(tmp_path):
    from c3f.checkpoint import read_checkpoint
    from c3f.stopping import StopRequested, clear_stop, request_stop

    path = tmp_path / "population.pt"
    full = population("dcg", [0, 1], episodes=8).run()

    def stop_after_episode_2(member, episode, row):
        if member == 1 and episode == 2:
            request_stop()

    trainer = PopulationTrainer(
        TASK,
        tiny("dcg"),
        TRAINER,
        episodes=8,
        seeds=[0, 1],
        checkpoint_path=path,
        checkpoint_every=50,
        on_episode=stop_after_episode_2,
    )
    try:
        with pytest.raises(StopRequested, match="stopped after episode 6 of 8"):
            trainer.run()
    finally:
        clear_stop()
    assert read_checkpoint(path)["episode"] == 6  # written because of the stop, not the interval
    resumed = PopulationTrainer(
        TASK, tiny("dcg"), TRAINER, episodes=8, seeds=[0, 1], checkpoint_path=path
    ).run()
    for a, b in zip(full, resumed, strict=True):
        assert params_equal(a.params, b.params) and a.episode_returns == b.episode_returns


@pytest.mark.slow
def test_population_members_learn_one_robot_to_one_target_as_separate_runs_do():
    # The conformance suite's learning check (tests/algorithms/test_conformance.py), per member.
    import numpy as np

    from c3f.envs.navigation.policies import reference_returns
    from c3f.evaluation import normalised_score
    from c3f.meta import greedy_returns
    from c3f.meta.presets import navigation_q_learning_settings, navigation_trainer_config

    task = make_task("navigation", "1x1").replace_config(max_steps=30)
    algorithm = make_algorithm(
        "dcg", hidden_size=32, **{**navigation_q_learning_settings(), "eps_anneal_steps": 600}
    )
    refs = reference_returns(task, episodes=8, seed=12345)

    def score(params):
        returns = greedy_returns(algorithm, params, task, worlds=8, seed=12345)
        return normalised_score(np.mean(returns), refs["stop"], refs["scripted"])

    config = navigation_trainer_config(task.config)
    seeds = [0, 1, 2, 3]
    starts = [
        score(r.params) for r in PopulationTrainer(task, algorithm, config, episodes=0, seeds=seeds).run()
    ]
    ends = [
        score(r.params) for r in PopulationTrainer(task, algorithm, config, episodes=120, seeds=seeds).run()
    ]
    assert np.mean(ends) > 0.5 and np.mean(ends) > np.mean(starts) + 0.5, (starts, ends)
    assert min(ends) > 0.3, ends  # every member learns, not just the mean
