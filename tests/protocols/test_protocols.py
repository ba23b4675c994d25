"""The protocols, each against the meta-learner phases it composes (the same numbers), on the
one-step climbing game with tiny budgets."""

import pytest
import torch
from tensordict import TensorDict

from c3f.algorithms import make_algorithm
from c3f.envs import task_sequence
from c3f.meta import MetaLearner, MetaRates, TrainerConfig
from c3f.meta.learner import saved_evaluations
from c3f.protocols import (
    PROTOCOLS,
    FromScratch,
    MetaLearning,
    MultitaskFineTune,
    SequentialTransfer,
    make_protocol,
)
from c3f.testing import params_equal

SEQ = task_sequence("matrix", "climbing")
TRAINER = TrainerConfig(batch_episodes=2, buffer_episodes=16)


def learner(algorithm: str = "dcg", mode: str = "maml", workdir=None, seed: int = 0) -> MetaLearner:
    return MetaLearner(
        SEQ,
        make_algorithm(algorithm, hidden_size=8, eps_anneal_steps=10),
        trainer=TRAINER,
        mode=mode,
        rates=MetaRates(alpha=0.1, beta=0.5),
        meta_train_episodes=6,
        meta_test_episodes=4,
        support_batch_episodes=2,
        query_batch_episodes=2,
        eval_every=2,
        eval_episodes=2,
        seed=seed,
        workdir=workdir,
    )


def same_test(a, b) -> None:
    assert params_equal(a.params, b.params)
    assert a.episode_returns == b.episode_returns and a.eval_at == b.eval_at
    assert a.eval_returns_all == b.eval_returns_all


def test_c3f_is_the_learners_run():
    expected = learner().run()
    out = MetaLearning("maml").run(learner())
    assert out.protocol == "c3f-maml"
    assert params_equal(out.start_params, expected.meta_params)
    same_test(out.test, expected.meta_test)
    assert len(out.train_results) == len(SEQ.train_tasks)


@pytest.mark.parametrize("mode", ["fomaml", "reptile", "mean"])
def test_the_ablations_share_the_meta_training_runs(mode, tmp_path):
    # MAML first, then the ablation in the same workdir: the meta-training runs are loaded, and the
    # result equals a fresh learner's with that mode.
    first = MetaLearning("maml").run(learner(workdir=tmp_path))
    shared = MetaLearning(mode).run(learner(workdir=tmp_path))
    fresh = learner(mode=mode).run()
    for a, b in zip(first.train_results, shared.train_results, strict=True):
        assert params_equal(a.params, b.params)
    assert params_equal(shared.start_params, fresh.meta_params)
    same_test(shared.test, fresh.meta_test)
    assert not params_equal(shared.start_params, first.start_params)


def test_transfer_is_sequential_transfer():
    expected = learner().sequential_transfer()
    out = SequentialTransfer().run(learner())
    assert params_equal(out.start_params, expected.train_results[-1].params)
    same_test(out.test, expected.test)


def test_multitask_is_the_multitask_mode():
    expected = learner(mode="multitask").run()
    out = MultitaskFineTune().run(learner())  # the learner's own mode does not matter
    assert params_equal(out.start_params, expected.meta_params)
    same_test(out.test, expected.meta_test)


def test_scratch_starts_from_its_own_random_init_and_fine_tunes_like_the_others():
    run = learner()
    out = FromScratch().run(run)
    assert out.train_results == []
    assert not params_equal(out.start_params, run.initial_params())
    assert params_equal(out.start_params, learner().initial_params(scratch=True))
    # The fine-tuning of a start is the same whichever protocol asks for it.
    same_test(out.test, learner().fine_tune(out.start_params, "another_name"))


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_every_protocol_runs_with_qmix(name):
    out = make_protocol(name).run(learner("qmix"))
    assert out.test.eval_at == [0, 2, 4]
    assert any(k[0] == "mixer" for k in out.start_params.keys(True, True))
    assert all(torch.isfinite(torch.tensor(r)).all() for r in out.test.eval_returns_all)


PHASE_PROTOCOLS = [MetaLearning(m) for m in ("maml", "reptile")] + [
    make_protocol(n) for n in sorted(PROTOCOLS) if n != "c3f"
]


@pytest.mark.parametrize("protocol", PHASE_PROTOCOLS, ids=[p.label for p in PHASE_PROTOCOLS])
def test_test_phase_names_the_evaluations_the_run_saved(protocol, tmp_path):
    # what a reader of a finished run (the skirmish recipe's role readback) finds by the name alone
    out = protocol.run(learner(workdir=tmp_path))
    saved = saved_evaluations(tmp_path, protocol.test_phase)
    assert saved is not None
    assert saved["eval_at"] == out.test.eval_at
    for stored, params in zip(saved["eval_params"], out.test.eval_params, strict=True):
        assert params_equal(TensorDict(stored), params)
    assert (tmp_path / "checkpoints" / f"{protocol.test_phase}.pt").exists()


def test_saved_evaluations_of_no_run_are_none(tmp_path):
    assert saved_evaluations(tmp_path, "meta_test") is None  # nothing saved there
    assert saved_evaluations(None, "meta_test") is None  # no workdir


def test_bad_input():
    with pytest.raises(ValueError, match="name='qmix'"):
        make_protocol("qmix")
    with pytest.raises(ValueError, match="mode='multitask'"):
        MetaLearning("multitask")
    with pytest.raises(ValueError, match="'sgd'"):
        MetaLearning("sgd")
