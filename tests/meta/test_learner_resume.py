"""A MetaLearner killed mid-run and restarted on the same workdir ends exactly as an uninterrupted run."""

import os
import subprocess
import sys
import textwrap
import time

import pytest
import torch
from tensordict import TensorDict

from c3f.algorithms import DCG, DCGConfig
from c3f.envs import TaskSequence, make_task
from c3f.meta import MetaLearner, MetaRates, TrainerConfig

TINY = {"hidden_size": 8}
TINY_TRAINER = {"batch_episodes": 2, "buffer_episodes": 8, "target_update_episodes": 3}
SETTINGS = {
    "mode": "fomaml",
    "meta_train_episodes": 12,
    "meta_test_episodes": 8,
    "eval_every": 4,
    "eval_episodes": 1,
}

_SCRIPT = textwrap.dedent(
    """
    import dataclasses, sys
    import torch
    torch.set_num_threads(1)
    from c3f.algorithms import DCG, DCGConfig
    from c3f.envs import TaskSequence, make_task
    from c3f.meta import MetaLearner, MetaRates, TrainerConfig

    def nav(name):
        task = make_task("navigation", name)
        return task.replace_config(max_steps=6)

    workdir, out = sys.argv[1], sys.argv[2]
    sequence = TaskSequence("navigation", "tiny", (nav("I"), nav("II")), nav("IV"))
    learner = MetaLearner(sequence, DCG(DCGConfig(**{tiny!r})), trainer=TrainerConfig(**{trainer!r}),
                          rates=MetaRates(alpha=0.1, beta=0.05), seed=7, workdir=workdir, checkpoint_every=2,
                          **{settings!r})
    result = learner.run()
    torch.save({{"params": result.meta_test.params.to_dict(),
                 "returns": result.meta_test.episode_returns,
                 "eval_at": result.meta_test.eval_at,
                 "eval_returns": result.meta_test.eval_returns_all,
                 "eval_params": [p.to_dict() for p in result.meta_test.eval_params]}}, out)
    """
).format(tiny=TINY, trainer=TINY_TRAINER, settings=SETTINGS)


def _nav(name):
    task = make_task("navigation", name)
    return task.replace_config(max_steps=6)


def _equal(a, b) -> bool:
    return set(a.keys(True, True)) == set(b.keys(True, True)) and all(
        torch.equal(a[k], b[k]) for k in a.keys(True, True)
    )


@pytest.mark.parametrize(
    "kill_when, finished",
    [
        # the second sub-task's run has begun; the first one is finished
        ("meta_train_1.pt", "meta_train_0.pt"),
        # meta-testing has begun (its first checkpoint, episode 2, is before the evaluation at 4);
        # about 35 s on a 2-core Xeon: slow (the kill in meta-training above stays in the default run)
        pytest.param("meta_test.pt", "meta_train_1.pt", marks=pytest.mark.slow),
    ],
)
def test_killed_meta_learner_resumes_bit_identical(tmp_path, kill_when, finished):
    script, workdir, out = tmp_path / "run.py", tmp_path / "work", tmp_path / "out.pt"
    script.write_text(_SCRIPT)
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "RL_WARNINGS": "0"}

    def launch():
        cmd = [sys.executable, str(script), str(workdir), str(out)]
        return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)

    proc = launch()
    marker = workdir / "checkpoints" / kill_when
    deadline = time.monotonic() + 180
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.kill()  # SIGKILL, mid-run
    assert proc.wait() == -9, "the run finished before it could be killed"
    assert not out.exists()
    done_task = workdir / "checkpoints" / finished
    stamp = done_task.stat().st_mtime_ns
    assert launch().wait(timeout=300) == 0
    # The restart resumed: the finished run was loaded, not trained (and saved) again.
    assert done_task.stat().st_mtime_ns == stamp
    resumed = torch.load(out, weights_only=True)

    sequence = TaskSequence("navigation", "tiny", (_nav("I"), _nav("II")), _nav("IV"))
    learner = MetaLearner(
        sequence,
        DCG(DCGConfig(**TINY)),
        trainer=TrainerConfig(**TINY_TRAINER),
        rates=MetaRates(alpha=0.1, beta=0.05),
        seed=7,
        **SETTINGS,
    )
    full = learner.run().meta_test
    assert _equal(TensorDict(resumed["params"]), full.params)
    assert resumed["returns"] == full.episode_returns
    # The greedy evaluations are those of the parameters after 0, 4 and 8 episodes, not of later ones.
    assert resumed["eval_at"] == full.eval_at == [0, 4, 8]
    assert resumed["eval_returns"] == full.eval_returns_all
    for saved, expected in zip(resumed["eval_params"], full.eval_params, strict=True):
        assert _equal(TensorDict(saved), expected)
