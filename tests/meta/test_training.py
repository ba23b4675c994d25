"""One DCG training run per sub-task: determinism, init params, loss calls, checkpoints, resume."""

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from c3f.algorithms import ALGORITHMS, DCG, DCGConfig, make_algorithm
from c3f.checkpoint import read_checkpoint
from c3f.envs import make_task
from c3f.meta import RunResult, SubTaskTrainer, TrainerConfig, episode_seed
from c3f.meta.training import (
    load_replay_state,
    make_target_updater,
    replay_buffer,
    replay_state,
    trim_padding,
)
from c3f.modules import CoordinationGraph, DCGValueNetwork
from c3f.objectives import DCGLoss
from c3f.testing import RecordingDCG, padded_episodes, params_equal

TINY = {"hidden_size": 8, "eps_anneal_steps": 50}  # the algorithm's
TINY_TRAINER = {"batch_episodes": 2, "buffer_episodes": 6, "target_update_episodes": 3}


def _nav(max_steps=6, name="I"):
    task = make_task("navigation", name)
    return task.replace_config(max_steps=max_steps)


def _dcg(**changes):
    return DCG(DCGConfig(**{**TINY, **changes}))


def _config(**changes):
    return TrainerConfig(**{**TINY_TRAINER, **changes})


# -- configs and algorithm --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("hidden_size", 0),
        ("hidden_size", 2.5),
        ("rank", 0),
        ("lr", -1e-3),
        ("lr", float("nan")),
        ("gamma", 1.5),
        ("eps_start", -0.1),
        ("eps_end", 2.0),
        ("eps_anneal_steps", 0),
        ("graph", "ring"),
        ("last_action", 1),
        ("use_adjacency", "yes"),
    ],
)
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        DCGConfig(**{**TINY, field: value})


@pytest.mark.parametrize(
    "field, value",
    [
        ("grad_clip", 0.0),
        ("batch_episodes", 0),
        ("buffer_episodes", 1),  # < batch_episodes
        ("target_update_episodes", 0),
        ("reward_scale", float("inf")),
        ("reward_loc", "1"),
    ],
)
def test_bad_trainer_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        TrainerConfig(**{**TINY_TRAINER, field: value})


def test_reference_defaults():
    cfg, trainer = DCGConfig(), TrainerConfig()
    assert (cfg.hidden_size, cfg.lr, cfg.optim_alpha, cfg.optim_eps, trainer.grad_clip, cfg.gamma) == (
        64,
        5e-4,
        0.99,
        1e-5,
        10.0,
        0.99,
    )
    assert (trainer.batch_episodes, trainer.buffer_episodes, trainer.target_update_episodes) == (32, 500, 200)
    assert (cfg.eps_start, cfg.eps_end, cfg.eps_anneal_steps, cfg.graph) == (1.0, 0.05, 50_000, "full")


def test_bad_trainer_arguments_raise():
    task = make_task("matrix", "climbing")
    for kwargs, name in [
        ({"episodes": -1, "seed": 0}, "episodes"),
        ({"episodes": 1, "seed": -1}, "seed"),
        ({"episodes": 1, "seed": 0, "checkpoint_every": 0}, "checkpoint_every"),
        ({"episodes": 1, "seed": 0, "episode_limit": 0}, "episode_limit"),
        ({"episodes": 1, "seed": 0, "init_params": 3}, "init_params"),
        ({"episodes": 1, "seed": 0, "on_episode": 3}, "on_episode"),
    ]:
        with pytest.raises(ValueError, match=name):
            SubTaskTrainer(task, _dcg(), _config(), **kwargs)
    with pytest.raises(ValueError, match="config"):
        DCG({"hidden_size": 8})
    with pytest.raises(ValueError, match=r"task_or_env_factory=\[\]; expected a Task or an env factory"):
        SubTaskTrainer([], _dcg(), _config(), episodes=1, seed=0)
    with pytest.raises(ValueError, match=r"algorithm=.*; expected a c3f.algorithms.Algorithm"):
        SubTaskTrainer(task, DCGConfig(**TINY), _config(), episodes=1, seed=0)
    with pytest.raises(ValueError, match=r"config=.*; expected a TrainerConfig or None"):
        SubTaskTrainer(task, _dcg(), DCGConfig(**TINY), episodes=1, seed=0)
    # the trainer config is optional, positional or by keyword
    algorithm = _dcg()
    trainer = SubTaskTrainer(task, algorithm, episodes=1, seed=0)
    assert trainer.algorithm is algorithm and trainer.config == TrainerConfig()
    assert SubTaskTrainer(task, algorithm, config=_config(), episodes=1, seed=0).config == _config()


def test_build_sizes_from_specs():
    env = _nav().make_env()
    parts = _dcg(rank=2).build(env)
    net = parts.loss.value_network
    assert net.graph.n_agents == env.n_agents and net.n_actions == env.n_actions
    assert parts.policy.value_network is net and parts.exploration is not None
    assert parts.exploration is parts.policy.egreedy
    assert isinstance(parts.optimizer, torch.optim.RMSprop)
    group = parts.optimizer.param_groups[0]
    assert (group["lr"], group["alpha"], group["eps"]) == (TINY.get("lr", 5e-4), 0.99, 1e-5)


# -- the run ----------------------------------------------------------------------------------------
def test_run_result_and_buffer_layout():
    algorithm = RecordingDCG(DCGConfig(**TINY))
    result = SubTaskTrainer(_nav(6), algorithm, _config(), episodes=4, seed=0, episode_limit=8).run()
    assert isinstance(result, RunResult)
    assert len(result.episode_returns) == len(result.episode_metrics) == 4
    assert [m["length"] for m in result.episode_metrics] == [6.0] * 4
    # epsilon anneals by the episode's env steps: 1 - 0.95 * 6k / 50
    assert [round(m["epsilon"], 4) for m in result.episode_metrics] == [1.0, 0.886, 0.772, 0.658]
    # padded to the episode limit (8): one [T] item per episode, the mask marks the 6 real steps
    batch = result.replay_buffer.sample()
    assert batch.batch_size == (2, 8)
    assert batch["collector", "mask"].sum(-1).tolist() == [6, 6]
    assert batch["is_init"][:, 0].all() and not batch["is_init"][:, 1:6].any()
    # the actor acts with the trained parameters (shared with the loss)
    trained = TensorDict.from_module(algorithm.parts.policy.value_network).data
    assert params_equal(trained, result.params)


def test_same_seed_identical_params_different_seed_different():
    algorithm = _dcg()
    a = SubTaskTrainer(_nav(), algorithm, _config(), episodes=5, seed=3).run()
    b = SubTaskTrainer(_nav(), algorithm, _config(), episodes=5, seed=3).run()
    c = SubTaskTrainer(_nav(), algorithm, _config(), episodes=5, seed=4).run()
    assert params_equal(a.params, b.params) and a.episode_returns == b.episode_returns
    assert not params_equal(a.params, c.params)
    assert a.episode_returns != c.episode_returns


def test_run_leaves_the_global_rng_alone():
    state = torch.random.get_rng_state()
    SubTaskTrainer(make_task("matrix", "climbing"), _dcg(), _config(), episodes=3, seed=0).run()
    assert torch.equal(torch.random.get_rng_state(), state)


def test_loss_called_once_per_episode_after_warm_up():
    algorithm = RecordingDCG(DCGConfig(**TINY))
    config = _config(batch_episodes=3, buffer_episodes=4)
    result = SubTaskTrainer(make_task("matrix", "climbing"), algorithm, config, episodes=7, seed=0).run()
    assert algorithm.loss_calls == 7 - 3 + 1
    losses = [m["loss"] for m in result.episode_metrics]
    assert all(x != x for x in losses[:2]) and all(x == x for x in losses[2:])  # NaN before learning
    assert len(result.replay_buffer) == 4  # FIFO at capacity


def test_hard_target_copy_every_target_update_episodes():
    algorithm = RecordingDCG(DCGConfig(**TINY))
    SubTaskTrainer(
        make_task("matrix", "climbing"), algorithm, _config(target_update_episodes=2), episodes=4, seed=0
    ).run()
    loss = algorithm.parts.loss
    assert params_equal(loss.value_network_params.data, loss.target_value_network_params.data)  # copied at 4
    algorithm = RecordingDCG(DCGConfig(**TINY))
    SubTaskTrainer(
        make_task("matrix", "climbing"), algorithm, _config(target_update_episodes=2), episodes=5, seed=0
    ).run()
    loss = algorithm.parts.loss
    assert not params_equal(loss.value_network_params.data, loss.target_value_network_params.data)  # step 5


def test_init_params_are_used():
    task = make_task("matrix", "climbing")
    donor = SubTaskTrainer(task, _dcg(), _config(), episodes=4, seed=7).run().params
    # no learning (batch never fills): the result is exactly the loaded parameters
    algorithm = RecordingDCG(DCGConfig(**TINY))
    loaded = SubTaskTrainer(
        task, algorithm, _config(batch_episodes=5), episodes=2, seed=0, init_params=donor
    ).run()
    assert params_equal(loaded.params, donor)
    assert params_equal(algorithm.parts.loss.target_value_network_params.data, donor)
    fresh = SubTaskTrainer(task, _dcg(), _config(batch_episodes=5), episodes=2, seed=0).run()
    assert not params_equal(fresh.params, donor)
    # a plain nested dict works as well
    again = SubTaskTrainer(
        task, _dcg(), _config(batch_episodes=5), episodes=0, seed=0, init_params=donor.to_dict()
    ).run()
    assert params_equal(again.params, donor)


@pytest.mark.parametrize("episodes_per_poll", [1, 2])
def test_initial_params_are_what_the_run_trains_from(episodes_per_poll):
    task = _nav(4)
    config = _config(batch_episodes=5, episodes_per_poll=episodes_per_poll)  # the batch never fills

    def trainer(seed, **kwargs):
        return SubTaskTrainer(task, _dcg(), config, episodes=2, seed=seed, **kwargs)

    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    init = trainer(4).initial_params()
    assert torch.equal(torch.random.get_rng_state(), before)  # the caller's stream is left alone
    # no gradient step in the run: its final parameters are the ones it started from
    assert params_equal(trainer(4).run().params, init)
    assert not params_equal(trainer(5).initial_params(), init)  # the init follows the seed
    donor = trainer(5).initial_params()
    assert params_equal(trainer(4, init_params=donor).initial_params(), donor)


def test_episode_limit_truncates_longer_episodes():
    result = SubTaskTrainer(_nav(10), _dcg(), _config(), episodes=3, seed=0, episode_limit=4).run()
    assert [m["length"] for m in result.episode_metrics] == [4.0] * 3
    batch = result.replay_buffer.sample()
    assert batch.batch_size == (2, 4) and batch["next", "truncated"][:, -1].all()
    assert not batch["next", "terminated"].any()


def test_env_seed_depends_on_seed_and_episode():
    seeds = {episode_seed(s, e) for s in range(5) for e in range(5)}
    assert len(seeds) == 25


def test_dynamic_graph_runs():
    result = SubTaskTrainer(
        _nav(), _dcg(use_adjacency=True, graph="cycle"), _config(), episodes=3, seed=0
    ).run()
    assert (
        len(result.episode_returns) == 3
        and result.episode_metrics[-1]["loss"] == result.episode_metrics[-1]["loss"]
    )


# -- checkpoints ------------------------------------------------------------------------------------
def test_checkpoint_is_atomic_and_loads_weights_only(tmp_path):
    path = tmp_path / "run.pt"
    algorithm = _dcg()
    result = SubTaskTrainer(
        _nav(), algorithm, _config(), episodes=5, seed=0, checkpoint_path=path, checkpoint_every=2
    ).run()
    # no .tmp left behind; the previous checkpoint is kept as the backup
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.pt", "run.pt.prev"]
    state = read_checkpoint(path)
    assert state["episode"] == 5 and state["episode_returns"] == result.episode_returns
    assert {"params", "target_params", "optimizer", "epsilon", "replay_buffer", "rng_state"} <= set(state)
    assert params_equal(TensorDict(state["params"]), result.params)
    # a finished run resumes to the same result without training further
    algorithm = RecordingDCG(DCGConfig(**TINY))
    again = SubTaskTrainer(_nav(), algorithm, _config(), episodes=5, seed=0, checkpoint_path=path).run()
    assert algorithm.loss_calls == 0
    assert params_equal(again.params, result.params) and again.episode_returns == result.episode_returns
    assert len(again.replay_buffer) == len(result.replay_buffer)
    # a checkpoint of another seed is refused
    with pytest.raises(ValueError, match="seed"):
        SubTaskTrainer(_nav(), _dcg(), _config(), episodes=5, seed=1, checkpoint_path=path).run()


def test_resume_in_process_matches_uninterrupted(tmp_path):
    path = tmp_path / "run.pt"
    full = SubTaskTrainer(_nav(), _dcg(), _config(), episodes=9, seed=2).run()
    # stop after 4 episodes (checkpoint at 4), then continue to 9 from the checkpoint, checkpointing
    # at another interval: how often a run is checkpointed is not part of what it computes
    SubTaskTrainer(
        _nav(), _dcg(), _config(), episodes=4, seed=2, checkpoint_path=path, checkpoint_every=4
    ).run()
    resumed = SubTaskTrainer(
        _nav(), _dcg(), _config(), episodes=9, seed=2, checkpoint_path=path, checkpoint_every=3
    ).run()
    assert params_equal(full.params, resumed.params)
    assert full.episode_returns == resumed.episode_returns


def _episodes(first: int, k: int) -> TensorDict:
    values = torch.arange(first, first + k, dtype=torch.float32)
    return TensorDict({"obs": values[:, None].expand(k, 3).clone(), "done": values[:, None] > 4}, [k])


# not yet full; full; wrapped round (the write cursor at 2, saved whole)
@pytest.mark.parametrize("written", [3, 5, 7])
def test_a_replay_is_saved_with_its_stored_episodes_and_loads_back_at_its_capacity(written):
    config = TrainerConfig(batch_episodes=2, buffer_episodes=5)
    original = replay_buffer(config)
    original.extend(_episodes(0, written))
    stored = min(written, 5)
    state = replay_state(original)
    rows = state["_storage"]["_storage"]
    assert {key: value.shape[0] for key, value in rows.items()} == dict.fromkeys(rows, stored)
    assert rows._metadata[""]["batch_size"] == torch.Size([stored])  # a TensorDict of those rows
    loaded = replay_buffer(config)
    load_replay_state(loaded, state)
    assert len(loaded) == stored and loaded.storage._storage.shape == (5,)
    assert (
        loaded._writer.state_dict()
        == original._writer.state_dict()
        == {
            "_cursor": written % 5,
            "_write_count": written,
        }
    )
    # (rows after the stored ones: zeros here, never-written memory there; neither is ever sampled)
    assert (loaded.storage._storage[:stored] == original.storage._storage[:stored]).all()
    # both go on the same way: the next episodes land at the same rows (wrapping round)
    for buffer in (original, loaded):
        buffer.extend(_episodes(10, 4))
    assert (loaded.storage._storage == original.storage._storage).all()


def test_a_whole_replay_state_dict_still_loads_and_one_of_another_capacity_is_refused():
    config = TrainerConfig(batch_episodes=2, buffer_episodes=5)
    original = replay_buffer(config)
    original.extend(_episodes(0, 3))
    loaded = replay_buffer(config)
    load_replay_state(loaded, original.state_dict())  # a checkpoint written before replay_state
    assert len(loaded) == 3 and (loaded.storage._storage[:3] == original.storage._storage[:3]).all()
    smaller = replay_buffer(TrainerConfig(batch_episodes=2, buffer_episodes=4))
    with pytest.raises(ValueError, match=r"replay state's rows=5; expected 3 .* or 4"):
        load_replay_state(smaller, original.state_dict())


def test_a_checkpoint_holds_the_stored_episodes_not_the_replay_capacity(tmp_path):
    """A replay that has not filled is saved at its size (a 2000-battle skirmish replay is about
    1 GB of rows): the checkpoint of a run with room for 600 episodes is that of one with room
    for 6, give or take the bytes of the numbers."""
    sizes = {}
    for capacity in (6, 600):
        path = tmp_path / f"run{capacity}.pt"
        config = _config(buffer_episodes=capacity)
        SubTaskTrainer(
            _nav(), _dcg(), config, episodes=2, seed=0, checkpoint_path=path, checkpoint_every=2
        ).run()
        sizes[capacity] = path.stat().st_size
        rows = read_checkpoint(path)["replay_buffer"]["_storage"]["_storage"]
        assert {value.shape[0] for value in rows.values()} == {2}
    assert sizes[600] < 1.1 * sizes[6]


def test_reward_scaling_changes_the_learning_signal_not_the_recorded_returns():
    raw = SubTaskTrainer(_nav(), _dcg(), _config(), episodes=2, seed=4).run()
    scaled = SubTaskTrainer(
        _nav(), _dcg(), _config(reward_scale=0.5, reward_loc=-1.0), episodes=2, seed=4
    ).run()
    # Before the first update (batch_episodes=2) both runs act alike: same episodes, same returns.
    assert scaled.episode_returns == raw.episode_returns
    r_raw, r_scaled = raw.replay_buffer[:]["next", "reward"], scaled.replay_buffer[:]["next", "reward"]
    torch.testing.assert_close(r_scaled, r_raw * 0.5 - 1.0)
    assert float(r_raw.sum()) == pytest.approx(sum(raw.episode_returns), rel=1e-5)


def test_the_buffer_keeps_no_recurrent_state_the_loss_recomputes_it():
    result = SubTaskTrainer(_nav(), _dcg(), _config(), episodes=2, seed=0).run()
    keys = set(result.replay_buffer[:].keys(True, True))
    assert ("agents", "rnn_hidden") not in keys and ("next", "agents", "rnn_hidden") not in keys
    assert ("agents", "observation") in keys and ("next", "agents", "observation") in keys


def test_on_episode_sees_every_trained_episode_once_also_across_a_resume(tmp_path):
    calls = []
    hook = lambda episode, row: calls.append((episode, row["return"]))  # noqa: E731
    path = tmp_path / "run.pt"
    SubTaskTrainer(_nav(), _dcg(), _config(), episodes=4, seed=2, checkpoint_path=path, on_episode=hook).run()
    result = SubTaskTrainer(
        _nav(), _dcg(), _config(), episodes=7, seed=2, checkpoint_path=path, on_episode=hook
    ).run()
    assert [e for e, _ in calls] == list(range(7))
    assert [r for _, r in calls] == result.episode_returns


# -- joint training on several tasks (the multitask ablation) ---------------------------------------
def test_joint_training_alternates_the_tasks_into_one_buffer_padded_to_the_longest():
    tasks = [_nav(4, "I"), _nav(6, "II")]
    algorithm = RecordingDCG(DCGConfig(**TINY))
    result = SubTaskTrainer(tasks, algorithm, _config(), episodes=5, seed=1).run()
    assert [m["task"] for m in result.episode_metrics] == [0.0, 1.0, 0.0, 1.0, 0.0]
    assert [m["length"] for m in result.episode_metrics] == [4.0, 6.0, 4.0, 6.0, 4.0]
    assert len(result.replay_buffer) == 5
    stored = result.replay_buffer[:]
    assert stored.batch_size == (5, 6)  # padded to task II's limit
    assert stored["collector", "mask"].sum(-1).tolist() == [4, 6, 4, 6, 4]
    again = SubTaskTrainer(tasks, _dcg(), _config(), episodes=5, seed=1).run()
    assert params_equal(result.params, again.params)
    # one task in a list is the plain single-task run
    single = SubTaskTrainer(_nav(4, "I"), _dcg(), _config(), episodes=3, seed=1).run()
    listed = SubTaskTrainer([_nav(4, "I")], _dcg(), _config(), episodes=3, seed=1).run()
    assert params_equal(single.params, listed.params) and single.episode_returns == listed.episode_returns


def test_trim_padding_cuts_a_batch_after_the_last_step_any_episode_fills():
    td = padded_episodes([3, 5, 2], 8, n_agents=2, n_actions=3, observation_size=4)
    cut = trim_padding(td)
    assert cut.batch_size == (3, 5)
    assert torch.equal(cut["agents", "observation"], td["agents", "observation"][:, :5])
    assert torch.equal(cut["next", "agents", "observation"], td["next", "agents", "observation"][:, :5])
    full = padded_episodes([3, 8], 8, n_agents=2, n_actions=3, observation_size=4)
    assert trim_padding(full) is full
    unmasked = full.exclude(("collector", "mask"))
    assert trim_padding(unmasked) is unmasked
    with pytest.raises(ValueError, match="expected episodes"):
        trim_padding(td[:, 0])
    sliced = td.clone()
    sliced["next", "done"][0, 2] = False  # a slice of an episode: its n-step targets read on
    assert trim_padding(sliced) is sliced


def test_the_dcg_loss_of_a_cut_batch_is_the_uncut_batchs():
    td = padded_episodes([6, 3, 4], 10, n_agents=3, n_actions=4, observation_size=5, seed=2)
    loss = DCGLoss(DCGValueNetwork(5, 4, CoordinationGraph.full(3), hidden_size=8), delay_value=False)
    params = list(loss.value_network_params.values(True, True))
    outs = [loss(batch) for batch in (td, trim_padding(td))]
    assert trim_padding(td).batch_size == (3, 6)
    grads = [torch.autograd.grad(out["loss"], params) for out in outs]
    for key in ("loss", "td_error_abs", "q_value", "target_value"):
        torch.testing.assert_close(outs[1][key], outs[0][key], rtol=1e-6, atol=1e-7)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_algorithms_loss_of_a_cut_batch_is_the_uncut_batchs(name):
    """On the replay of a real (tiny) run of 4- and 6-step tasks: a batch of the 4-step episodes,
    stored padded to 6 steps, gives the same loss, statistics and gradients when cut to 4 (the
    trainer's batches), for each algorithm's own loss (RODE's role intervals, QTRAN's terms, ...)."""
    torch.manual_seed(0)
    tasks = [_nav(4, "I"), _nav(6, "II")]
    algorithm = make_algorithm(name, hidden_size=8, eps_anneal_steps=50)
    result = SubTaskTrainer(tasks, algorithm, _config(buffer_episodes=8), episodes=8, seed=0).run()
    parts = algorithm.build(tasks[1].make_env())
    parts.params.data.update_(result.params)
    if getattr(parts.loss, "delay_value", False):
        make_target_updater(parts.loss, _config())
    # in float64, so that what remains of the comparison is the cut, not float32 rounding
    # (gradients of 1e4 differ by 1e-3 in float32 between two batch shapes)
    parts.loss.double()
    stored = result.replay_buffer[:].apply(lambda x: x.double() if x.is_floating_point() else x)
    batch = stored[stored["collector", "mask"].sum(-1) == 4]
    assert batch.batch_size == (4, 6) and trim_padding(batch).batch_size == (4, 4)
    params = [p for p in parts.loss.parameters() if p.requires_grad]
    outs, grads = [], []
    for td in (batch, trim_padding(batch)):
        out = parts.loss(td)
        outs.append(out.detach())
        grads.append(torch.autograd.grad(out["loss"], params, allow_unused=True))
    for key in sorted(outs[0].keys()):  # (a TensorDict iterates over its batch dims)
        torch.testing.assert_close(outs[1][key], outs[0][key], msg=key)
    for a, b in zip(*grads, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b)


def test_a_run_learns_from_batches_cut_after_their_longest_episode():
    """Tasks of 4 and 6 steps in one replay (padded to 6): a batch of two 4-step episodes reaches
    the loss as 4 steps, any batch with a 6-step one as 6; no batch ends in padding."""
    tasks = [_nav(4, "I"), _nav(6, "II")]
    algorithm = RecordingDCG(DCGConfig(**TINY))
    seen = []
    trainer = SubTaskTrainer(tasks, algorithm, _config(), episodes=9, seed=1)
    build = algorithm.build

    def build_and_record(env):
        parts = build(env)
        parts.loss.register_forward_hook(
            lambda _m, args, _o: seen.append(args[0]["collector", "mask"].clone())
        )
        return parts

    algorithm.build = build_and_record
    trainer.run()
    assert len(seen) == 9 - 2 + 1
    assert all(mask[:, -1].any() for mask in seen)
    assert {mask.shape[-1] for mask in seen} == {4, 6}


def test_joint_training_refuses_tasks_of_different_sizes():
    with pytest.raises(ValueError, match="different .* sizes"):
        SubTaskTrainer(
            [_nav(4), make_task("matrix", "climbing")], _dcg(), _config(), episodes=1, seed=0
        ).run()


_SCRIPT = textwrap.dedent(
    """
    import dataclasses, sys, warnings
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    import torch
    torch.set_num_threads(1)
    from c3f.envs import make_task
    from c3f.algorithms import ALGORITHMS, DCG, DCGConfig, make_algorithm
    from c3f.meta import SubTaskTrainer, TrainerConfig
    path, out, episodes = sys.argv[1], sys.argv[2], int(sys.argv[3])
    task = make_task("navigation", "I")
    task = task.replace_config(max_steps=6)
    algorithm, config = DCG(DCGConfig(**{tiny!r})), TrainerConfig(**{tiny_trainer!r})
    result = SubTaskTrainer(task, algorithm, config, episodes=episodes, seed=5, checkpoint_path=path, checkpoint_every=3).run()
    torch.save({{"params": result.params.to_dict(), "returns": result.episode_returns}}, out)
    """
).format(tiny=TINY, tiny_trainer=TINY_TRAINER)


def _python(script: Path, *args) -> subprocess.Popen:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "RL_WARNINGS": "0"}
    return subprocess.Popen(
        [sys.executable, str(script), *map(str, args)], env=env, stdout=subprocess.DEVNULL
    )


# About 30 s on a 2-core Xeon: with the slow tests; a MetaLearner killed in the middle of a trainer's
# run resumes bit-identically in tests/meta/test_learner_resume.py, in the default run.
@pytest.mark.slow
def test_killed_subprocess_resumes_bit_identical(tmp_path):
    episodes = 40
    script = tmp_path / "train.py"
    script.write_text(_SCRIPT)
    ckpt, out = tmp_path / "run.pt", tmp_path / "out.pt"
    proc = _python(script, ckpt, out, episodes)
    deadline = time.monotonic() + 120
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    time.sleep(0.2)  # land inside a later checkpoint interval
    proc.kill()  # SIGKILL, mid-run
    assert proc.wait() == -9, "the run finished before it could be killed"
    killed_at = read_checkpoint(ckpt)["episode"]
    assert 0 < killed_at < episodes
    assert not out.exists()

    resumed = _python(script, ckpt, out, episodes)
    assert resumed.wait(timeout=300) == 0
    result = torch.load(out, weights_only=True)

    full = SubTaskTrainer(_nav(), _dcg(), _config(), episodes=episodes, seed=5).run()
    assert params_equal(TensorDict(result["params"]), full.params)
    assert result["returns"] == full.episode_returns
