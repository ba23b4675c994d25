import importlib
import pickle

import pytest
from torchrl.envs.utils import check_env_specs

from c3f.envs import FAMILIES, families, make_task, task_sequence, tasks


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_every_family_defines_the_registry_hooks(family):
    module = importlib.import_module(FAMILIES[family])
    assert module.TASKS, family
    assert callable(module.make_env)
    for key, (train, test) in module.SEQUENCES.items():
        assert train and all(name in module.TASKS for name in train), key
        assert test in module.TASKS, key
    assert families() == sorted(FAMILIES)
    assert tasks(family) == list(module.TASKS)


def test_task_sequence_builds_envs_and_tasks_pickle():
    seq = task_sequence("matrix", "climbing", batch_size=[3])
    assert [t.name for t in seq.train_tasks] == ["climbing"]
    env = seq.test_task.make_env()
    assert env.batch_size == (3,)
    check_env_specs(env)
    # Overrides at call time win over the sequence's kwargs.
    assert seq.test_task(batch_size=[2]).batch_size == (2,)
    # Tasks are env factories for worker processes: they must pickle.
    assert pickle.loads(pickle.dumps(seq)) == seq


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: make_task("nope", "I"), "family='nope'"),
        (lambda: make_task("matrix", "nope"), "name='nope'"),
        (lambda: task_sequence("matrix", 99), "key=99"),
    ],
)
def test_unknown_names_raise_value_error_naming_them(call, match):
    with pytest.raises(ValueError, match=match):
        call()
