"""The task registry shared by every c3f env family.

A *family* is a module of :mod:`c3f.envs` (``matrix_games``, ``navigation.tasks``, ...) that
defines three names:

* ``TASKS: Mapping[str, Any]`` -- task name -> a frozen, picklable task config;
* ``SEQUENCES: Mapping[Hashable, tuple[tuple[str, ...], str]]`` -- sequence key ->
  (meta-training task names, meta-testing task name);
* ``make_env(config, **kwargs) -> torchrl.envs.EnvBase`` -- builds the TorchRL env of a config.

The families are listed in the literal dict :data:`FAMILIES` below (no registration by import
side effect); a family's module is imported only when it is first asked for.

Examples:
    >>> from c3f.envs import task_sequence
    >>> seq = task_sequence("matrix", "climbing")
    >>> [t.name for t in seq.train_tasks], seq.test_task.name
    (['climbing'], 'climbing')
    >>> env = seq.test_task.make_env()
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Collection, Hashable, Mapping
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

__all__ = [
    "FAMILIES",
    "Task",
    "TaskSequence",
    "families",
    "make_task",
    "replace_slot_type",
    "task_sequence",
    "tasks",
]

#: family name -> module that defines ``TASKS``, ``SEQUENCES`` and ``make_env``.
FAMILIES: dict[str, str] = {
    "matrix": "c3f.envs.matrix_games",
    "navigation": "c3f.envs.navigation.tasks",
    "skirmish": "c3f.envs.skirmish.tasks",
}


def _family(family: str) -> ModuleType:
    if family not in FAMILIES:
        raise ValueError(f"family={family!r} is not a c3f env family; expected one of {sorted(FAMILIES)}")
    return importlib.import_module(FAMILIES[family])


@dataclass(frozen=True)
class Task:
    """One sub-task: a family, a task name and its config. Picklable, so it can be an env factory
    for worker processes.

    ``env_kwargs`` are passed to the family's ``make_env`` on every call (e.g. ``batch_size``);
    keyword arguments given to :meth:`make_env` override them.
    """

    family: str
    name: str
    config: Any
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def replace_config(self, **changes: Any) -> Task:
        """This task with fields of its (frozen) config replaced, e.g. ``task.replace_config(max_steps=20)``."""
        return dataclasses.replace(self, config=dataclasses.replace(self.config, **changes))

    def make_env(self, **kwargs: Any):
        """Builds this task's TorchRL env."""
        return _family(self.family).make_env(self.config, **{**self.env_kwargs, **kwargs})

    def __call__(self, **kwargs: Any):
        return self.make_env(**kwargs)


@dataclass(frozen=True)
class TaskSequence:
    """A task sequence of the paper: meta-training sub-tasks and one meta-testing sub-task."""

    family: str
    key: Hashable
    train_tasks: tuple[Task, ...]
    test_task: Task

    def replace_config(self, **changes: Any) -> TaskSequence:
        """This sequence with fields of every task's config replaced (:meth:`Task.replace_config`),
        e.g. ``seq.replace_config(max_steps=20)`` for shorter episodes throughout."""
        return dataclasses.replace(
            self,
            train_tasks=tuple(t.replace_config(**changes) for t in self.train_tasks),
            test_task=self.test_task.replace_config(**changes),
        )


def families() -> list[str]:
    """The names of the registered env families."""
    return sorted(FAMILIES)


def tasks(family: str) -> list[str]:
    """The task names of ``family``."""
    return list(_family(family).TASKS)


def make_task(family: str, name: str, **env_kwargs: Any) -> Task:
    """The task ``name`` of ``family`` (call ``.make_env()`` on it, or the task itself, for an env).

    Raises:
        ValueError: for an unknown family or task name; the message lists the valid ones.
    """
    module = _family(family)
    if name not in module.TASKS:
        raise ValueError(
            f"name={name!r} is not a task of family {family!r}; expected one of {list(module.TASKS)}"
        )
    return Task(family, name, module.TASKS[name], dict(env_kwargs))


def task_sequence(family: str, key: Hashable, **env_kwargs: Any) -> TaskSequence:
    """The task sequence ``key`` of ``family``: its meta-training tasks and its meta-testing task.

    Raises:
        ValueError: for an unknown family or sequence key; the message lists the valid ones.
    """
    module = _family(family)
    if key not in module.SEQUENCES:
        raise ValueError(
            f"key={key!r} is not a task sequence of family {family!r}; expected one of {list(module.SEQUENCES)}"
        )
    train_names, test_name = module.SEQUENCES[key]
    return TaskSequence(
        family,
        key,
        tuple(make_task(family, n, **env_kwargs) for n in train_names),
        make_task(family, test_name, **env_kwargs),
    )


def replace_slot_type(config: Any, field_name: str, slot: int, new_type: str, types: Collection[str]) -> Any:
    """The substitution rule of every family: ``config`` with the robot (unit) type in ``slot`` of its
    tuple field ``field_name`` replaced by ``new_type`` -- same world, one team member swapped.

    The families' ``substitute(config, slot, new_type)`` hooks call this on their frozen configs.

    Raises:
        ValueError: ``slot`` outside the team or ``new_type`` not in ``types``.

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass(frozen=True)
        ... class Team:
        ...     members: tuple[str, ...]
        >>> replace_slot_type(Team(("a", "a")), "members", 1, "b", {"a", "b"})
        Team(members=('a', 'b'))
    """
    members = list(getattr(config, field_name))
    if not isinstance(slot, int) or isinstance(slot, bool) or not 0 <= slot < len(members):
        raise ValueError(f"slot={slot!r}; expected an int in [0, {len(members)})")
    if new_type not in types:
        raise ValueError(f"new_type={new_type!r}; expected one of {sorted(types)}")
    members[slot] = new_type
    return dataclasses.replace(config, **{field_name: tuple(members)})
