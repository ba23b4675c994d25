"""Registry hooks of the navigation family: Tasks I-VIII and task sequences 1-4 of Table I.

All eight tasks share one world (:data:`WORLD`: a 6 m x 6 m walled room with a sofa, three oil
barrels and four plants); robots start in a row along the south wall, facing north, TurtleBot3s
in the low slots and e-pucks after them. Tasks I-IV have 5 robots and 5 targets, tasks V-VIII 8
robots and 8 targets. Observation and state sizes are the same for all eight (``F = 83``,
``S = 105``); only ``N`` differs between the 5- and 8-robot tasks.

Because the TurtleBot3s come first, each meta-testing task is a training task with one robot
replaced (:func:`substitute`): e.g. Task IV is Task III with slot 3 turned into a TurtleBot3.

Examples:
    >>> from c3f.envs import make_task, task_sequence
    >>> seq = task_sequence("navigation", 1)
    >>> [t.name for t in seq.train_tasks], seq.test_task.name
    (['I', 'II', 'III'], 'IV')
    >>> make_task("navigation", "VI").config.robot_types.count("epuck")
    5
"""

from __future__ import annotations

import math
from typing import Any

from c3f.envs.navigation.config import ROBOT_TYPES, BoxObstacle, CircleObstacle, NavigationConfig
from c3f.envs.registry import replace_slot_type

__all__ = ["SEQUENCES", "TASKS", "WORLD", "make_env", "substitute", "team_task"]

#: The shared room: a sofa (box), three oil barrels (r = 0.3 m) and four plants (r = 0.2 m).
WORLD: tuple[BoxObstacle | CircleObstacle, ...] = (
    BoxObstacle(center=(-1.3, 0.9), size=(1.8, 0.8), angle=0.0, kind="sofa"),
    CircleObstacle(center=(1.4, 1.3), radius=0.3, kind="barrel"),
    CircleObstacle(center=(0.6, -0.5), radius=0.3, kind="barrel"),
    CircleObstacle(center=(-1.8, -1.1), radius=0.3, kind="barrel"),
    CircleObstacle(center=(2.2, -1.6), radius=0.2, kind="plant"),
    CircleObstacle(center=(-2.3, 2.3), radius=0.2, kind="plant"),
    CircleObstacle(center=(0.4, 2.2), radius=0.2, kind="plant"),
    CircleObstacle(center=(2.4, 2.5), radius=0.2, kind="plant"),
)
_ROW_Y = -2.5  # m: the start row, 0.5 m north of the south wall
_SPACING = 0.6  # m between neighbouring start positions (room for any two robot types)


def team_task(n_turtlebots: int, n_epucks: int, n_targets: int, **overrides: Any) -> NavigationConfig:
    """A task in the shared world: ``n_turtlebots`` TurtleBot3s then ``n_epucks`` e-pucks in a row.

    Args:
        n_turtlebots: TurtleBot3 count (slots ``0 .. n_turtlebots - 1``).
        n_epucks: e-puck count (the following slots).
        n_targets: number of targets.
        overrides: other :class:`NavigationConfig` fields (e.g. ``crashes``, ``max_steps``).

    Examples:
        >>> team_task(1, 1, 3).start_positions
        ((-0.3, -2.5), (0.3, -2.5))
    """
    n = n_turtlebots + n_epucks
    xs = [round((i - (n - 1) / 2) * _SPACING, 6) for i in range(n)]
    fields: dict[str, Any] = {
        "robot_types": ("turtlebot3",) * n_turtlebots + ("epuck",) * n_epucks,
        "start_positions": tuple((x, _ROW_Y) for x in xs),
        "start_headings": (math.pi / 2,) * n,
        "n_targets": n_targets,
        "arena_size": (6.0, 6.0),
        "obstacles": WORLD,
    }
    fields.update(overrides)
    return NavigationConfig(**fields)


#: Table I: (TurtleBot3, e-puck, targets) per task.
_TABLE_I = {
    "I": (1, 4, 5),
    "II": (2, 3, 5),
    "III": (3, 2, 5),
    "IV": (4, 1, 5),
    "V": (1, 7, 8),
    "VI": (3, 5, 8),
    "VII": (5, 3, 8),
    "VIII": (7, 1, 8),
}
#: The smallest cases for diagnosing learning, "<robots>x<targets>" (TurtleBot3s only): one robot /
#: one target (DCG reduces to a DRQN); one robot / two targets (more targets, no teammate); two
#: robots / one target (a teammate, nothing to split); two robots / two targets (the smallest team
#: that must split the targets).
_DIAGNOSTIC = {"1x1": (1, 0, 1), "1x2": (1, 0, 2), "2x1": (2, 0, 1), "2x2": (2, 0, 2)}
#: Table I's tasks I-VIII, then the diagnostic tasks "1x1" .. "2x2"; all share the observation
#: and state sizes (``max_robots = max_targets = 8``).
TASKS: dict[str, NavigationConfig] = {
    name: team_task(*counts) for name, counts in {**_TABLE_I, **_DIAGNOSTIC}.items()
}
#: Table I: sequence -> (three meta-training tasks, the meta-testing task).
SEQUENCES: dict[int, tuple[tuple[str, ...], str]] = {
    1: (("I", "II", "III"), "IV"),
    2: (("I", "III", "IV"), "II"),
    3: (("V", "VI", "VII"), "VIII"),
    4: (("V", "VII", "VIII"), "VI"),
}


def make_env(config: NavigationConfig, **kwargs: Any):
    """Registry hook: the TorchRL :class:`~c3f.envs.navigation.NavigationEnv` of ``config``.

    Args:
        config: the task.
        kwargs: passed to :class:`~c3f.envs.navigation.NavigationEnv` (``batch_size``, ``seed``, ...).

    Examples:
        >>> make_env(TASKS["I"], batch_size=[2]).batch_size
        torch.Size([2])
    """
    from c3f.envs.navigation.torchrl_env import NavigationEnv

    return NavigationEnv(config, **kwargs)


def substitute(config: NavigationConfig, slot: int, new_type: str) -> NavigationConfig:
    """The meta-testing derivation of the paper: the same world and start poses, with the robot of
    ``slot`` replaced by one of type ``new_type`` from the start of every episode.

    (For a robot that crashes *during* an episode, see ``NavigationConfig.crashes``.)

    Args:
        config: the training task.
        slot: the robot slot to replace, in ``[0, config.n_robots)``.
        new_type: a robot type name (see :data:`~c3f.envs.navigation.config.ROBOT_TYPES`).

    Raises:
        ValueError: for a bad slot or type, or if the new robot does not fit at the slot's start.

    Examples:
        >>> substitute(TASKS["III"], 3, "turtlebot3") == TASKS["IV"]
        True
        >>> substitute(TASKS["I"], 5, "epuck")
        Traceback (most recent call last):
        ...
        ValueError: slot=5; expected an int in [0, 5)
    """
    return replace_slot_type(config, "robot_types", slot, new_type, ROBOT_TYPES)
