"""The meta-learner: phases, determinism, meta-update modes, meta-test init, chunking, baseline, validation."""

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from c3f.algorithms import DCG, IQL, DCGConfig, IQLConfig
from c3f.envs import TaskSequence, make_task, task_sequence
from c3f.meta import (
    MetaLearner,
    MetaRates,
    MetaTask,
    SubTaskTrainer,
    TrainerConfig,
    derive_seed,
    parameter_group_map,
)
from c3f.meta.learner import _META_UPDATE
from c3f.meta.maml import MetaMode, meta_step

TINY = {"hidden_size": 8, "eps_anneal_steps": 20}
TINY_TRAINER = {"batch_episodes": 2, "buffer_episodes": 8, "target_update_episodes": 3}


def _algorithm(**changes):
    return DCG(DCGConfig(**{**TINY, **changes}))


def _trainer(**changes):
    return TrainerConfig(**{**TINY_TRAINER, **changes})


def _nav(name, max_steps=4):
    task = make_task("navigation", name)
    return task.replace_config(max_steps=max_steps)


def _matrix2():
    """A two-task matrix sequence (climbing twice; the runs differ by their derived seeds)."""
    seq = task_sequence("matrix", "climbing")
    return TaskSequence(seq.family, seq.key, seq.train_tasks * 2, seq.test_task)


def _learner(sequence=None, **changes):
    kwargs = {
        "mode": "fomaml",
        "rates": MetaRates(alpha=0.1, beta=0.05),
        "meta_train_episodes": 6,
        "meta_test_episodes": 4,
        "eval_every": 2,
        "eval_episodes": 2,
        "seed": 3,
    }
    kwargs.update(changes)
    algorithm = kwargs.pop("algorithm", _algorithm())
    kwargs.setdefault("trainer", _trainer())
    return MetaLearner(sequence or task_sequence("matrix", "climbing"), algorithm, **kwargs)


def _equal(a: TensorDict, b: TensorDict) -> bool:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    return all(torch.equal(a[k], b[k]) for k in a.keys(True, True))


def _groups(learner, params):
    loss = learner.algorithm.build(learner.train_tasks[0].make_env()).loss
    return parameter_group_map(loss, params)


# -- determinism and the phases -------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["maml", "fomaml", "reptile", "multitask", "mean"])
def test_same_seed_same_meta_params_and_meta_test(mode):
    a = _learner(_matrix2(), mode=mode).run()
    b = _learner(_matrix2(), mode=mode).run()
    assert _equal(a.meta_params, b.meta_params)
    assert a.meta_test.episode_returns == b.meta_test.episode_returns
    assert a.meta_test.eval_returns_all == b.meta_test.eval_returns_all
    assert _equal(a.meta_test.params, b.meta_test.params)
    assert len(a.train_results) == (1 if mode == "multitask" else 2)
    assert len(a.meta_test.episode_returns) == 4
    assert a.meta_test.eval_at == [0, 2, 4]


def test_sub_task_runs_are_independent_seeded_by_index_and_start_from_one_init():
    learner = _learner(_matrix2())
    assert learner.trainer == _trainer() and learner.algorithm.config == DCGConfig(**TINY)
    results = learner.meta_train()
    init = learner.initial_params()
    assert _equal(init, learner.initial_params())  # fixed by the seed
    for i, result in enumerate(results):
        alone = SubTaskTrainer(
            learner.train_tasks[i],
            learner.algorithm,
            learner.trainer,
            episodes=6,
            seed=derive_seed(3, 0, i),
            init_params=init,
        ).run()
        assert _equal(result.params, alone.params)
    assert not _equal(results[0].params, results[1].params)
    # Not the per-run random init of the runs' own seeds: all of them began at `init`.
    own_init = SubTaskTrainer(
        learner.train_tasks[0], learner.algorithm, learner.trainer, episodes=6, seed=derive_seed(3, 0, 0)
    ).run()
    assert not _equal(results[0].params, own_init.params)


def test_maml_moves_away_from_the_mean_and_seed_matters():
    learner = _learner(_matrix2(), mode="maml", rates=MetaRates(alpha=0.1, beta=0.5))
    results = learner.meta_train()
    meta = learner.meta_update(results)
    averaged = _learner(_matrix2(), mode="multitask").meta_update(results)
    assert not _equal(meta, averaged)
    for key in averaged.keys(True, True):
        expected = torch.stack([r.params[key] for r in results]).mean(0)
        assert torch.equal(averaged[key], expected)


@pytest.mark.parametrize("beta", [0.0, 0.5])
def test_the_meta_update_logs_how_far_it_moved_theta_from_the_sub_tasks_mean(tmp_path, beta):
    learner = _learner(_matrix2(), mode="maml", rates=MetaRates(alpha=0.1, beta=beta), workdir=tmp_path)
    results = learner.meta_train()
    meta = learner.meta_update(results)
    mean = {k: torch.stack([r.params[k] for r in results]).mean(0) for k in meta.keys(True, True)}
    expected = math.sqrt(sum(float((meta[k].double() - mean[k].double()).square().sum()) for k in mean))
    logged = {
        p.stem: float(p.read_text().split(",")[-1])
        for p in (tmp_path / "logs").rglob("*.csv")
        if "moved_from_mean" in str(p)
    }
    assert set(logged) == {"all", "encoder", "utility", "payoff"}
    assert logged["all"] == pytest.approx(expected, rel=1e-5)
    assert (logged["all"] > 1e-4) == (beta > 0)  # beta 0: the meta policy is the mean


def test_other_rates_give_their_meta_policy_and_leave_the_runs_log_alone(tmp_path):
    learner = _learner(_matrix2(), mode="maml", rates=MetaRates(alpha=0.1, beta=0.5), workdir=tmp_path)
    results = learner.meta_train()
    own = learner.meta_update(results)
    logged = sorted((tmp_path / "logs").rglob("moved_from_mean/*.csv"))
    before = [p.read_text() for p in logged]
    assert _equal(learner.meta_update(results, rates=MetaRates(alpha=0.1, beta=0.5)), own)
    learner.meta_update(results, targets="sub-task")
    learner.meta_update(results, mode="fomaml")  # an ablation's mode on the same learner
    averaged = learner.meta_update(results, rates=MetaRates(alpha=0.1, beta=0.0))
    for key in averaged.keys(True, True):
        assert torch.equal(averaged[key], torch.stack([r.params[key] for r in results]).mean(0))
    assert [p.read_text() for p in logged] == before  # only the learner's own settings are logged
    with pytest.raises(ValueError, match="rates is a float; expected a MetaRates or None"):
        learner.meta_update(results, rates=0.5)


def test_evaluations_of_a_fine_tuning_from_another_start_are_refused(tmp_path):
    """A fine-tuning's saved evaluations stand for its start: those left behind by a fine-tuning of
    other parameters (its checkpoint deleted, as a refusal of it advises) are refused, naming the
    file, rather than reported as this one's; the same start resumes from them."""
    from c3f.checkpoint import CheckpointError, backup_path

    learner = _learner(workdir=tmp_path)
    start = learner.initial_params()
    first = learner.fine_tune(start, "probe")
    checkpoint = next(tmp_path.rglob("probe.pt"))
    checkpoint.unlink()
    backup_path(checkpoint).unlink(missing_ok=True)
    with pytest.raises(
        CheckpointError, match=r"probe_evals\.pt holds the evaluations of a fine-tuning from other"
    ):
        learner.fine_tune(start.apply(lambda t: t + 0.1), "probe")
    again = learner.fine_tune(start, "probe")  # the same start: its evaluations are reused
    assert again.eval_returns_all == first.eval_returns_all


def test_a_rerun_leaves_one_copy_of_every_logged_series(tmp_path):
    # The learner logs a whole series at a time and a rerun (or a resume, or a script reading
    # the run back) loads the finished phases and logs them again: the files must not grow.
    learner = _learner(_matrix2(), mode="maml", workdir=tmp_path)
    result = learner.run()
    logs = tmp_path / "logs"
    first = {p.relative_to(logs): p.read_text() for p in logs.rglob("*.csv")}
    returns = first[Path("meta_train/scalars/task1/return.csv")].splitlines()
    runs = learner.meta_train()  # loaded, not retrained
    assert returns == [f"{step},{float(r)}" for step, r in enumerate(runs[1].episode_returns)]
    evals = first[Path("meta_test/scalars/eval_return.csv")].splitlines()
    test = result.meta_test
    assert evals == [
        f"{at},{float(np.mean(r))}" for at, r in zip(test.eval_at, test.eval_returns_all, strict=True)
    ]
    _learner(_matrix2(), mode="maml", workdir=tmp_path).run()  # a rerun in another process's place
    assert {p.relative_to(logs): p.read_text() for p in logs.rglob("*.csv")} == first
    assert {"meta_train", "meta_update", "meta_test"} <= {p.parts[0] for p in first}
    assert not list(logs.rglob("*.tmp"))


@pytest.mark.parametrize("mode", ["maml", "fomaml"])
def test_sub_task_targets_bootstrap_each_sub_task_s_losses_from_its_own_run(mode):
    # The oracle restates the meta-update: the mean, then meta_updates steps of meta_step on batches
    # drawn as the learner draws them, each task's MetaTask carrying its own run's parameters.
    # Navigation: episodes of 4 steps bootstrap (a matrix game's one step never does).
    rates = MetaRates(alpha=0.1, beta=0.5)
    seq = TaskSequence("navigation", 1, (_nav("I"), _nav("II")), _nav("IV"))
    learner = _learner(seq, mode=mode, rates=rates, meta_updates=2, meta_targets="sub-task")
    results = learner.meta_train()
    meta = learner.meta_update(results)
    loss = learner.algorithm.build(learner.train_tasks[0].make_env()).loss
    keys = list(results[0].params.keys(True, True))
    theta = TensorDict({k: torch.stack([r.params[k] for r in results]).mean(0) for k in keys}, [])
    groups = parameter_group_map(loss, theta)
    torch.manual_seed(derive_seed(3, _META_UPDATE, 1))
    for _ in range(2):
        tasks = []
        for r in results:
            batch = r.replay_buffer[torch.randperm(len(r.replay_buffer))[:4]]
            tasks.append(MetaTask(batch[:2], batch[2:], r.params))
        theta = meta_step(
            mode,
            theta,
            rates.with_defaults({"payoff": 0.4}),
            groups,
            loss=loss,
            tasks=tasks,
            max_grad_norm=10.0,
        )
    assert all(torch.allclose(meta[k], theta[k], rtol=1e-5, atol=1e-7) for k in keys)
    # the learner's own targets, or the override of one call; the two kinds differ
    self_targeted = _learner(seq, mode=mode, rates=rates, meta_updates=2)
    assert _equal(self_targeted.meta_update(results, targets="sub-task"), meta)
    other = self_targeted.meta_update(results)
    assert max(float((other[k] - meta[k]).abs().max()) for k in keys) > 1e-4
    with pytest.raises(ValueError, match=re.escape("targets='own'; expected one of ['self', 'sub-task']")):
        self_targeted.meta_update(results, targets="own")


def test_transfer_initial_params_are_the_first_transfer_runs_start_and_not_theta_0(tmp_path):
    # batches of 7 episodes never fill in 6: no gradient step, each run ends where it started
    learner = _learner(_matrix2(), trainer=_trainer(batch_episodes=7))
    init = _learner(
        _matrix2(), trainer=_trainer(batch_episodes=7), workdir=tmp_path
    ).transfer_initial_params()
    assert not any(tmp_path.iterdir())  # it reads and writes no checkpoint
    result = learner.sequential_transfer()
    assert _equal(result.train_results[0].params, init)
    assert _equal(result.train_results[1].params, init)  # the second run starts from the first's end
    assert not _equal(init, learner.initial_params())  # its own init, not meta-training's theta_0


def test_reptile_beta_one_one_task_gives_the_task_params():
    learner = _learner(mode="reptile", rates=MetaRates(alpha=0.0, beta=1.0, groups={"payoff": 1.0}))
    results = learner.meta_train()
    assert _equal(learner.meta_update(results), results[0].params)


def test_reptile_steps_from_the_runs_common_init_towards_their_mean():
    """Reptile's outer step, hand-computed per parameter: ``theta_0 + beta_g * (mean - theta_0)``
    with ``theta_0`` the init both sub-task runs started from; from the mean (MAML's start) the
    step would be zero and Reptile the mean whatever beta. Two steps: ``(1 - beta)**2`` of the way
    left."""
    rates = MetaRates(alpha=0.0, beta=0.5, groups={"payoff": 0.25})
    for steps in (1, 2):
        learner = _learner(_matrix2(), mode="reptile", rates=rates, meta_updates=steps)
        results = learner.meta_train()
        meta, init = learner.meta_update(results), learner.initial_params()
        groups = _groups(learner, meta)
        for key, group in groups.items():
            mean = (results[0].params[key] + results[1].params[key]) / 2
            left = (1 - (0.25 if group == "payoff" else 0.5)) ** steps
            torch.testing.assert_close(meta[key], mean + left * (init[key] - mean))
        assert not _equal(meta, _learner(_matrix2(), mode="mean").meta_update(results))


@pytest.mark.parametrize("rates", [MetaRates(alpha=0.1, beta=0.5), MetaRates(alpha=0.0, beta=0.0)])
def test_the_mean_ablation_is_the_element_wise_mean_of_the_sub_task_runs(rates):
    learner = _learner(_matrix2(), mode="mean", rates=rates, meta_updates=3)
    results = learner.meta_train()
    meta = learner.meta_update(results)
    for key, value in meta.items(True, True):
        torch.testing.assert_close(value, (results[0].params[key] + results[1].params[key]) / 2)
    assert not MetaMode("mean").updates_meta_params and not MetaMode("mean").uses_meta_gradient


def test_beta_payoff_zero_keeps_the_payoff_params_of_the_initial_meta_policy():
    rates = MetaRates(alpha=0.1, beta=0.5, groups={"payoff": 0.0})
    learner = _learner(_matrix2(), mode="maml", rates=rates, meta_updates=2)
    results = learner.meta_train()
    meta = learner.meta_update(results)
    start = _learner(_matrix2(), mode="multitask").meta_update(results)  # the mean: theta_m's start
    groups = _groups(learner, meta)
    payoff = [k for k, g in groups.items() if g == "payoff"]
    utility = [k for k, g in groups.items() if g == "utility"]
    assert payoff and all(torch.equal(meta[k], start[k]) for k in payoff)
    assert any(not torch.equal(meta[k], start[k]) for k in utility)


def test_groups_the_rates_do_not_name_get_the_algorithm_s_default_rates():
    # DCG's default payoff rate is 0.8 * beta: MetaRates(alpha, beta) meta-updates as if it named it.
    learner = _learner(_matrix2(), mode="maml", rates=MetaRates(alpha=0.1, beta=0.5))
    results = learner.meta_train()
    meta = learner.meta_update(results)
    named = _learner(_matrix2(), mode="maml", rates=MetaRates(alpha=0.1, beta=0.5, groups={"payoff": 0.4}))
    assert _equal(meta, named.meta_update(results))
    flat = _learner(_matrix2(), mode="maml", rates=MetaRates(alpha=0.1, beta=0.5, groups={"payoff": 0.5}))
    other = flat.meta_update(results)
    groups = _groups(learner, meta)
    assert any(not torch.equal(meta[k], other[k]) for k, g in groups.items() if g == "payoff")
    assert all(torch.equal(meta[k], other[k]) for k, g in groups.items() if g != "payoff")


def test_maml_batches_larger_than_the_buffer_are_refused():
    learner = _learner(mode="maml", support_batch_episodes=4, query_batch_episodes=4, meta_train_episodes=3)
    results = learner.meta_train()
    with pytest.raises(ValueError, match="support_batch_episodes \\+ query_batch_episodes=8"):
        learner.meta_update(results)


def test_multitask_trains_one_network_jointly_on_all_sub_tasks_and_keeps_it():
    learner = _learner(_matrix2(), mode="multitask")
    (joint,) = learner.meta_train()
    assert [m["task"] for m in joint.episode_metrics] == [0.0, 1.0] * 6  # 2 tasks x 6 episodes
    alone = SubTaskTrainer(
        list(learner.train_tasks),
        learner.algorithm,
        learner.trainer,
        episodes=12,
        seed=derive_seed(3, 5),
        init_params=learner.initial_params(),
    ).run()
    assert _equal(joint.params, alone.params)
    assert _equal(learner.meta_update([joint]), joint.params)  # no meta-update


# with a workdir (checkpoints written by the workers): slow; the workers' equality stays in the default run
@pytest.mark.parametrize("use_workdir", [pytest.param(True, marks=pytest.mark.slow), False])
def test_meta_training_in_worker_processes_equals_in_process(tmp_path, use_workdir):
    here = _learner(_matrix2()).meta_train()
    workdir = tmp_path if use_workdir else None
    there = _learner(_matrix2(), workers=2, workdir=workdir).meta_train()
    assert len(there) == 2
    for a, b in zip(here, there, strict=True):
        assert _equal(a.params, b.params)
        assert a.episode_returns == b.episode_returns
        assert len(a.replay_buffer) == len(b.replay_buffer)
        assert (a.replay_buffer[:] == b.replay_buffer[:]).all()
    if use_workdir:
        assert (tmp_path / "checkpoints" / "meta_train_1.pt").exists()


# -- meta-testing -----------------------------------------------------------------------------------
def test_meta_test_loads_the_meta_params():
    learner = _learner(meta_test_episodes=1, eval_every=1)  # 1 episode < batch_episodes: no learning
    meta = learner.meta_update(learner.meta_train())
    out = learner.meta_test(meta)
    assert _equal(out.params, meta)
    assert out.eval_returns_all[0] == out.eval_returns_all[1] == learner.evaluate(meta)


@pytest.mark.parametrize("use_workdir", [True, False])
def test_chunked_fine_tune_equals_one_uninterrupted_run(tmp_path, use_workdir):
    learner = _learner(meta_test_episodes=7, eval_every=2, workdir=tmp_path if use_workdir else None)
    meta = learner.meta_update(learner.meta_train())
    out = learner.meta_test(meta)
    assert out.eval_at == [0, 2, 4, 6, 7]
    whole = SubTaskTrainer(
        learner.test_task,
        learner.algorithm,
        learner.trainer,
        episodes=7,
        seed=derive_seed(3, 2),
        init_params=meta,
    ).run()
    assert _equal(out.params, whole.params)
    assert out.episode_returns == whole.episode_returns


def test_evaluation_is_greedy_repeatable_and_leaves_the_rng_alone():
    learner = _learner(eval_episodes=3)
    params = learner.meta_train()[0].params
    state = torch.random.get_rng_state()
    first = learner.evaluate(params)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert first == learner.evaluate(params) and len(first) == 3


def test_fine_tune_algorithm_drives_the_meta_test_of_both_protocols():
    fine = _algorithm().replace(eps_start=0.25)
    assert fine.config == DCGConfig(**{**TINY, "eps_start": 0.25})
    learner = _learner(_matrix2(), fine_tune_algorithm=fine)
    assert learner.fine_tune_algorithm is fine
    meta = learner.meta_update(learner.meta_train())
    out = learner.meta_test(meta)
    assert out.episode_metrics[0]["epsilon"] == 0.25  # not the training runs' 1.0
    tuned = SubTaskTrainer(
        learner.test_task, fine, learner.trainer, episodes=4, seed=derive_seed(3, 2), init_params=meta
    ).run()
    assert _equal(out.params, tuned.params)
    transfer = learner.sequential_transfer()
    assert transfer.train_results[0].episode_metrics[0]["epsilon"] == 1.0
    assert transfer.test.episode_metrics[0]["epsilon"] == 0.25
    default = _learner()
    assert default.fine_tune_algorithm is default.algorithm


@pytest.mark.parametrize(
    "changes",
    [{"hidden_size": 16}, {"rank": 2}, {"last_action": False}, {"graph": "cycle"}, {"state_value": True}],
    ids=lambda changes: next(iter(changes)),
)
def test_a_fine_tune_algorithm_with_other_parameters_is_refused(changes):
    (field,) = changes
    assert field in DCG.network_fields
    fine = _algorithm(**changes)
    message = f"fine_tune_algorithm={fine!r}; expected one with the parameters of algorithm={_algorithm()!r}"
    with pytest.raises(ValueError, match=re.escape(message)):
        _learner(fine_tune_algorithm=fine)


def test_a_fine_tune_algorithm_of_another_kind_is_refused():
    with pytest.raises(ValueError, match=r"fine_tune_algorithm=IQL\(.*expected one with the parameters of"):
        _learner(fine_tune_algorithm=IQL(IQLConfig(**TINY)))


def test_meta_test_keeps_the_evaluated_parameters():
    learner = _learner(meta_test_episodes=5, eval_every=2)
    meta = learner.meta_update(learner.meta_train())
    out = learner.meta_test(meta)
    assert out.eval_at == [0, 2, 4, 5] and len(out.eval_params) == 4
    assert _equal(out.eval_params[0], meta) and _equal(out.eval_params[-1], out.params)
    for params, returns in zip(out.eval_params, out.eval_returns_all, strict=True):
        assert learner.evaluate(params) == returns
    after_two = SubTaskTrainer(
        learner.test_task,
        learner.algorithm,
        learner.trainer,
        episodes=2,
        seed=derive_seed(3, 2),
        init_params=meta,
    ).run()
    assert _equal(out.eval_params[1], after_two.params)


def test_progress_bars_name_every_phase(capsys):
    _learner(_matrix2(), progress=True).run()
    err = capsys.readouterr().err
    for desc in (
        "meta-train 1/2 climbing",
        "meta-train 2/2 climbing",
        "meta-update (fomaml)",
        "meta-test climbing",
    ):
        assert desc in err, desc
    assert "return=" in err and "eps=" in err and "loss=" in err
    _learner(_matrix2(), progress=False).run()
    assert capsys.readouterr().err == ""


def test_progress_off_a_terminal_is_plain_lines_per_phase(capsys):
    # progress=None and capsys's stderr is no terminal: LogProgress lines, no tqdm redraws.
    _learner(_matrix2()).run()
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    for desc in (
        "meta-train 1/2 climbing",
        "meta-train 2/2 climbing",
        "meta-update (fomaml)",
        "meta-test climbing",
    ):
        phase = [line for line in lines if f"seed3 {desc}: " in line]
        assert phase, desc
        assert "(100%)" in phase[-1], phase
    assert any("return=" in line for line in lines)


def test_wandb_logs_offline_into_the_workdir(tmp_path, monkeypatch):
    # torchrl's WandbLogger sets WANDB_MODE; monkeypatch restores the environment afterwards.
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    learner = _learner(wandb=True, workdir=tmp_path)
    learner.run()
    learner.sequential_transfer()
    runs = sorted((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 2  # one for C3F, one for the baseline
    assert all(list(run.glob("*.wandb")) for run in runs)


def test_navigation_sequence_runs_and_logs_csv(tmp_path):
    seq = TaskSequence("navigation", 1, (_nav("I"), _nav("II")), _nav("IV"))
    learner = _learner(
        seq,
        meta_train_episodes=3,
        meta_test_episodes=2,
        eval_every=1,
        eval_episodes=1,
        workdir=tmp_path,
        trainer=_trainer(buffer_episodes=4, batch_episodes=1),
    )
    result = learner.run()
    assert len(result.meta_test.episode_returns) == 2
    logs = list((tmp_path / "logs").rglob("*.csv"))
    assert any("meta_test" in str(p) for p in logs) and any("meta_train" in str(p) for p in logs)
    assert (tmp_path / "checkpoints" / "meta_train_1.pt").exists()
    # per episode: the return and the learning metrics, as the run recorded them
    q_log = next(p for p in logs if "meta_train" in str(p) and p.name == "q_value.csv" and "task1" in str(p))
    logged = [float(line.split(",")[-1]) for line in q_log.read_text().splitlines() if line.strip()]
    recorded = [m["q_value"] for m in result.train_results[1].episode_metrics]
    assert len(logged) == len(recorded) == 3
    assert logged == pytest.approx(recorded)


def test_skirmish_sequence_runs_through_the_same_protocol():
    # Another env family, with action masks and unit types changing across sub-tasks.
    seq = task_sequence("skirmish", "symmetric:2s3z_vs_2s3z")

    def cut(task):
        return task.replace_config(episode_limit=8)

    seq = TaskSequence(seq.family, seq.key, tuple(cut(t) for t in seq.train_tasks), cut(seq.test_task))
    learner = _learner(
        seq,
        meta_train_episodes=2,
        meta_test_episodes=2,
        eval_every=2,
        eval_episodes=1,
        trainer=_trainer(batch_episodes=1, buffer_episodes=4),
    )
    result = learner.run()
    assert len(result.train_results) == 2 and len(result.meta_test.episode_returns) == 2
    assert all(m["length"] <= 8 for m in result.meta_test.episode_metrics)
    assert not _equal(result.meta_test.params, result.meta_params)  # fine-tuning trained


def test_rerun_with_workdir_resumes_to_the_same_result(tmp_path):
    first = _learner(workdir=tmp_path).run()
    again = _learner(workdir=tmp_path).run()  # every phase loads its finished checkpoint
    assert _equal(first.meta_params, again.meta_params)
    assert first.meta_test.episode_returns == again.meta_test.episode_returns
    # the evaluations of the rerun are the first run's, not re-evaluations of the final parameters
    assert first.meta_test.eval_returns_all == again.meta_test.eval_returns_all
    for a, b in zip(first.meta_test.eval_params, again.meta_test.eval_params, strict=True):
        assert _equal(a, b)
    assert not _equal(again.meta_test.eval_params[1], again.meta_test.params)


def test_a_checkpoint_past_the_requested_episodes_is_refused(tmp_path):
    path = tmp_path / "run.pt"
    task = make_task("matrix", "climbing")
    SubTaskTrainer(task, _algorithm(), _trainer(), episodes=4, seed=1, checkpoint_path=path).run()
    with pytest.raises(ValueError, match="is at episode 4; expected at most episodes=2"):
        SubTaskTrainer(task, _algorithm(), _trainer(), episodes=2, seed=1, checkpoint_path=path).run()


# -- the baseline -----------------------------------------------------------------------------------
def test_sequential_transfer_chains_the_runs():
    learner = _learner(_matrix2())
    out = learner.sequential_transfer()
    first, second = out.train_results
    chained = SubTaskTrainer(
        learner.train_tasks[1],
        learner.algorithm,
        learner.trainer,
        episodes=6,
        seed=derive_seed(3, 4, 1),
        init_params=first.params,
    ).run()
    assert _equal(second.params, chained.params)
    tuned = SubTaskTrainer(
        learner.test_task,
        learner.algorithm,
        learner.trainer,
        episodes=4,
        seed=derive_seed(3, 2),
        init_params=second.params,
    ).run()
    assert _equal(out.test.params, tuned.params)
    assert out.test.eval_at == [0, 2, 4]


# -- validation -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "changes, match",
    [
        ({"mode": "sgd"}, "mode='sgd'"),
        ({"meta_train_episodes": 0}, "meta_train_episodes=0"),
        ({"meta_test_episodes": -1}, "meta_test_episodes=-1"),
        ({"meta_updates": 0}, "meta_updates=0"),
        ({"eval_every": 0}, "eval_every=0"),
        ({"eval_episodes": 1.5}, "eval_episodes=1.5"),
        ({"support_batch_episodes": 0}, "support_batch_episodes=0"),
        ({"seed": -2}, "seed=-2"),
        ({"rates": 0.1}, "rates=0.1"),
        ({"workers": 0}, "workers=0"),
        ({"max_grad_norm": 0.0}, "max_grad_norm=0.0"),
        ({"meta_targets": "target"}, "meta_targets='target'; expected one of \\['self', 'sub-task'\\]"),
        ({"progress": "yes"}, "progress='yes'"),
        ({"wandb": 1}, "wandb=1"),
        ({"fine_tune_algorithm": 3}, "fine_tune_algorithm=3"),
        ({"algorithm": 3}, "algorithm=3; expected a c3f.algorithms.Algorithm"),
        ({"trainer": 3}, "trainer=3; expected a TrainerConfig"),
    ],
)
def test_bad_arguments(changes, match):
    with pytest.raises(ValueError, match=match):
        _learner(**changes)


def test_negative_rates_are_refused():
    with pytest.raises(ValueError, match=re.escape("MetaRates.groups['payoff']=-0.1")):
        _learner(rates=MetaRates(alpha=0.1, beta=0.1, groups={"payoff": -0.1}))


def test_empty_sequence_and_mismatched_team_sizes():
    seq = task_sequence("matrix", "climbing")
    with pytest.raises(ValueError, match="train_tasks=\\(\\)"):
        _learner(TaskSequence("matrix", "x", (), seq.test_task))
    mixed = TaskSequence("navigation", "x", (_nav("I"), _nav("V")), _nav("IV"))
    with pytest.raises(ValueError, match="train_tasks\\[1\\] has .*same network shape"):
        _learner(mixed)


@pytest.mark.parametrize("protocol", ["run", "c3f"])
def test_meta_batches_larger_than_a_run_holds_fail_before_any_training(tmp_path, protocol):
    from c3f.protocols import make_protocol

    # 6 meta-training episodes hold 6 distinct episodes; MAML draws 4 + 4 of them per step
    learner = _learner(mode="maml", support_batch_episodes=4, query_batch_episodes=4, workdir=tmp_path)
    with pytest.raises(
        ValueError, match=r"query_batch_episodes=8 .*at most the 6 episodes.*meta_train_episodes=6"
    ):
        learner.run() if protocol == "run" else make_protocol("c3f", mode="maml").run(learner)
    assert not any((tmp_path / "checkpoints").glob("*.pt"))  # nothing was trained
    # Reptile draws no batches: the same sizes are fine for it
    assert learner.check_meta_batches("reptile") == (4, 4)
    assert _learner(support_batch_episodes=3, query_batch_episodes=3).check_meta_batches() == (3, 3)


def test_a_missing_evaluations_file_beside_a_fine_tuning_checkpoint_is_an_error_naming_it(tmp_path):
    from c3f.checkpoint import CheckpointError

    learner = _learner(workdir=tmp_path)
    init = learner.initial_params()
    learner.fine_tune(init, "meta_test")
    evals = tmp_path / "checkpoints" / "meta_test_evals.pt"
    evals.unlink()
    for backup in evals.parent.glob("meta_test_evals.pt.prev"):
        backup.unlink()
    with pytest.raises(CheckpointError, match=r"meta_test_evals\.pt is missing .*delete .*meta_test\.pt"):
        learner.fine_tune(init, "meta_test")
