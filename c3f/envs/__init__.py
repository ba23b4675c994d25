"""c3f environments and the task registry they share.

Env conventions (every c3f TorchRL env follows them, so policies, losses and the meta-learner
work across families):

* ``batch_size=[B]`` (or unbatched ``[]``); one agent group ``"agents"`` with fixed slots ``N``.
* ``("agents", "observation")``: float32 ``[*B, N, F]``, one fixed ``F`` for every team composition
  of a family, so one shared network serves all of its sub-tasks.
* ``("agents", "action_mask")``: bool ``[*B, N, A]``; ``("agents", "action")``: ``Categorical(A)`` ``[*B, N]``.
* ``"state"``: float32 ``[*B, S]``, the global state for centralised training.
* ``"reward"``: the team reward ``[*B, 1]``; ``"done"``/``"terminated"``/``"truncated"``: bool ``[*B, 1]``.
  A time limit sets ``truncated`` (not terminal); only real episode ends set ``terminated``.
* Optional, for envs whose team changes or whose communication graph is dynamic:
  ``("agents", "alive")`` bool ``[*B, N]``, ``("agents", "robot_type")`` int64 ``[*B, N]`` and
  ``("agents", "adjacency")`` bool ``[*B, N, N]`` (symmetric, False on the diagonal), from which
  :func:`c3f.modules.edge_mask_from_adjacency` builds a ``CoordinationGraph`` edge mask.

Tasks and task sequences come from :func:`make_task` and :func:`task_sequence`.
"""

from c3f.envs.registry import FAMILIES, Task, TaskSequence, families, make_task, task_sequence, tasks

__all__ = ["FAMILIES", "Task", "TaskSequence", "families", "make_task", "task_sequence", "tasks"]
