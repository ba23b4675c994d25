"""What the c3f env conventions (see :mod:`c3f.envs`) let generic code read off any env.

Examples:
    >>> from c3f.envs import make_task
    >>> from c3f.envs.conventions import env_sizes, episode_limit
    >>> task = make_task("matrix", "climbing")
    >>> env = task.make_env()
    >>> env_sizes(env)
    EnvSizes(observation_size=1, n_actions=3, n_agents=2, has_action_mask=True)
    >>> episode_limit(env, task)
    1
    >>> list(observation_entities(make_task("navigation", "2x2").make_env()))
    ['self', 'ranges', 'targets', 'teammates']
"""

from __future__ import annotations

import numbers
from typing import Any, NamedTuple

from torchrl.envs import EnvBase

__all__ = [
    "EntitySlots",
    "EnvSizes",
    "check_world_seeds",
    "env_sizes",
    "episode_limit",
    "observation_entities",
    "seed_worlds",
]


class EnvSizes(NamedTuple):
    """The sizes a shared DCG network is built from."""

    observation_size: int  #: F of ``("agents", "observation")`` ``[*B, N, F]``
    n_actions: int  #: A of the ``Categorical`` ``("agents", "action")``
    n_agents: int  #: N, the agent slots
    has_action_mask: bool  #: whether ``("agents", "action_mask")`` is observed


def env_sizes(env: EnvBase) -> EnvSizes:
    """:class:`EnvSizes` from the env's specs."""
    obs_spec = env.full_observation_spec
    n_agents, obs_size = obs_spec["agents", "observation"].shape[-2:]
    n_actions = env.full_action_spec["agents", "action"].space.n
    has_mask = ("agents", "action_mask") in obs_spec.keys(True)
    return EnvSizes(int(obs_size), int(n_actions), int(n_agents), has_mask)


def episode_limit(env: EnvBase, task: Any = None) -> int | None:
    """The episode length bound: the first int ``max_steps`` / ``episode_limit`` >= 1 found on the
    task's config, the env, the env's ``config`` or ``scenario``; None if there is none."""
    for holder in (
        getattr(task, "config", None),
        env,
        getattr(env, "config", None),
        getattr(env, "scenario", None),
    ):
        for name in ("max_steps", "episode_limit"):
            value = getattr(holder, name, None)
            if isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= 1:
                return int(value)
    return None


class EntitySlots(NamedTuple):
    """A run of equal-sized entity blocks in every agent's observation vector: the tokens of an
    entity-based network (UPDeT). An env family describes its observation as ``{kind: EntitySlots}``
    (``observation_entities()`` on its TorchRL env); kind ``"self"`` (one block) is the agent itself.

    Examples:
        >>> slots = EntitySlots(start=10, count=3, size=4, presence=0)
        >>> [slice(slots.start + i * slots.size, slots.start + (i + 1) * slots.size) for i in range(2)]
        [slice(10, 14, None), slice(14, 18, None)]
    """

    start: int  #: index of the first block's first feature
    count: int  #: number of blocks (entities of this kind)
    size: int  #: features per block
    #: the feature (index within a block) that is 0 when the entity is absent or unseen, > 0 when it
    #: is there; None: always there
    presence: int | None = None
    #: the entities' own actions: entity ``i``'s is action ``first_action + i`` (SMAC's "attack
    #: enemy i"); None: the kind has none
    first_action: int | None = None


def observation_entities(env: EnvBase) -> dict[str, EntitySlots]:
    """The env's ``{kind: EntitySlots}`` observation description (``observation_entities()`` of the
    env or, under transforms, of its base env).

    Raises:
        ValueError: the env describes no entities.
    """
    for holder in (env, getattr(env, "base_env", None)):
        describe = getattr(holder, "observation_entities", None)
        if callable(describe):
            return dict(describe())
    raise ValueError(
        f"env={type(env).__name__} has no observation_entities(); expected an env family that describes "
        "its observation as entity blocks (navigation, skirmish)"
    )


def check_world_seeds(seeds: Any, worlds: int) -> list[int]:
    """``seeds`` as a list of ``worlds`` ints (one per world of a batched env), or a ``ValueError``
    naming it."""
    ok = isinstance(seeds, (list, tuple)) and len(seeds) == worlds
    ok = ok and all(isinstance(s, numbers.Integral) and not isinstance(s, bool) for s in seeds)
    if not ok:
        raise ValueError(f"seeds={seeds!r}; expected a list of {worlds} ints, one per world")
    return [int(s) for s in seeds]


def seed_worlds(env: EnvBase, seeds: list[int]) -> None:
    """Seeds world ``b`` of the batched c3f ``env`` (a transformed one too) with ``seeds[b]``,
    as ``set_seed(s)`` seeds it with ``s + b``: so that one env can hold the worlds of several
    runs (:class:`c3f.meta.PopulationTrainer`). Takes effect from the next reset.

    Raises:
        ValueError: ``env`` has no per-world seeding (``set_world_seeds``), or ``seeds`` is no list
            of one int per world.
    """
    base = getattr(env, "base_env", env)
    if not callable(getattr(base, "set_world_seeds", None)):
        raise ValueError(
            f"env is a {type(base).__name__}, which cannot seed its worlds one by one; expected a c3f "
            "env (navigation, skirmish, matrix) or one with set_world_seeds(seeds)"
        )
    base.set_world_seeds(check_world_seeds(seeds, base.batch_size.numel()))  # [] has one world
