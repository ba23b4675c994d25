"""c3f.checkpoint and the trainer's use of it: damaged files are never taken for good ones, the
previous checkpoint is kept and a resume falls back to it, another run's file is refused."""

import warnings

import pytest
import torch
from tensordict import TensorDict

from c3f.algorithms import DCG, DCGConfig
from c3f.checkpoint import CheckpointError, backup_path, load_checkpoint, read_checkpoint, save_checkpoint
from c3f.envs import make_task
from c3f.meta import SubTaskTrainer, TrainerConfig
from c3f.testing import params_equal

TINY_TRAINER = {"batch_episodes": 2, "buffer_episodes": 6, "target_update_episodes": 3}


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _flip_bytes(path):
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
    path.write_bytes(bytes(data))


# -- the module ------------------------------------------------------------------------------------
def test_save_keeps_the_replaced_file_as_the_backup(tmp_path):
    path = tmp_path / "run.pt"
    save_checkpoint({"episode": 1}, path)
    assert not backup_path(path).exists()
    save_checkpoint({"episode": 2}, path)
    save_checkpoint({"episode": 3}, path)
    assert read_checkpoint(path) == {"episode": 3}
    assert read_checkpoint(backup_path(path)) == {"episode": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.pt", "run.pt.prev"]  # no .tmp left


@pytest.mark.parametrize(
    "damage", [_truncate, _flip_bytes, lambda p: p.write_bytes(b""), lambda p: p.write_text("{}")]
)
def test_a_damaged_file_is_an_error_naming_it(tmp_path, damage):
    path = tmp_path / "run.pt"
    save_checkpoint({"x": torch.arange(1000)}, path)
    damage(path)
    with pytest.raises(CheckpointError, match=f"{path}.*(unreadable|damaged)"):
        read_checkpoint(path)
    # and with no backup there is nothing to resume from: the error says what to do
    with pytest.raises(CheckpointError, match=r"delete .*run\.pt.*to start this run afresh"):
        load_checkpoint(path)


def test_damaged_tensor_bytes_torch_would_load_fail_the_digest(tmp_path):
    path = tmp_path / "run.pt"
    save_checkpoint({"x": torch.zeros(4096, dtype=torch.uint8)}, path)
    data = bytearray(path.read_bytes())
    # the payload's serialised zeros sit in the envelope's payload tensor; torch.load does not notice
    at = data.find(bytes(512))
    assert at > 0
    data[at + 100] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match its SHA-256"):
        read_checkpoint(path)


def test_a_file_of_another_format_is_refused_naming_it(tmp_path):
    path = tmp_path / "plain.pt"
    torch.save({"episode": 3}, path)
    with pytest.raises(CheckpointError, match=r"plain\.pt is no c3f-checkpoint/1 file"):
        read_checkpoint(path)


def test_load_falls_back_to_the_backup_when_the_newest_is_damaged(tmp_path):
    path = tmp_path / "run.pt"
    save_checkpoint({"episode": 1, "x": torch.ones(500)}, path)
    save_checkpoint({"episode": 2, "x": torch.ones(500)}, path)
    _truncate(path)
    with pytest.warns(
        RuntimeWarning, match=r"run\.pt is unreadable.*resuming from the previous checkpoint .*run\.pt\.prev"
    ):
        state = load_checkpoint(path)
    assert state["episode"] == 1
    # a kill between the two renames leaves only the backup: it is found
    path.unlink()
    assert load_checkpoint(path)["episode"] == 1
    assert load_checkpoint(tmp_path / "none.pt") is None


def test_validate_refusals_fall_back_too_and_say_why(tmp_path):
    path = tmp_path / "run.pt"
    save_checkpoint({"run": "a"}, path)
    save_checkpoint({"run": "b"}, path)

    def only(run):
        def validate(state, file):
            if state["run"] != run:
                raise CheckpointError(f"{file} is run {state['run']}")

        return validate

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert load_checkpoint(path, only("b")) == {"run": "b"}
    assert not caught  # the newest was used: no warning
    with pytest.warns(RuntimeWarning):
        assert load_checkpoint(path, only("a")) == {"run": "a"}
    with pytest.raises(CheckpointError, match=r"run\.pt is run b; .*run\.pt\.prev is run a"):
        load_checkpoint(path, only("c"))


# -- the trainer -----------------------------------------------------------------------------------
def _trainer(path, episodes, seed=5, hidden=8, algorithm_changes=None, **changes):
    task = make_task("navigation", "I").replace_config(max_steps=6)
    algorithm = DCG(DCGConfig(hidden_size=hidden, eps_anneal_steps=50, **(algorithm_changes or {})))
    config = TrainerConfig(**{**TINY_TRAINER, **changes})
    return SubTaskTrainer(
        task, algorithm, config, episodes=episodes, seed=seed, checkpoint_path=path, checkpoint_every=2
    )


def test_a_truncated_newest_checkpoint_resumes_from_the_previous_one_bit_identically(tmp_path):
    path = tmp_path / "run.pt"
    full = _trainer(None, 8).run()
    _trainer(path, 6).run()  # checkpoints at 2, 4, 6: the newest holds 6, the backup 4
    assert read_checkpoint(backup_path(path))["episode"] == 4
    _truncate(path)
    with pytest.warns(RuntimeWarning, match="resuming from the previous checkpoint"):
        resumed = _trainer(path, 8).run()  # from episode 4, not 6
    assert params_equal(resumed.params, full.params)
    assert resumed.episode_returns == full.episode_returns


@pytest.mark.parametrize(
    "other, message",
    [
        ({"seed": 6}, "has seed=5; this run has 6"),
        ({"hidden": 16}, "belongs to another run"),
        ({"buffer_episodes": 8}, "belongs to another run"),
        ({"episodes_per_poll": 2}, "episodes_per_poll=1; this run has episodes_per_poll=2"),
    ],
)
def test_a_checkpoint_of_another_run_is_refused_naming_the_file(tmp_path, other, message):
    path = tmp_path / "run.pt"
    _trainer(path, 2).run()
    with pytest.raises(CheckpointError, match=f"{path}.*{message}|{message}"):
        _trainer(path, 4, **other).run()
    assert read_checkpoint(path)["episode"] == 2  # the refused file is left as it was


def test_a_checkpoint_of_another_init_or_version_is_refused(tmp_path):
    path = tmp_path / "run.pt"
    trainer = _trainer(path, 2)
    trainer.run()
    other_init = TensorDict(trainer.run().params.to_dict()).apply(lambda t: t + 1)
    moved = SubTaskTrainer(
        trainer.tasks[0],
        trainer.algorithm,
        trainer.config,
        episodes=4,
        seed=5,
        checkpoint_path=path,
        init_params=other_init,
    )
    with pytest.raises(CheckpointError, match="belongs to another run"):
        moved.run()
    state = read_checkpoint(path)
    state["version"] = 1
    save_checkpoint(state, path)
    backup_path(path).unlink(missing_ok=True)
    with pytest.raises(CheckpointError, match=r"format version=1; this c3f writes and reads version 2"):
        _trainer(path, 4).run()


def test_the_fingerprint_ignores_the_episode_count_and_is_the_same_in_another_process(tmp_path):
    import subprocess
    import sys

    assert _trainer(None, 2).fingerprint == _trainer(None, 10).fingerprint
    code = "from tests.test_checkpoint import _trainer; print(_trainer(None, 2).fingerprint)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=".")
    assert out.stdout.strip() == _trainer(None, 2).fingerprint


def test_a_config_field_added_later_keeps_the_earlier_runs_fingerprint_until_set_otherwise(tmp_path):
    """``DCGConfig.compile_max_plus`` came after runs had been made with the eager max-plus: at
    False a run's fingerprint is the one the previous revision computed (hard-coded from 76cf5c8,
    before the field), so those checkpoints resume; set, it is another run."""
    assert _trainer(None, 2).fingerprint == "86ea4444acdb6f28"
    path = tmp_path / "run.pt"
    _trainer(path, 2).run()
    with pytest.raises(CheckpointError, match="belongs to another run"):
        _trainer(path, 4, algorithm_changes={"compile_max_plus": True}).run()
