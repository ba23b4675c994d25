"""PettingZoo front-end of the navigation env: converts one :class:`NavigationCore` world to dicts."""

from __future__ import annotations

from collections.abc import Mapping
from numbers import Integral
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from c3f.envs.navigation.config import NavigationConfig
from c3f.envs.navigation.core import NavigationCore

__all__ = ["NavigationParallelEnv"]

_RESET_OPTION_KEYS = ("target_positions", "robot_positions", "robot_headings")


class NavigationParallelEnv(ParallelEnv):
    """One navigation world as a PettingZoo ``ParallelEnv`` (same core as ``NavigationEnv``).

    Agent ids are ``"robot_<k>"``: ``robot_0 .. robot_<N-1>`` are the robots in slots ``0 .. N-1``
    at the start of every episode; the others are spares, handed out in order (``robot_<N>`` to the
    episode's first substitute, ``robot_<N+1>`` to the second, ...; within a step, in slot order).
    When a robot crashes, its id reports ``terminated=True`` and leaves ``agents``; a substitute
    appears under a fresh spare id in all five dicts of the same step (its reward for that step is
    0). ``possible_agents`` holds ``N + max_substitutions`` ids; ``infos[agent]["slot"]`` tells
    which slot an id fills.

    Observations are dicts ``{"observation": float32 [F], "action_mask": int8 [A]}`` (the same
    vector as ``("agents", "observation")`` of the TorchRL env); every live agent gets the team
    reward of eq. (6). ``state()`` is the global state. ``infos[agent]`` holds ``slot``,
    ``robot_type`` (index into :data:`~c3f.envs.navigation.config.TYPE_NAMES`), ``crashed`` and
    the metrics ``collisions``, ``episode_collisions``, ``targets_covered`` and ``potential`` (numbers only, so
    TorchRL's ``PettingZooWrapper`` can turn them into specs).

    Actions: ``step`` needs one action for every agent in ``agents``; actions for possible agents
    that are not live (crashed robots, unused spares) are ignored, as TorchRL's
    ``PettingZooWrapper`` sends an action for every possible agent. A missing live agent, an id
    outside ``possible_agents``, a non-integer or an out-of-range action raises ``ValueError``
    (every action is allowed for a live robot, so PettingZoo's seed test, which samples unmasked
    actions, runs).

    ``reset`` returns observations and infos for every possible agent (spares: zeros, ``slot``
    -1), so that TorchRL's ``PettingZooWrapper(env, use_mask=True, done_on_any=False)`` can wrap
    it (its default ``done_on_any`` would end the episode at once, as spares count as done).
    ``reset`` options: ``"target_positions"`` ``[T, 2]``, ``"robot_positions"`` ``[N, 2]``,
    ``"robot_headings"`` ``[N]``; other keys are ignored (PettingZoo's API test passes arbitrary
    options).

    Args:
        config: the task.

    Keyword Args:
        max_substitutions: spare ids, i.e. substitutes per episode. Default: enough for the task's
            crash model (the scheduled substitutions, or ``N * max_steps`` if robots crash at random
            or on collision and are replaced). ``step`` raises ``RuntimeError`` if more are needed.
            Spares that an episode leaves unused make PettingZoo's ``parallel_api_test`` warn "No
            agents present but not all possible_agents are terminated or truncated".
        render_mode: ``None`` or ``"rgb_array"``.
        seed: initial seed (``reset(seed=...)`` re-seeds).

    Examples:
        >>> from c3f.envs.navigation.tasks import TASKS
        >>> env = NavigationParallelEnv(TASKS["I"])
        >>> obs, infos = env.reset(seed=0)
        >>> env.agents, obs["robot_0"]["observation"].shape, infos["robot_1"]["robot_type"]
        (['robot_0', 'robot_1', 'robot_2', 'robot_3', 'robot_4'], (83,), 1)
        >>> obs, rewards, terminated, truncated, infos = env.step({a: 0 for a in env.agents})
        >>> rewards["robot_0"] == rewards["robot_4"]
        True
    """

    metadata = {"name": "c3f_navigation_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        config: NavigationConfig,
        *,
        max_substitutions: int | None = None,
        render_mode: str | None = None,
        seed: int | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not supported; expected None or 'rgb_array'")
        self.config = config
        self.render_mode = render_mode
        self.core = NavigationCore(config, num_envs=1, seed=seed)
        n = config.n_robots
        if max_substitutions is None:
            max_substitutions = self._default_substitutions(config)
        if not isinstance(max_substitutions, Integral) or max_substitutions < 0:
            raise ValueError(f"max_substitutions={max_substitutions!r} is invalid; expected an int >= 0")
        self.max_substitutions = int(max_substitutions)
        self.possible_agents = [f"robot_{k}" for k in range(n + self.max_substitutions)]
        self._spaces_obs = {
            a: spaces.Dict(
                {
                    "observation": spaces.Box(-np.inf, np.inf, (config.obs_dim,), np.float32),
                    "action_mask": spaces.Box(0, 1, (config.n_actions,), np.int8),
                }
            )
            for a in self.possible_agents
        }
        self._spaces_act = {a: spaces.Discrete(config.n_actions) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (config.state_dim,), np.float32)
        self.agents: list[str] = []
        self._slot_of: dict[str, int] = {}  # live agent id -> slot
        self._n_substitutes = 0

    @staticmethod
    def _default_substitutions(config: NavigationConfig) -> int:
        if (config.crash_rate > 0 or config.crash_on_collision) and config.substitute_type is not None:
            return config.n_robots * config.max_steps
        return sum(crash.substitute is not None for crash in config.crashes)

    # PettingZoo requires the identical space object on every call: they are built once, above.
    def observation_space(self, agent: str) -> spaces.Space:
        return self._spaces_obs[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._spaces_act[agent]

    # -- conversion ------------------------------------------------------------------------------
    def _new_substitute_id(self) -> str:
        if self._n_substitutes >= self.max_substitutions:
            raise RuntimeError(
                f"a substitute needs a spare agent id but all max_substitutions={self.max_substitutions} are "
                "used this episode; construct the env with a larger max_substitutions"
            )
        self._n_substitutes += 1
        return f"robot_{self.config.n_robots + self._n_substitutes - 1}"

    def _obs(self, slot: int) -> dict[str, np.ndarray]:
        return {
            "observation": self.core.observation[0, slot].copy(),
            "action_mask": self.core.action_mask[0, slot].astype(np.int8),
        }

    def _empty_obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": np.zeros(self.config.obs_dim, dtype=np.float32),
            "action_mask": np.eye(self.config.n_actions, dtype=np.int8)[0],
        }

    def _info(self, slot: int, type_index: int, crashed: bool, collisions: int) -> dict[str, Any]:
        core = self.core
        return {
            "slot": slot,
            "robot_type": type_index,
            "crashed": crashed,
            "collisions": collisions,
            "episode_collisions": int(core.episode_collisions[0]),
            "targets_covered": int(core.covered[0].sum()),
            "potential": float(core.potential[0]),
        }

    # -- ParallelEnv API -------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None):
        """Starts an episode; returns ``(observations, infos)`` for every possible agent.

        Args:
            seed: re-seeds the world's generator if given.
            options: optional placements (see the class docstring); other keys are ignored.
        """
        if seed is not None:
            self.core.seed(seed)
        opts = {k: np.asarray(v)[None] for k, v in (options or {}).items() if k in _RESET_OPTION_KEYS}
        self.core.reset(None, opts)
        self._n_substitutes = 0
        self._slot_of = {f"robot_{s}": s for s in range(self.config.n_robots)}
        self.agents = list(self._slot_of)
        obs = {a: self._obs(s) for a, s in self._slot_of.items()}
        infos = {a: self._info(s, int(self.core.types[0, s]), False, 0) for a, s in self._slot_of.items()}
        # Spare ids get an empty-slot observation too (slot -1): TorchRL's PettingZooWrapper
        # builds its specs from the reset output of every possible agent.
        for agent in self.possible_agents[self.config.n_robots :]:
            obs[agent] = self._empty_obs()
            infos[agent] = self._info(-1, -1, False, 0)
        return obs, infos

    def step(self, actions: Mapping[str, Any]):
        """One control period; returns ``(observations, rewards, terminated, truncated, infos)``.

        Args:
            actions: agent id -> action index, for every agent in ``agents``.
        """
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions={actions!r}; expected a dict from agent ids to action indices")
        unknown = sorted(set(actions) - set(self.possible_agents), key=str)
        if unknown:
            raise ValueError(
                f"actions has ids {unknown} that are not agents of this env; expected keys of {self.agents}"
            )
        missing = sorted(set(self.agents) - set(actions))
        if missing:
            raise ValueError(
                f"actions lacks live agents {missing}; expected one action per agent in {self.agents}"
            )
        arr = np.zeros((1, self.config.n_robots), dtype=np.int64)
        for agent, slot in self._slot_of.items():
            value = actions[agent]
            a = np.asarray(value)
            if a.shape != () or a.dtype.kind not in "iu":
                raise ValueError(
                    f"actions[{agent!r}]={value!r} is not an integer; expected an int in [0, {self.config.n_actions})"
                )
            arr[0, slot] = int(a)
        before = dict(self._slot_of)
        old_types = self.core.types[0].copy()
        result = self.core.step(arr, name="actions")
        reward, n_col = float(result.reward[0]), int(result.collisions[0])
        truncated_now = bool(result.truncated[0])
        obs, rewards, terminated, truncated, infos = {}, {}, {}, {}, {}
        for agent, slot in before.items():
            crashed = bool(result.crashed[0, slot])
            # A crashed robot leaves with an empty-slot observation; the others see the new world.
            obs[agent] = self._empty_obs() if crashed else self._obs(slot)
            rewards[agent] = reward
            terminated[agent] = crashed
            truncated[agent] = truncated_now and not crashed
            infos[agent] = self._info(slot, int(old_types[slot]), crashed, n_col)
        for agent, slot in sorted(before.items(), key=lambda item: item[1]):
            if not result.crashed[0, slot]:
                continue
            del self._slot_of[agent]
            if self.core.alive[0, slot]:  # a substitute joins in the crashed robot's slot
                newcomer = self._new_substitute_id()
                self._slot_of[newcomer] = slot
                obs[newcomer] = self._obs(slot)
                rewards[newcomer] = 0.0
                terminated[newcomer] = False
                truncated[newcomer] = truncated_now
                infos[newcomer] = self._info(slot, int(self.core.types[0, slot]), False, n_col)
        self._slot_of = dict(sorted(self._slot_of.items(), key=lambda item: item[1]))
        self.agents = [] if truncated_now else list(self._slot_of)
        return obs, rewards, terminated, truncated, infos

    def state(self) -> np.ndarray:
        """The global state, float32 ``[S]`` (the TorchRL env's ``"state"``).

        Examples:
            >>> from c3f.envs.navigation.tasks import TASKS
            >>> env = NavigationParallelEnv(TASKS["I"])
            >>> _ = env.reset(seed=0)
            >>> env.state().shape == env.state_space.shape
            True
        """
        return self.core.state[0].copy()

    def render(self) -> np.ndarray | None:
        """The world as an ``[H, W, 3]`` uint8 array when ``render_mode == "rgb_array"``, else ``None``."""
        if self.render_mode != "rgb_array":
            return None
        from c3f.envs.navigation.plotting import render_frame

        return render_frame(self.core, 0)

    def close(self) -> None:
        return None
