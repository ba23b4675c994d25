"""TorchRL front-end of the navigation env: converts :class:`NavigationCore` arrays to tensordicts."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from c3f.envs.navigation.config import TYPE_NAMES, NavigationConfig
from c3f.envs.navigation.core import NavigationCore, StepResult

__all__ = ["NavigationEnv"]

#: Root entries that carry per-episode metrics (int64, ``[*B, 1]``).
METRIC_KEYS = ("collisions", "episode_collisions", "targets_covered", "episode_crashes")
#: Reset-option entries read from the tensordict passed to ``reset``.
RESET_OPTION_KEYS = ("target_positions", "robot_positions", "robot_headings")


class NavigationEnv(EnvBase):
    """Heterogeneous multi-robot navigation (paper Section IV-A) as a batched TorchRL env.

    ``B`` independent pymunk worlds (``batch_size=[B]``, or unbatched ``[]``) of one task; robot
    slots are fixed (``N = config.n_robots``) and follow :mod:`c3f.envs`' conventions. See
    :mod:`c3f.envs.navigation.core` for the dynamics and
    :meth:`~c3f.envs.navigation.config.NavigationConfig.observation_layout` for the observation.

    Entries (``*B`` = batch size, ``F = config.obs_dim``, ``S = config.state_dim``, ``A = 5``):

    * ``("agents", "observation")`` float32 ``[*B, N, F]``; zeros for an empty slot.
    * ``("agents", "action_mask")`` bool ``[*B, N, A]``: all True for a live robot, only action 0
      (no-op) for an empty slot.
    * ``("agents", "action")`` ``Categorical(A)`` ``[*B, N]``: 0 stop, 1 north, 2 south, 3 west,
      4 east (a heading command; a small controller drives the wheels). An empty slot must take
      0; a masked, out-of-range or wrongly shaped action raises ``ValueError``. For random
      rollouts, append ``torchrl.envs.ActionMask(("agents", "action"), ("agents", "action_mask"))``
      so that ``rand_action`` respects the mask.
    * ``("agents", "alive")`` bool ``[*B, N]``; ``("agents", "robot_type")`` int64 ``[*B, N]``
      (index into :data:`~c3f.envs.navigation.config.TYPE_NAMES`: 0 TurtleBot3, 1 e-puck).
    * ``("agents", "adjacency")`` bool ``[*B, N, N]``: live robots within ``comm_radius``;
      symmetric, False on the diagonal.
    * ``("agents", "crashed")`` bool ``[*B, N]``: the slot's robot crashed at this step (its
      substitute, if any, already fills the slot, at rest at the slot's start pose: a policy
      should reset that slot's memory).
    * ``"state"`` float32 ``[*B, S]`` (see ``config.state_layout()``).
    * ``"potential"`` float32 ``[*B, 1]``: ``Phi(s)`` of the state, the distance part of the
      reward at this state (:attr:`~c3f.envs.navigation.core.NavigationCore.potential`), for
      potential-based shaping.
    * ``"reward"`` float32 ``[*B, 1]``: the team reward of eq. (6) per step,
      ``(R0 - sum_j min_i dist(i, j) - lambda * N_col) / N_max``, so an episode of ``N_max``
      steps returns ``R`` of eq. (6). Distances in ``config.distance_unit`` (cm by default).
    * ``"done"``, ``"terminated"``, ``"truncated"`` bool ``[*B, 1]``: ``truncated`` after
      ``max_steps`` steps, ``terminated`` when no robot is left.
    * Metrics, int64 ``[*B, 1]``: ``"collisions"`` (``N_col`` of this step),
      ``"episode_collisions"``, ``"targets_covered"`` (targets a robot came within
      ``cover_radius`` of so far this episode) and ``"episode_crashes"``.

    One env step is ``config.control_period`` seconds (1 s by default) of ``config.substeps``
    pymunk steps (4 by default).

    Reset options: ``reset`` reads optional ``"target_positions"`` ``[*B, T, 2]``,
    ``"robot_positions"`` ``[*B, N, 2]`` and ``"robot_headings"`` ``[*B, N]`` (m, rad) from the
    input tensordict (the rows of the envs being reset are used).

    Seeding: env ``b`` of the batch draws from its own generator seeded with ``seed + b``; so a
    batch of ``B`` seeded ``s`` equals ``B`` single envs seeded ``s, ..., s + B - 1``.

    Args:
        config: the task (e.g. ``c3f.envs.navigation.tasks.TASKS["IV"]``).

    Keyword Args:
        batch_size: ``[B]`` (or an int), or ``None``/``[]`` for one unbatched world.
        seed: initial seed (``None``: fresh OS entropy until :meth:`set_seed` is called).
        device: device of the output tensors (the simulation runs on the CPU).

    Examples:
        >>> import torch
        >>> from c3f.envs.navigation import NavigationEnv
        >>> from c3f.envs.navigation.tasks import TASKS
        >>> env = NavigationEnv(TASKS["IV"], batch_size=[4], seed=0)
        >>> td = env.reset()
        >>> td["agents", "observation"].shape, td["agents", "robot_type"][0].tolist()
        (torch.Size([4, 5, 83]), [0, 0, 0, 0, 1])
        >>> td["agents", "action"] = torch.zeros(4, 5, dtype=torch.long)
        >>> env.step(td)["next", "collisions"].squeeze(-1).tolist()
        [0, 0, 0, 0]
    """

    group = "agents"

    def __init__(
        self,
        config: NavigationConfig,
        *,
        batch_size: Sequence[int] | int | None = None,
        seed: int | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        batch_size = torch.Size(batch_size or ())
        if len(batch_size) > 1 or batch_size.numel() < 1:
            raise ValueError(f"batch_size={list(batch_size)} is invalid; expected [] or [B] with B >= 1")
        super().__init__(device=device, batch_size=batch_size)
        self.config = config
        self.core = NavigationCore(config, num_envs=batch_size.numel(), seed=seed)
        self.n_agents, self.n_actions = config.n_robots, config.n_actions
        self._make_spec()

    # -- specs -----------------------------------------------------------------------------------
    def _make_spec(self) -> None:
        b, n, a, dev = self.batch_size, self.n_agents, self.n_actions, self.device
        cfg = self.config

        def flag(*shape: int) -> Categorical:
            return Categorical(2, (*b, *shape), dtype=torch.bool, device=dev)

        def count() -> Unbounded:
            return Unbounded((*b, 1), dtype=torch.int64, device=dev)

        self.observation_spec = Composite(
            {
                self.group: Composite(
                    observation=Unbounded((*b, n, cfg.obs_dim), device=dev),
                    action_mask=flag(n, a),
                    alive=flag(n),
                    robot_type=Categorical(len(TYPE_NAMES), (*b, n), dtype=torch.int64, device=dev),
                    adjacency=flag(n, n),
                    crashed=flag(n),
                    shape=(*b, n),
                ),
                "state": Unbounded((*b, cfg.state_dim), device=dev),
                "potential": Unbounded((*b, 1), device=dev),
                **{key: count() for key in METRIC_KEYS},
            },
            shape=b,
        )
        self.action_spec = Composite(
            {self.group: Composite(action=Categorical(a, (*b, n), device=dev), shape=(*b, n))},
            shape=b,
        )
        self.reward_spec = Composite(reward=Unbounded((*b, 1), device=dev), shape=b)
        self.done_spec = Composite({k: flag(1) for k in ("done", "terminated", "truncated")}, shape=b)

    # -- conversion ------------------------------------------------------------------------------
    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        """A core array ``[B_core, ...]`` as a tensor of shape ``[*batch_size, ...]``."""
        t = torch.from_numpy(x)
        if not self.batch_size:
            t = t[0]
        return t if self.device is None or self.device.type == "cpu" else t.to(self.device)

    def _output(self, result: StepResult | None) -> TensorDict:
        core, b, n = self.core, self.batch_size, self.n_agents
        if result is None:
            crashed = np.zeros((core.num_envs, n), dtype=bool)
            collisions = np.zeros(core.num_envs, dtype=np.int64)
        else:
            crashed, collisions = result.crashed, result.collisions
        terminated = ~core.alive.any(axis=1)
        truncated = core.steps >= self.config.max_steps
        out = {
            self.group: TensorDict(
                {
                    "observation": self._tensor(core.observation),
                    "action_mask": self._tensor(core.action_mask),
                    # Copies: the core updates these arrays in place.
                    "alive": self._tensor(core.alive.copy()),
                    "robot_type": self._tensor(core.types.copy()),
                    "adjacency": self._tensor(core.adjacency),
                    "crashed": self._tensor(crashed),
                },
                batch_size=(*b, n),
                device=self.device,
            ),
            "state": self._tensor(core.state),
            "potential": self._tensor(core.potential.astype(np.float32)[:, None]),
            "collisions": self._tensor(collisions[:, None]),
            "episode_collisions": self._tensor(core.episode_collisions[:, None].copy()),
            "targets_covered": self._tensor(core.covered.sum(axis=1, keepdims=True)),
            "episode_crashes": self._tensor(core.episode_crashes[:, None].copy()),
            "terminated": self._tensor(terminated[:, None]),
            "truncated": self._tensor(truncated[:, None]),
            "done": self._tensor((terminated | truncated)[:, None]),
        }
        if result is not None:
            out["reward"] = self._tensor(result.reward.astype(np.float32)[:, None])
        return TensorDict(out, batch_size=b, device=self.device)

    # -- EnvBase hooks ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        nb = self.core.num_envs
        ids = np.arange(nb)
        options = {}
        if tensordict is not None:
            reset = tensordict.get("_reset", None)
            if reset is not None:
                ids = np.flatnonzero(reset.reshape(nb, -1).any(-1).cpu().numpy())
            for key in RESET_OPTION_KEYS:
                value = tensordict.get(key, None)
                if value is not None:
                    value = torch.as_tensor(value).detach().cpu().double().numpy()
                    expected_lead = tuple(self.batch_size)
                    if value.shape[: len(expected_lead)] != expected_lead:
                        raise ValueError(
                            f"reset option {key!r} has shape {value.shape}; expected leading dims "
                            f"{expected_lead} (the batch size)"
                        )
                    options[key] = value.reshape(nb, *value.shape[len(expected_lead) :])[ids]
        self.core.reset(ids, options)
        return self._output(None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = (self.group, "action")
        action = tensordict.get(key, None)
        expected = (*self.batch_size, self.n_agents)
        if action is None:
            raise ValueError(
                f"the input has no {key} entry; expected integer actions of shape {expected} (robot slots)"
            )
        name = repr(key)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"{name} has shape {tuple(action.shape)}; expected {expected} (batch, robot slots)"
            )
        if action.dtype.is_floating_point or action.dtype.is_complex or action.dtype == torch.bool:
            raise ValueError(
                f"{name} has dtype {action.dtype}; expected integer action indices (torch.int64)"
            )
        actions = action.detach().cpu().numpy().reshape(self.core.num_envs, self.n_agents)
        return self._output(self.core.step(actions, name=name))

    def _set_seed(self, seed: int | None) -> None:
        self.core.seed(seed)

    def set_world_seeds(self, seeds: list[int]) -> None:
        """Seeds world ``b`` with ``seeds[b]`` (see :func:`c3f.envs.conventions.seed_worlds`)."""
        self.core.seed(list(seeds))

    # -- pictures --------------------------------------------------------------------------------
    def observation_entities(self) -> dict:
        """The observation as entity blocks: :meth:`NavigationConfig.observation_entities`."""
        return self.config.observation_entities()

    def render(self, env_index: int = 0) -> np.ndarray:
        """An ``[H, W, 3]`` uint8 picture of world ``env_index`` (no display needed).

        Args:
            env_index: which world of the batch.

        Examples:
            >>> from c3f.envs.navigation.tasks import TASKS
            >>> NavigationEnv(TASKS["I"], seed=0).render().shape
            (480, 480, 3)
        """
        from c3f.envs.navigation.plotting import render_frame

        return render_frame(self.core, env_index)
