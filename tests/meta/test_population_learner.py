"""The meta-learner's phases and the protocols for a population of seeds.

Oracles: a population of the one seed (a member depends on its own seed only), the member's own
``MetaLearner`` (its seeds, its meta-update, its evaluations), a ``PopulationTrainer`` run seeded
as the phase seeds it, the task schedule of ``SubTaskTrainer``'s joint run, the payoff matrices
of the games played, and an uninterrupted run (resume).
"""

import dataclasses

import pytest
import torch

from c3f.algorithms import DCG, DCGConfig
from c3f.checkpoint import CheckpointError
from c3f.envs import make_task, task_sequence
from c3f.meta import (
    MetaLearner,
    MetaRates,
    PopulationMetaLearner,
    PopulationTrainer,
    SubTaskTrainer,
    TrainerConfig,
    derive_seed,
)
from c3f.meta.learner import _META_TRAIN, _TEST, _TRANSFER
from c3f.protocols import PROTOCOLS, make_protocol


def _short(sequence, max_steps: int = 4):
    cut = [t.replace_config(max_steps=max_steps) for t in (*sequence.train_tasks, sequence.test_task)]
    return dataclasses.replace(sequence, train_tasks=tuple(cut[:-1]), test_task=cut[-1])


# Navigation, not the matrix games: there both agents see one observation and the greedy joint
# action is an exact tie that float rounding (another population size) may break another way.
SEQUENCE = _short(task_sequence("navigation", 1))
SETTINGS = dict(
    trainer=TrainerConfig(batch_episodes=2, buffer_episodes=8, episodes_per_poll=2),
    rates=MetaRates(alpha=0.1, beta=0.5),
    meta_train_episodes=4,
    support_batch_episodes=2,
    query_batch_episodes=2,
    meta_test_episodes=6,
    eval_every=4,
    eval_episodes=2,
    progress=False,
)


def algorithm():
    return DCG(DCGConfig(hidden_size=8, eps_anneal_steps=20))


def population(seeds, **kwargs):
    return PopulationMetaLearner(SEQUENCE, algorithm(), seeds=seeds, **{**SETTINGS, **kwargs})


def member_learner(seed):
    return MetaLearner(SEQUENCE, algorithm(), seed=seed, **SETTINGS)


def assert_same_member(a, b):
    """Two protocol results of one seed: the same episodes, evaluations and (to float tolerance:
    the stacked optimiser step rounds differently for another S) parameters."""
    assert a.protocol == b.protocol
    assert [r.episode_returns for r in a.train_results] == [r.episode_returns for r in b.train_results]
    assert a.test.episode_returns == b.test.episode_returns
    assert a.test.eval_at == b.test.eval_at and a.test.eval_returns_all == b.test.eval_returns_all
    for key, value in b.test.params.items(True, True):
        torch.testing.assert_close(a.test.params.get(key), value, rtol=1e-5, atol=1e-6)
    for key, value in b.start_params.items(True, True):
        torch.testing.assert_close(a.start_params.get(key), value, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_a_member_of_a_protocol_population_is_the_population_of_its_seed(name):
    both = make_protocol(name).run_population(population([3, 7]))
    alone = make_protocol(name).run_population(population([7]))
    assert len(both) == 2 and len(alone) == 1
    assert_same_member(both[1], alone[0])
    assert both[0].test.eval_at == [0, 4, 6]
    # the members are distinct runs (their own inits and streams), not one run twice
    assert not torch.equal(
        both[0].start_params["module", "0", "cell", "weight_ih"],
        both[1].start_params["module", "0", "cell", "weight_ih"],
    )


def one_run(task, seed, init):
    return PopulationTrainer(
        task,
        algorithm(),
        SETTINGS["trainer"],
        episodes=SETTINGS["meta_train_episodes"],
        seeds=[seed],
        init_params=init,
    ).run()[0]


def assert_same_run(a, b):
    assert a.episode_returns == b.episode_returns
    for key, value in b.params.items(True, True):
        torch.testing.assert_close(a.params.get(key), value, rtol=1e-5, atol=1e-6)


def test_meta_training_seeds_each_member_as_its_meta_learner_does():
    runs = population([3, 7]).meta_train()
    assert [len(r) for r in runs] == [3, 3]
    for s, seed in enumerate([3, 7]):
        init = member_learner(seed).initial_params()  # every sub-task from the member's theta_0
        for i, task in enumerate(SEQUENCE.train_tasks):
            assert_same_run(runs[s][i], one_run(task, derive_seed(seed, _META_TRAIN, i), init))


def test_the_transfer_chain_starts_each_run_from_the_members_last():
    chains = population([3, 7]).sequential_transfer()
    for s, seed in enumerate([3, 7]):
        runs = chains[s].train_results
        assert_same_run(runs[0], one_run(SEQUENCE.train_tasks[0], derive_seed(seed, _TRANSFER, 0), None))
        for i in (1, 2):
            expected = one_run(SEQUENCE.train_tasks[i], derive_seed(seed, _TRANSFER, i), runs[i - 1].params)
            assert_same_run(runs[i], expected)


@pytest.mark.parametrize("mode", ["maml", "reptile"])
def test_the_meta_update_runs_per_member_on_its_own_runs(mode):
    pop = population([3, 7])
    runs = pop.meta_train()
    thetas = pop.meta_update(runs, mode=mode)
    for s, seed in enumerate([3, 7]):
        expected = member_learner(seed).meta_update(runs[s], mode=mode)
        assert all(torch.equal(thetas[s].get(k), v) for k, v in expected.items(True, True))
    # and not on the population's runs pooled
    pooled = member_learner(7).meta_update([runs[0][0], runs[1][0]], mode=mode)
    assert not all(torch.equal(thetas[1].get(k), v) for k, v in pooled.items(True, True))


def test_a_population_s_members_take_its_meta_targets():
    pop = population([3, 7], meta_targets="sub-task")
    runs = pop.meta_train()
    thetas = pop.meta_update(runs)
    for s, seed in enumerate([3, 7]):
        expected = member_learner(seed).meta_update(runs[s], targets="sub-task")
        assert all(torch.equal(thetas[s].get(k), v) for k, v in expected.items(True, True))
    own = member_learner(7).meta_update(runs[1])  # self-targeted: another meta policy
    assert not all(torch.equal(thetas[1].get(k), v) for k, v in own.items(True, True))


def test_fine_tuning_evaluates_each_member_with_its_own_evaluation_worlds():
    pop = population([3, 7])
    inits = pop.initial_params()
    tests = pop.fine_tune(inits, "meta_test")
    for s, seed in enumerate([3, 7]):
        learner = member_learner(seed)
        assert tests[s].eval_returns_all[0] == learner.evaluate(inits[s])
        assert tests[s].eval_returns_all[-1] == learner.evaluate(tests[s].params)
        expected = PopulationTrainer(
            SEQUENCE.test_task,
            algorithm(),
            SETTINGS["trainer"],
            episodes=SETTINGS["meta_test_episodes"],
            seeds=[derive_seed(seed, _TEST)],
            init_params=inits[s],
        ).run()[0]
        assert tests[s].episode_returns == expected.episode_returns


def test_joint_training_alternates_the_tasks_as_the_separate_joint_run_does():
    climbing, penalty = make_task("matrix", "climbing"), make_task("matrix", "penalty")
    payoffs = {0: {11.0, -30.0, 0.0, 7.0, 6.0, 5.0}, 1: {10.0, 0.0, -10.0, 2.0}}
    config = TrainerConfig(batch_episodes=2, buffer_episodes=16, episodes_per_poll=2)
    game = DCG(DCGConfig(hidden_size=8, eps_anneal_steps=4))
    runs = PopulationTrainer([climbing, penalty], game, config, episodes=12, seeds=[3, 7]).run()
    separate = SubTaskTrainer([climbing, penalty], game, config, episodes=12, seed=3).run()
    schedule = [m["task"] for m in separate.episode_metrics]
    assert schedule == [0.0, 0.0, 1.0, 1.0] * 3
    for run in runs:
        assert [m["task"] for m in run.episode_metrics] == schedule
        for m in run.episode_metrics:
            assert m["return"] in payoffs[int(m["task"])]
        # penalty's episodes are played on penalty: some return only it pays
        assert {m["return"] for m in run.episode_metrics if m["task"] == 1} - {0.0}


def test_a_rerun_loads_and_a_stopped_run_resumes_exactly(tmp_path, monkeypatch):
    from c3f.stopping import StopRequested, clear_stop, request_stop

    full = make_protocol("c3f").run_population(population([3, 7]))
    record = PopulationMetaLearner._record_evals

    def stop_after_the_first_chunk(self, evals, episode, params, path):
        record(self, evals, episode, params, path)
        if episode == 4:
            request_stop()  # seen after the next fine-tuning poll

    monkeypatch.setattr(PopulationMetaLearner, "_record_evals", stop_after_the_first_chunk)
    try:
        with pytest.raises(StopRequested):
            make_protocol("c3f").run_population(population([3, 7], workdir=tmp_path))
    finally:
        clear_stop()
    monkeypatch.setattr(PopulationMetaLearner, "_record_evals", record)
    resumed = make_protocol("c3f").run_population(population([3, 7], workdir=tmp_path))
    again = make_protocol("c3f").run_population(population([3, 7], workdir=tmp_path))  # loads
    for a, b, c in zip(full, resumed, again, strict=True):
        assert_same_member(a, b)
        assert_same_member(b, c)
        assert all(torch.equal(b.test.params.get(k), v) for k, v in c.test.params.items(True, True))
    assert (tmp_path / "seed7" / "logs").is_dir() and (
        tmp_path / "checkpoints" / "meta_test_evals.pt"
    ).exists()
    with pytest.raises(CheckpointError, match="seeds"):
        make_protocol("c3f").run_population(population([3, 8], workdir=tmp_path))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(seeds=[]), "seeds"),
        (dict(seeds=[1, 1]), "seeds"),
        (dict(seeds=[-1]), "seeds"),
        (dict(seeds=[0], seed=0), "seed=0"),
        (dict(seeds=[0], workers=2), "workers=2"),
        (dict(seeds=[0], wandb=True), "wandb=True"),
        (dict(seeds=[0], meta_train_episodes=0), "meta_train_episodes"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PopulationMetaLearner(SEQUENCE, algorithm(), **{**SETTINGS, **kwargs})


def test_one_set_of_parameters_per_member():
    pop = population([3, 7])
    with pytest.raises(ValueError, match="inits"):
        pop.fine_tune(pop.initial_params()[:1], "meta_test")
    with pytest.raises(ValueError, match="results"):
        pop.meta_update([[]])


def test_a_populations_evaluations_of_another_start_are_refused(tmp_path):
    """As for one learner: evaluations left by a fine-tuning of other starts are refused, here
    when one member's start differs."""
    from c3f.checkpoint import CheckpointError, backup_path

    pop = population([0, 1], workdir=tmp_path)
    starts = [member.initial_params() for member in pop.members]
    pop.fine_tune(starts, "probe")
    checkpoint = next(tmp_path.rglob("probe.pt"))
    checkpoint.unlink()
    backup_path(checkpoint).unlink(missing_ok=True)
    with pytest.raises(CheckpointError, match="from other parameters than this one's start"):
        pop.fine_tune([starts[0], starts[1].apply(lambda t: t + 0.1)], "probe")
