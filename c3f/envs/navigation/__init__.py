"""Heterogeneous multi-robot navigation on pymunk: the paper's Section IV-A testbed.

TurtleBot3-like and e-puck-like differential-drive robots cover random targets in a walled room
with obstacles; the team reward is eq. (6). One simulator core (:mod:`.core`), two thin
front-ends: :class:`NavigationEnv` (TorchRL, batched) and :class:`NavigationParallelEnv`
(PettingZoo). Tasks I-VIII and task sequences 1-4 of Table I are in :mod:`.tasks` and in the
shared registry (``c3f.envs.make_task("navigation", "IV")``).

Examples:
    >>> from c3f.envs import make_task
    >>> env = make_task("navigation", "IV").make_env(batch_size=[2], seed=0)
    >>> env.reset()["agents", "observation"].shape
    torch.Size([2, 5, 83])
"""

from c3f.envs.navigation.config import (
    ACTION_NAMES,
    EPUCK,
    ROBOT_TYPES,
    TURTLEBOT3,
    TYPE_NAMES,
    BoxObstacle,
    CircleObstacle,
    Crash,
    NavigationConfig,
    RobotType,
)
from c3f.envs.navigation.core import NavigationCore, StepResult
from c3f.envs.navigation.pettingzoo_env import NavigationParallelEnv
from c3f.envs.navigation.plotting import plot_rollout, plot_trajectories, render_frame
from c3f.envs.navigation.policies import (
    GreedyAssignmentPolicy,
    NavigationPolicy,
    NearestTargetPolicy,
    RandomPolicy,
    ReferenceReturns,
    StopPolicy,
    reference_returns,
)
from c3f.envs.navigation.tasks import SEQUENCES, TASKS, substitute
from c3f.envs.navigation.torchrl_env import NavigationEnv

__all__ = [
    "ACTION_NAMES",
    "EPUCK",
    "ROBOT_TYPES",
    "SEQUENCES",
    "TASKS",
    "TURTLEBOT3",
    "TYPE_NAMES",
    "BoxObstacle",
    "CircleObstacle",
    "Crash",
    "GreedyAssignmentPolicy",
    "NavigationConfig",
    "NavigationCore",
    "NavigationEnv",
    "NavigationParallelEnv",
    "NavigationPolicy",
    "NearestTargetPolicy",
    "RandomPolicy",
    "ReferenceReturns",
    "RobotType",
    "StepResult",
    "StopPolicy",
    "plot_rollout",
    "plot_trajectories",
    "reference_returns",
    "render_frame",
    "substitute",
]
