"""PettingZoo front-end of the skirmish battles: :class:`SkirmishParallelEnv`, one battle over the core."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from c3f.envs.skirmish.core import SkirmishCore
from c3f.envs.skirmish.scenario import SkirmishScenario

__all__ = ["SkirmishParallelEnv"]


class SkirmishParallelEnv(ParallelEnv):
    """One skirmish battle as a PettingZoo ``ParallelEnv`` (same rules and layouts as :class:`~c3f.envs.skirmish.torchrl_env.SkirmishEnv`).

    ``possible_agents`` are ``"agent_0" ... "agent_{n-1}"``, the scenario's ``n`` allies (padded slots,
    which only widen the observation layout, are absent units and never join). Observations are dicts ``{"observation": float32 [F], "action_mask": int8 [A]}`` (the
    mask format PettingZoo's tests and TorchRL's ``PettingZooWrapper`` read); all agents share the
    team reward. An agent that dies reports ``terminated=True`` that step and then leaves
    ``agents``; a win, a defeat or a draw terminates everybody, the episode limit truncates
    everybody. Infos carry the episode metrics ``"win"``, ``"ally_hp_loss"`` and ``"enemy_hp_loss"``;
    the last step's infos carry them for every agent of the episode, those that died earlier too.
    With TorchRL, wrap it as ``PettingZooWrapper(env, use_mask=True, done_on_any=False)``.

    Args:
        scenario: a :class:`~c3f.envs.skirmish.scenario.SkirmishScenario` or a SMAC-style name.

    Keyword Args:
        max_allies: allied slots (default: the scenario's allies).
        max_enemies: enemy slots (default: the scenario's enemies).
        render_mode: ``None`` or ``"rgb_array"``.
        invalid_action: ``"raise"`` (default) raises ``ValueError`` on an action the mask forbids;
            ``"stop"`` turns it into stop (no-op for a dead unit), as smaclite does.
        seed: initial seed; :meth:`reset` with a seed re-seeds.
        device: torch device of the core.

    Examples:
        >>> env = SkirmishParallelEnv("2s3z_vs_2s3z")
        >>> obs, infos = env.reset(seed=0)
        >>> obs["agent_0"]["observation"].shape, obs["agent_0"]["action_mask"].tolist()
        ((80,), [0, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0])
        >>> obs, rewards, terms, truncs, infos = env.step({a: 1 for a in env.agents})
        >>> rewards["agent_0"], terms["agent_0"], len(env.agents)
        (0.0, False, 5)
    """

    metadata = {"name": "c3f_skirmish_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        scenario: SkirmishScenario | str,
        *,
        max_allies: int | None = None,
        max_enemies: int | None = None,
        render_mode: str | None = None,
        invalid_action: str = "raise",
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        if isinstance(scenario, str):
            scenario = SkirmishScenario.from_name(scenario)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; expected None or 'rgb_array'")
        if invalid_action not in ("raise", "stop"):
            raise ValueError(f"invalid_action={invalid_action!r}; expected 'raise' or 'stop'")
        self.core = SkirmishCore(
            scenario, batch_size=1, max_allies=max_allies, max_enemies=max_enemies, device=device, seed=seed
        )
        self.scenario = scenario
        self.render_mode = render_mode
        self.invalid_action = invalid_action
        core = self.core
        self.possible_agents = [f"agent_{i}" for i in range(scenario.n_allies)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        # One space object per agent, returned as is on every call (PettingZoo requires identity).
        self._observation_spaces = {
            a: spaces.Dict(
                {
                    "observation": spaces.Box(-1.0, 1.0, (core.obs_size,), np.float32),
                    "action_mask": spaces.Box(0, 1, (core.n_actions,), np.int8),
                }
            )
            for a in self.possible_agents
        }
        self._action_spaces = {a: spaces.Discrete(core.n_actions) for a in self.possible_agents}
        self.state_space = spaces.Box(-1.0, 1.0, (core.state_size,), np.float32)
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> spaces.Space:
        """The observation space of ``agent`` (the same object on every call).

        Args:
            agent: a name from ``possible_agents``.

        Examples:
            >>> env = SkirmishParallelEnv("2s3z_vs_2s3z")
            >>> env.observation_space("agent_0")["observation"].shape
            (80,)
        """
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """The action space of ``agent``: ``Discrete(6 + M)`` (the same object on every call).

        Args:
            agent: a name from ``possible_agents``.

        Examples:
            >>> SkirmishParallelEnv("2s3z_vs_2s4z").action_space("agent_4")
            Discrete(12)
        """
        return self._action_spaces[agent]

    def _observations(self, agents: list[str]) -> dict[str, dict[str, np.ndarray]]:
        obs = self.core.observation[0].cpu().numpy()
        mask = self.core.action_mask[0].cpu().numpy().astype(np.int8)
        return {a: {"observation": obs[self._index[a]], "action_mask": mask[self._index[a]]} for a in agents}

    def _metrics(self, won: bool) -> dict[str, Any]:
        core = self.core
        return {
            "win": won,
            "ally_hp_loss": float(core.ally_hp_loss[0].clamp(0.0, 1.0)),
            "enemy_hp_loss": float(core.enemy_hp_loss[0].clamp(0.0, 1.0)),
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Starts a new battle; returns observations and infos of every possible agent.

        Args:
            seed: re-seeds the battle's generator first (then each reset draws new spawn jitter).
            options: unused.

        Examples:
            >>> env = SkirmishParallelEnv("2s3z_vs_2s3z")
            >>> obs, infos = env.reset(seed=1)
            >>> env.agents == env.possible_agents, infos["agent_0"]["win"]
            (True, False)
        """
        if seed is not None:
            self.core.seed(int(seed))
        self.core.reset()
        self.agents = list(self.possible_agents)
        info = self._metrics(False)
        return self._observations(self.possible_agents), {a: dict(info) for a in self.possible_agents}

    def step(self, actions: dict[str, Any]):
        """Advances the battle by one step (0.357 s).

        Args:
            actions: agent name -> action index, for every live agent (entries for agents that have
                already left are ignored, as TorchRL's ``PettingZooWrapper`` sends them).

        Examples:
            >>> env = SkirmishParallelEnv("2s3z_vs_2s3z")
            >>> _ = env.reset(seed=0)
            >>> env.step({a: 6 for a in env.agents})  # enemy 0 is out of range at the start
            Traceback (most recent call last):
            ...
            ValueError: actions['agent_0']=6 is not available; expected one of [1, 2, 3, 4, 5]
        """
        if not isinstance(actions, dict):
            raise ValueError(f"actions={actions!r}; expected a dict from agent names to action indices")
        acting = list(self.agents)
        unknown = sorted(set(actions) - set(self.possible_agents), key=str)
        missing = sorted(set(acting) - set(actions))
        if unknown or missing:
            raise ValueError(
                f"actions has agents {sorted(actions, key=str)}; expected every live agent {acting} "
                f"(unknown: {unknown}, missing: {missing})"
            )
        core = self.core
        chosen = torch.zeros(1, core.n_allies, dtype=torch.long)  # no-op for the dead and absent
        mask = core.action_mask[0].cpu()
        for agent in acting:  # actions for agents that are already gone are ignored
            action = actions[agent]
            if isinstance(action, bool) or not isinstance(action, int | np.integer):
                raise ValueError(f"actions[{agent!r}]={action!r}; expected an int in [0, {core.n_actions})")
            i, a = self._index[agent], int(action)
            if not 0 <= a < core.n_actions:
                raise ValueError(
                    f"actions[{agent!r}]={a} is out of range; expected an int in [0, {core.n_actions})"
                )
            if self.invalid_action == "raise" and not mask[i, a]:
                raise ValueError(
                    f"actions[{agent!r}]={a} is not available; expected one of {mask[i].nonzero().squeeze(-1).tolist()}"
                )
            chosen[0, i] = a
        out = core.step(chosen.to(core.device), strict=self.invalid_action == "raise", name="actions")
        reward = float(out["reward"][0])
        terminated, truncated = bool(out["terminated"][0]), bool(out["truncated"][0])
        alive = core.alive[0].cpu().tolist()
        terminations = {a: terminated or not alive[self._index[a]] for a in acting}
        truncations = {a: truncated and not terminations[a] for a in acting}
        info = self._metrics(bool(out["won"][0]))
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        # The episode's last infos go to every agent of the episode, the dead too: the metrics
        # (win, HP losses) are the team's, and a caller reads them off any agent it knows.
        informed = acting if self.agents else self.possible_agents
        return (
            self._observations(acting),
            dict.fromkeys(acting, reward),
            terminations,
            truncations,
            {a: dict(info) for a in informed},
        )

    def state(self) -> np.ndarray:
        """The global state ``[S]`` (float32).

        Examples:
            >>> env = SkirmishParallelEnv("2s3z_vs_2s3z")
            >>> _ = env.reset()
            >>> env.state().shape
            (120,)
        """
        return self.core.state[0].cpu().numpy()

    def render(self) -> np.ndarray | None:
        """An RGB picture of the battle if ``render_mode == "rgb_array"``, else None.

        Examples:
            >>> env = SkirmishParallelEnv("2s3z_vs_2s3z", render_mode="rgb_array")
            >>> _ = env.reset()
            >>> env.render().shape
            (512, 512, 3)
        """
        if self.render_mode != "rgb_array":
            return None
        from c3f.envs.skirmish.render import render_battle

        return render_battle(self.core, 0)

    def close(self) -> None:
        """Nothing to release.

        Examples:
            >>> SkirmishParallelEnv("2s3z_vs_2s3z").close()
        """
