"""Registry hooks of the ``"skirmish"`` family: the paper's three StarCraft II task groups (Fig. 6).

Each group has three sub-tasks; each sub-task is in turn the meta-testing task while the other two
are the meta-training tasks, so there are 9 sequences, keyed ``"<group>:<meta-testing task>"``.
Within a group all sub-tasks have the same team sizes (5 v 5, or 5 v 6 for Asymmetric II), hence
the same observation/state/action sizes; to mix groups, pass ``max_allies``/``max_enemies``.

Examples:
    >>> from c3f.envs import task_sequence
    >>> seq = task_sequence("skirmish", "asymmetric_1:1s4z_vs_2s3z")
    >>> [t.name for t in seq.train_tasks], seq.test_task.name
    (['2s3z_vs_3s2z', '3s2z_vs_4s1z'], '1s4z_vs_2s3z')
    >>> env = seq.test_task.make_env(batch_size=[2])
    >>> env.observation_spec["agents", "observation"].shape
    torch.Size([2, 5, 80])
    >>> substitute(TASKS["2s3z_vs_2s3z"], 0, "zealot").allies
    ('zealot', 'stalker', 'zealot', 'zealot', 'zealot')
"""

from __future__ import annotations

from typing import Any

from c3f.envs.skirmish.scenario import SkirmishScenario
from c3f.envs.skirmish.torchrl_env import SkirmishEnv

__all__ = ["GROUPS", "SEQUENCES", "TASKS", "make_env", "substitute"]

#: task group -> its three sub-tasks, as in the paper's Fig. 6.
GROUPS: dict[str, tuple[str, ...]] = {
    "symmetric": ("2s3z_vs_2s3z", "3s2z_vs_3s2z", "1s4z_vs_1s4z"),
    "asymmetric_1": ("1s4z_vs_2s3z", "2s3z_vs_3s2z", "3s2z_vs_4s1z"),
    "asymmetric_2": ("2s3z_vs_2s4z", "3s2z_vs_3s3z", "1s4z_vs_1s5z"),
}

#: task name -> scenario (SMAC's 2s3z map layout and its 120-step limit for every sub-task).
TASKS: dict[str, SkirmishScenario] = {
    name: SkirmishScenario.from_name(name) for names in GROUPS.values() for name in names
}

#: ``"<group>:<held-out task>"`` -> (meta-training tasks, meta-testing task).
SEQUENCES: dict[str, tuple[tuple[str, ...], str]] = {
    f"{group}:{held_out}": (tuple(t for t in names if t != held_out), held_out)
    for group, names in GROUPS.items()
    for held_out in names
}


def make_env(config: SkirmishScenario, **kwargs: Any) -> SkirmishEnv:
    """Registry hook: the TorchRL env of a scenario.

    Args:
        config: the task's scenario.
        **kwargs: keyword arguments of :class:`~c3f.envs.skirmish.torchrl_env.SkirmishEnv`
            (``batch_size``, ``device``, ``max_allies``, ``max_enemies``, ``seed``, ``compile_core``).

    Examples:
        >>> env = make_env(TASKS["2s3z_vs_2s3z"], batch_size=[4], max_enemies=6)
        >>> env.observation_spec["state"].shape
        torch.Size([4, 131])
    """
    if not isinstance(config, SkirmishScenario):
        raise ValueError(f"config={config!r}; expected a SkirmishScenario")
    return SkirmishEnv(config, **kwargs)


def substitute(config: SkirmishScenario, slot: int, new_type: str) -> SkirmishScenario:
    """The config with the ally in ``slot`` replaced by a unit of ``new_type`` (e.g. a stalker by a zealot).

    Args:
        config: the task's scenario.
        slot: allied slot, ``0 <= slot < config.n_allies``.
        new_type: ``"stalker"`` or ``"zealot"``.

    Examples:
        >>> substitute(TASKS["1s4z_vs_1s4z"], 1, "stalker").name
        '2s3z_vs_1s4z'
    """
    if not isinstance(config, SkirmishScenario):
        raise ValueError(f"config={config!r}; expected a SkirmishScenario")
    return config.with_ally_type(slot, new_type)
