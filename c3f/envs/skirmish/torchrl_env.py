"""TorchRL front-end of the skirmish battles: :class:`SkirmishEnv`, a thin ``EnvBase`` over the core."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from c3f.envs.skirmish.core import SkirmishCore
from c3f.envs.skirmish.scenario import SkirmishScenario

__all__ = ["SkirmishEnv"]


class SkirmishEnv(EnvBase):
    """SMAC-like skirmish battles (stalkers and zealots vs the built-in AI) as a batched TorchRL env.

    Follows c3f's env conventions (:mod:`c3f.envs`); all rules are in
    :class:`~c3f.envs.skirmish.core.SkirmishCore`, whose docstring gives the observation, state and
    action layouts. One step is 0.357 s of game time (SMAC's 8 game loops).

    Keys (``*B`` = ``batch_size``, ``N`` allied slots, ``M`` enemy slots, ``A = 6 + M`` actions):

    * ``("agents", "observation")`` float32 ``[*B, N, F]`` (F = 80 for 5 v 5), ``("agents",
      "action_mask")`` bool ``[*B, N, A]``, ``("agents", "action")`` ``Categorical(A)`` ``[*B, N]``;
    * ``("agents", "alive")`` bool ``[*B, N]``; ``("agents", "robot_type")`` int64 ``[*B, N]``: unit
      type of the slot (0 stalker, 1 zealot; -1 for padded, absent slots);
      ``("agents", "adjacency")`` bool ``[*B, N, N]``: both allies alive and less than 9 apart
      (the communication graph; symmetric, False on the diagonal);
    * ``"state"`` float32 ``[*B, S]`` (S = 120 for 5 v 5);
    * ``"reward"`` ``[*B, 1]``: SMAC's ``reward_only_positive=False`` team reward,
      ``dealt + 10 kills - 0.5 (taken + 10 deaths)``, +200 on a win, over ``max_reward / 20``;
    * ``"done"``, ``"terminated"`` (a win, a defeat or a draw), ``"truncated"`` (the episode limit)
      bool ``[*B, 1]``;
    * metrics, read them at the last step of an episode: ``"win"`` bool ``[*B, 1]`` (True at the step
      the battle is won), ``"ally_hp_loss"`` and ``"enemy_hp_loss"`` float ``[*B, 1]`` in [0, 1]: the
      fraction of the team's total hit points and shields that is missing (dead units count fully;
      ``ally_hp_loss`` is the paper's "alliance loss").

    Args:
        scenario: a :class:`~c3f.envs.skirmish.scenario.SkirmishScenario` or a SMAC-style name such
            as ``"2s3z_vs_2s3z"``.

    Keyword Args:
        batch_size: ``[B]`` independent battles (default: unbatched); at most one dimension.
        device: torch device of the env and its battles.
        max_allies: allied slots ``N`` (default: the scenario's allies); padding makes scenarios with
            different team sizes share the observation/state/action layout.
        max_enemies: enemy slots ``M`` (default: the scenario's enemies).
        seed: initial seed (battle ``b`` uses ``seed + b``); :meth:`set_seed` re-seeds.
        compile_core: the core's ``compile`` (``True``: one compiled graph per battle step;
            ``"aot"``: that step built ahead of time, faster at small batches; see
            :class:`~c3f.envs.skirmish.core.SkirmishCore`). Not TorchRL's own ``compile=`` of
            every env, which compiles ``step_and_maybe_reset`` as a whole and breaks the graph at
            the action checks (measured: 7 env-steps/s at B = 1, against 275 eager).

    Examples:
        >>> import torch
        >>> env = SkirmishEnv("2s3z_vs_2s3z", batch_size=[4])
        >>> td = env.reset()
        >>> td["agents", "observation"].shape, td["state"].shape, td["agents", "action_mask"].shape
        (torch.Size([4, 5, 80]), torch.Size([4, 120]), torch.Size([4, 5, 11]))
        >>> td = env.rand_step(td)
        >>> td["next", "reward"].shape, td["next", "done"].any().item()
        (torch.Size([4, 1]), False)
    """

    group = "agents"

    def __init__(
        self,
        scenario: SkirmishScenario | str,
        *,
        batch_size: Sequence[int] | int | None = None,
        device: torch.device | str | None = None,
        max_allies: int | None = None,
        max_enemies: int | None = None,
        seed: int = 0,
        compile_core: bool | Literal["aot"] = False,
    ) -> None:
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = torch.Size(batch_size or ())
        if len(batch_size) > 1:
            raise ValueError(f"batch_size={list(batch_size)}; expected [] or [B] (one batch dimension)")
        if not (isinstance(compile_core, bool) or compile_core == "aot"):
            raise ValueError(f"compile_core={compile_core!r}; expected a bool or 'aot'")
        super().__init__(device=device, batch_size=batch_size)
        if isinstance(scenario, str):
            scenario = SkirmishScenario.from_name(scenario)
        self.core = SkirmishCore(
            scenario,
            batch_size=batch_size.numel(),
            max_allies=max_allies,
            max_enemies=max_enemies,
            device=self.device if self.device is not None else "cpu",
            seed=seed,
            compile=compile_core,
        )
        self.scenario = scenario
        self.n_agents, self.n_actions = self.core.n_allies, self.core.n_actions
        self._robot_type = self.core.ally_types().expand(*batch_size, self.n_agents).contiguous()
        self._make_specs()

    def _make_specs(self) -> None:
        b, n, a, dev = self.batch_size, self.n_agents, self.n_actions, self.device
        core = self.core

        def flag(*shape: int) -> Categorical:
            return Categorical(2, (*b, *shape), dtype=torch.bool, device=dev)

        self.observation_spec = Composite(
            {
                self.group: Composite(
                    observation=Unbounded((*b, n, core.obs_size), device=dev),
                    action_mask=flag(n, a),
                    alive=flag(n),
                    robot_type=Bounded(-1, core.n_types - 1, (*b, n), dtype=torch.int64, device=dev),
                    adjacency=flag(n, n),
                    shape=(*b, n),
                ),
                "state": Unbounded((*b, core.state_size), device=dev),
                "win": flag(1),
                "ally_hp_loss": Bounded(0.0, 1.0, (*b, 1), device=dev),
                "enemy_hp_loss": Bounded(0.0, 1.0, (*b, 1), device=dev),
            },
            shape=b,
        )
        self.action_spec = Composite(
            {self.group: Composite(action=Categorical(a, (*b, n), device=dev), shape=(*b, n))}, shape=b
        )
        self.reward_spec = Composite(reward=Unbounded((*b, 1), device=dev), shape=b)
        self.done_spec = Composite({k: flag(1) for k in ("done", "terminated", "truncated")}, shape=b)

    def _shaped(self, t: torch.Tensor) -> torch.Tensor:
        return t.reshape(*self.batch_size, *t.shape[1:])

    def _output(self, terminated: torch.Tensor, truncated: torch.Tensor, won: torch.Tensor) -> TensorDict:
        core, b = self.core, self.batch_size
        col = self._shaped
        return TensorDict(
            {
                self.group: TensorDict(
                    observation=col(core.observation),
                    action_mask=col(core.action_mask),
                    alive=col(core.alive),
                    robot_type=self._robot_type.clone(),
                    adjacency=col(core.adjacency),
                    batch_size=(*b, self.n_agents),
                ),
                "state": col(core.state),
                "win": col(won.unsqueeze(-1)),
                "ally_hp_loss": col(core.ally_hp_loss.clamp(0.0, 1.0).unsqueeze(-1)),
                "enemy_hp_loss": col(core.enemy_hp_loss.clamp(0.0, 1.0).unsqueeze(-1)),
                "done": col((terminated | truncated).unsqueeze(-1)),
                "terminated": col(terminated.unsqueeze(-1)),
                "truncated": col(truncated.unsqueeze(-1)),
            },
            batch_size=b,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is not None:
            mask = mask.reshape(-1).to(device=self.core.device, dtype=torch.bool)
        self.core.reset(mask)
        core = self.core
        return self._output(core.terminated.clone(), core.truncated.clone(), torch.zeros_like(core.won))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = (self.group, "action")
        action = tensordict.get(key, None)
        expected = (*self.batch_size, self.n_agents)
        if action is None:
            raise ValueError(
                f"the input has no {key} entry; expected integer actions of shape {expected} (allied slots)"
            )
        if tuple(action.shape) != expected:
            raise ValueError(
                f"{key} has shape {tuple(action.shape)}; expected {expected} (batch, allied slots)"
            )
        out = self.core.step(action.reshape(self.core.batch_size, self.n_agents), name=str(key))
        td = self._output(out["terminated"], out["truncated"], out["won"])
        td.set("reward", self._shaped(out["reward"].unsqueeze(-1)))
        return td

    def _set_seed(self, seed: int | None) -> None:
        # None keeps the current generators (no global RNG is touched).
        if seed is not None:
            self.core.seed(int(seed))

    def set_world_seeds(self, seeds: list[int]) -> None:
        """Seeds world ``b`` with ``seeds[b]`` (see :func:`c3f.envs.conventions.seed_worlds`)."""
        self.core.seed(list(seeds))

    def rand_action(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        """Writes uniformly random *available* actions (from ``("agents", "action_mask")``).

        Args:
            tensordict: where to read the mask and write the action; default: a new one, with the
                env's current masks.

        Examples:
            >>> env = SkirmishEnv("2s3z_vs_2s3z", batch_size=[2])
            >>> td = env.rand_action(env.reset())
            >>> td["agents", "action_mask"].gather(-1, td["agents", "action"].unsqueeze(-1)).all().item()
            True
        """
        if tensordict is None:
            tensordict = TensorDict(batch_size=self.batch_size, device=self.device)
        mask = tensordict.get((self.group, "action_mask"), None)
        if mask is None:
            mask = self._shaped(self.core.action_mask)
        spec = self.full_action_spec[self.group, "action"].clone()
        spec.update_mask(mask)
        tensordict.set((self.group, "action"), spec.rand())
        return tensordict

    def observation_entities(self) -> dict:
        """The observation as entity blocks: :meth:`SkirmishCore.observation_entities`."""
        return self.core.observation_entities()

    def render(self, index: int = 0, **kwargs) -> np.ndarray:
        """An RGB picture ``[H, W, 3]`` uint8 of battle ``index`` (see :func:`~c3f.envs.skirmish.render.render_battle`).

        Args:
            index: which battle of the batch (0 for an unbatched env).
            **kwargs: passed to :func:`~c3f.envs.skirmish.render.render_battle`.

        Examples:
            >>> SkirmishEnv("2s3z_vs_2s3z").render(pixels_per_unit=4).shape
            (128, 128, 3)
        """
        from c3f.envs.skirmish.render import render_battle

        return render_battle(self.core, index, **kwargs)
