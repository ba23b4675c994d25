"""Reference policies of the navigation env and the reference returns they score.

Four fixed policies bracket what a learner should reach on a task:

* :class:`StopPolicy`: every robot takes action 0 and stays at its start pose (the "do nothing"
  floor of a normalised score);
* :class:`RandomPolicy`: uniform over each robot's available actions;
* :class:`GreedyAssignmentPolicy`: a scripted team that matches robots to targets greedily and
  drives each robot there with axis-aligned heading commands (the reference of a normalised score);
* :class:`NearestTargetPolicy`: the same driving, but every robot heads for its own nearest target,
  whether or not a teammate heads there too -- the scripted team without coordination. What it
  scores between stop and scripted is how much of a task a team reaches with no assignment at all.

Each policy is a :class:`~tensordict.nn.TensorDictModuleBase` for the TorchRL
:class:`~c3f.envs.navigation.NavigationEnv` (any batch size ``[*B]``; it reads ``"state"`` and
``("agents", "action_mask")`` and writes ``("agents", "action")``), and maps the PettingZoo
:class:`~c3f.envs.navigation.NavigationParallelEnv`'s ``state()``, observations and infos to its
action dict with :meth:`NavigationPolicy.pettingzoo_actions`. Both front-ends go through the same
:meth:`NavigationPolicy.actions` on ``[B, S]`` states and ``[B, N, A]`` masks in slot order.

:func:`reference_returns` rolls the four out on fixed, seeded evaluation worlds.

Examples:
    >>> from c3f.envs import make_task
    >>> task = make_task("navigation", "I")
    >>> env = task.make_env(batch_size=[2], seed=0)
    >>> policy = GreedyAssignmentPolicy(task.config)
    >>> policy(env.reset())["agents", "action"].shape
    torch.Size([2, 5])
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from numbers import Integral
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import step_mdp

from c3f.envs.navigation.config import ACTION_NAMES, ROBOT_TYPES, TYPE_NAMES, NavigationConfig, clearance
from c3f.envs.navigation.tasks import TASKS
from c3f.envs.navigation.torchrl_env import NavigationEnv
from c3f.envs.registry import Task

__all__ = [
    "POLICIES",
    "GreedyAssignmentPolicy",
    "NavigationPolicy",
    "NearestTargetPolicy",
    "RandomPolicy",
    "ReferenceReturns",
    "StopPolicy",
    "greedy_assignment_actions",
    "reference_returns",
    "rollout_episode",
]

# Action indices, looked up in ACTION_NAMES ("noop", "up", "down", "left", "right"): the core
# turns 1-4 into the world-frame headings north (+y), south, west (-x), east.
STOP, NORTH, SOUTH, WEST, EAST = (ACTION_NAMES.index(a) for a in ("noop", "up", "down", "left", "right"))
#: Unit vector of each heading action, rows in action order (row 0, stop, is zero).
_ACTION_DIRECTIONS = np.zeros((len(ACTION_NAMES), 2))
_ACTION_DIRECTIONS[[NORTH, SOUTH, WEST, EAST]] = [[0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0]]
# Per-robot fields of the state's robots block (config.state_layout()).
_ROBOT_FIELDS = 1 + len(TYPE_NAMES) + 6  # alive, type one-hot, x, y, cos, sin, v, omega
_ALIVE, _TYPE, _X, _COS = 0, 1, 1 + len(TYPE_NAMES), 3 + len(TYPE_NAMES)
_TARGET_FIELDS = 4  # x, y, valid, covered
# The scripted policy works on heading indices h = 0..3: north, south, west, east; the action of
# each, the one straight back and the one to its right-hand side.
_HEADING_ACTIONS = np.array([NORTH, SOUTH, WEST, EAST])
_REVERSE = np.array([1, 0, 3, 2])
_RIGHT_OF = np.array([3, 2, 0, 1])
# Per-type collision radius and top speed, indexed like TYPE_NAMES.
_RADIUS = np.array([ROBOT_TYPES[name].radius for name in TYPE_NAMES])
_V_MAX = np.array([ROBOT_TYPES[name].v_max for name in TYPE_NAMES])


def _check_config(config: Any) -> NavigationConfig:
    if not isinstance(config, NavigationConfig):
        raise ValueError(f"config={config!r} is not a NavigationConfig; expected a NavigationConfig")
    return config


class NavigationPolicy(TensorDictModuleBase):
    """Base of the reference policies: one batched core, :meth:`actions`, behind two front-ends.

    Subclasses implement :meth:`actions`; :meth:`forward` (TorchRL) and :meth:`pettingzoo_actions`
    (PettingZoo) only reshape their inputs into its ``[B, S]`` / ``[B, N, A]`` layout.

    Args:
        config: the task the policy acts in (its sizes and, for the scripted policy, its radii).

    Keyword Args:
        state_key, action_mask_key, action_key: the TorchRL entries read and written.
    """

    def __init__(
        self,
        config: NavigationConfig,
        *,
        state_key: NestedKey = "state",
        action_mask_key: NestedKey = ("agents", "action_mask"),
        action_key: NestedKey = ("agents", "action"),
    ) -> None:
        super().__init__()
        self.config = _check_config(config)
        self.state_key, self.action_mask_key, self.action_key = state_key, action_mask_key, action_key
        self.in_keys = [state_key, action_mask_key]
        self.out_keys = [action_key]

    def actions(self, state: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        """The joint action of ``B`` worlds: int64 ``[B, N]`` from the states float ``[B, S]`` and
        the available actions bool ``[B, N, A]`` (slot order). The one core of both front-ends."""
        raise NotImplementedError

    def _checked_actions(self, state: torch.Tensor, action_mask: torch.Tensor, name: str) -> torch.Tensor:
        cfg = self.config
        n, a, s = cfg.n_robots, cfg.n_actions, cfg.state_dim
        if action_mask.shape[-2:] != (n, a):
            raise ValueError(
                f"{name} action mask has shape {tuple(action_mask.shape)}; expected [*B, {n}, {a}] (robot slots, actions)"
            )
        batch = action_mask.shape[:-2]
        if tuple(state.shape) != (*batch, s):
            raise ValueError(
                f"{name} state has shape {tuple(state.shape)}; expected {(*batch, s)} (batch, config.state_dim)"
            )
        mask = action_mask.reshape(-1, n, a).to(torch.bool)
        if not mask.any(-1).all():
            raise ValueError(
                f"{name} action mask has a slot with no available action; expected >= 1 per slot"
            )
        action = self.actions(state.reshape(-1, s), mask)
        return action.reshape(*batch, n).to(device=action_mask.device, dtype=torch.int64)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_actions(
            tensordict.get(self.state_key), tensordict.get(self.action_mask_key), "tensordict's"
        )
        tensordict.set(self.action_key, action)
        return tensordict

    def pettingzoo_actions(
        self,
        state: np.ndarray,
        observations: Mapping[str, Mapping[str, np.ndarray]],
        infos: Mapping[str, Mapping[str, Any]],
    ) -> dict[str, int]:
        """The action dict of a :class:`~c3f.envs.navigation.NavigationParallelEnv` step.

        Args:
            state: ``env.state()``, float ``[S]``.
            observations: the observations the env last returned (agent id ->
                ``{"observation", "action_mask"}``).
            infos: the infos it returned with them; ``infos[agent]["slot"]`` places each agent
                in the state's slot order (``-1``: an unused spare id).

        Returns:
            agent id -> action (an int) for every agent in ``observations``; 0 for agents that
            have no slot or whose mask allows only 0 (crashed robots, spares).

        Examples:
            >>> from c3f.envs.navigation import NavigationParallelEnv, TASKS
            >>> env = NavigationParallelEnv(TASKS["I"], seed=0)
            >>> obs, infos = env.reset()
            >>> StopPolicy(TASKS["I"]).pettingzoo_actions(env.state(), obs, infos)["robot_0"]
            0
        """
        cfg = self.config
        n, a = cfg.n_robots, cfg.n_actions
        # Slot order, as in the TorchRL env: a slot nobody fills may only stop. A crashed robot and
        # its substitute share a slot for one step; the substitute's (full) mask wins the union.
        slot_mask = np.zeros((n, a), dtype=bool)
        slot_mask[:, STOP] = True
        placed: dict[str, tuple[int, np.ndarray]] = {}
        for agent, obs in observations.items():
            if agent not in infos or "slot" not in infos[agent]:
                raise ValueError(
                    f"infos has no 'slot' for agent {agent!r}; expected the env's infos of this step"
                )
            slot = int(infos[agent]["slot"])
            mask = np.asarray(obs["action_mask"]).astype(bool).reshape(-1)
            if mask.shape != (a,):
                raise ValueError(
                    f"observations[{agent!r}]['action_mask'] has shape {mask.shape}; expected ({a},)"
                )
            if not -1 <= slot < n:
                raise ValueError(f"infos[{agent!r}]['slot']={slot}; expected an int in [-1, {n})")
            if slot >= 0:
                slot_mask[slot] |= mask
            placed[agent] = (slot, mask)
        state_t = torch.as_tensor(np.asarray(state, dtype=np.float32)).reshape(1, -1)
        slot_actions = self._checked_actions(state_t, torch.from_numpy(slot_mask)[None], "pettingzoo")[
            0
        ].tolist()
        out = {}
        for agent, (slot, mask) in placed.items():
            act = slot_actions[slot] if slot >= 0 else STOP
            out[agent] = act if mask[act] else STOP
        return out


class StopPolicy(NavigationPolicy):
    """Every robot takes action 0 (stop): the team stays at its start poses.

    Args:
        config: the task.

    Examples:
        >>> from c3f.envs.navigation import NavigationEnv, TASKS
        >>> env = NavigationEnv(TASKS["I"], batch_size=[3], seed=0)
        >>> StopPolicy(TASKS["I"])(env.reset())["agents", "action"].sum().item()
        0
    """

    def actions(self, state: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        return torch.zeros(action_mask.shape[:-1], dtype=torch.int64)


class RandomPolicy(NavigationPolicy):
    """Each robot takes an action drawn uniformly from its available actions.

    The draws come from a CPU :class:`torch.Generator` seeded at construction: one uniform number
    per robot slot and call, whatever the mask, so the same seed and call sequence give the same
    actions (and a one-world TorchRL env and the PettingZoo env draw alike).

    Args:
        config: the task.
        seed: seed of the policy's generator.

    Keyword Args:
        state_key, action_mask_key, action_key: see :class:`NavigationPolicy`.

    Examples:
        >>> from c3f.envs.navigation import NavigationEnv, TASKS
        >>> env = NavigationEnv(TASKS["I"], batch_size=[2], seed=0)
        >>> td = env.reset()
        >>> a = RandomPolicy(TASKS["I"], seed=1)(td)["agents", "action"]
        >>> b = RandomPolicy(TASKS["I"], seed=1)(td)["agents", "action"]
        >>> bool((a == b).all())
        True
    """

    def __init__(self, config: NavigationConfig, seed: int = 0, **keys: NestedKey) -> None:
        super().__init__(config, **keys)
        if not isinstance(seed, Integral) or isinstance(seed, bool):
            raise ValueError(f"seed={seed!r} is not an int; expected an int")
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def actions(self, state: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        mask = action_mask.cpu()
        u = torch.rand(mask.shape[:-1], generator=self.generator, dtype=torch.float64)
        n_available = mask.sum(-1)
        # The k-th available action, k uniform in [0, n_available).
        k = torch.minimum((u * n_available).long(), n_available - 1)
        rank = mask.cumsum(-1) - 1
        return (mask & (rank == k[..., None])).to(torch.uint8).argmax(-1)


def _greedy_matching(distance: np.ndarray) -> np.ndarray:
    """Greedy matching on ``[B, N, T]`` distances (``inf``: not allowed): the closest pair first,
    then the closest pair of the remaining robots and targets, ... Ties go to the lower robot
    slot, then the lower target. Returns int64 ``[B, N]`` target indices, ``-1`` for none."""
    b, n, t = distance.shape
    cost = distance.copy()
    assigned = np.full((b, n), -1, dtype=np.int64)
    worlds = np.arange(b)
    for _ in range(min(n, t)):
        robot, target = np.divmod(cost.reshape(b, -1).argmin(axis=1), t)
        ok = np.isfinite(cost[worlds, robot, target])
        w, robot, target = worlds[ok], robot[ok], target[ok]
        assigned[w, robot] = target
        cost[w, robot, :] = np.inf
        cost[w, :, target] = np.inf
    return assigned


def _nearest_targets(distance: np.ndarray) -> np.ndarray:
    """Each robot's own nearest allowed target in ``[B, N, T]`` distances (``inf``: not allowed),
    regardless of the others' (ties: the lower target). int64 ``[B, N]``, ``-1`` for none."""
    nearest = distance.argmin(axis=2)
    return np.where(np.isfinite(distance.min(axis=2)), nearest, -1)


#: How a scripted team assigns targets: by name, a function of ``[B, N, T]`` distances.
ASSIGNMENTS = {"matching": _greedy_matching, "nearest": _nearest_targets}


def _gaps(
    config: NavigationConfig,
    points: np.ndarray,
    radius: np.ndarray,
    others: np.ndarray,
    others_radius: np.ndarray,
) -> np.ndarray:
    """Free space (m) around robots of ``radius [...]`` centred at ``points [..., 2]``: the least
    clearance to the walls, the static obstacles and the circles ``others [..., M, 2]`` of
    ``others_radius [..., M]`` (entries of radius ``-inf`` are ignored), minus ``radius``."""
    w2, h2 = config.arena_size[0] / 2, config.arena_size[1] / 2
    gap = np.minimum(w2 - np.abs(points[..., 0]), h2 - np.abs(points[..., 1]))
    flat = points.reshape(-1, 2)
    for ob in config.obstacles:
        gap = np.minimum(gap, clearance(ob, flat).reshape(points.shape[:-1]))
    centre_gap = np.linalg.norm(points[..., None, :] - others, axis=-1) - others_radius
    gap = np.minimum(gap, centre_gap.min(axis=-1, initial=np.inf))
    return gap - radius


def greedy_assignment_actions(
    state: np.ndarray,
    config: NavigationConfig,
    action_mask: np.ndarray | None = None,
    *,
    arrive_radius: float | None = None,
    deadband: float = 0.1,
    margin: float = 0.03,
    assignment: str = "matching",
) -> np.ndarray:
    """The scripted team's joint action in ``B`` worlds, from their global states alone.

    1. Assignment (``assignment="matching"``): the closest (live robot, valid target) pair is
       matched first, then the closest pair among the remaining robots and targets, and so on
       (greedy matching; ties go to the lower slot, then the lower target). Covered targets take
       part: eq. (6) keeps charging the distance to every target, so a robot should stay at the
       target it reached. With ``assignment="nearest"`` every robot takes its own nearest valid
       target instead, so several robots may share one (no coordination).
    2. Motion: a robot stops within ``arrive_radius`` of its target (or within
       ``config.cover_radius`` when no heading that gets it closer is free), and when it has no
       target. Otherwise it takes the first free one of these heading commands:

       a. the heading it already faces, if that still gains more than ``deadband`` towards the
          target, or gains at all along the larger axis (keeping it saves the time a turn costs);
       b. towards the target along the axis with the larger remaining offset, then along the
          other axis if that gains more than ``deadband``;
       c. if it is detouring (it faces a heading that gains nothing while one that would gain is
          blocked): the heading it faces; a detouring robot never turns straight back;
       d. the perpendiculars of its main heading, right-hand side first (two robots meeting
          head-on then pass each other), then straight back. If none is free, it stops.

       A heading is blocked when a robot driven that way (one control period at top speed, no
       further than the target along that axis, plus the one substep it coasts after a stop)
       would come within ``margin`` of a wall, an obstacle or another live robot, and closer
       than it is now (so a robot in contact may still drive away).

    Args:
        state: float ``[B, S]`` in the layout of ``config.state_layout()`` (positions in m).
        config: the task (its arena, obstacles, cover radius and control period).
        action_mask: optional bool ``[B, N, A]``; a robot whose chosen action is masked stops.
        arrive_radius: m; default half of ``config.cover_radius`` (closer is worth more in eq. (6)).
        deadband: m; see step 2.
        margin: m; see step 2.
        assignment: ``"matching"`` or ``"nearest"`` (step 1).

    Returns:
        int64 ``[B, N]``; 0 for empty slots.

    Examples:
        >>> from c3f.envs.navigation import NavigationConfig, NavigationCore
        >>> cfg = NavigationConfig(robot_types=("epuck",), start_positions=((0.0, 0.0),), n_targets=1)
        >>> core = NavigationCore(cfg, seed=0)
        >>> core.reset(options={"target_positions": np.array([[[0.0, -1.0]]])})
        >>> ACTION_NAMES[greedy_assignment_actions(core.state, cfg)[0, 0]]
        'down'
    """
    cfg = _check_config(config)
    if assignment not in ASSIGNMENTS:
        raise ValueError(f"assignment={assignment!r}; expected one of {tuple(ASSIGNMENTS)}")
    state = np.asarray(state, dtype=np.float64)
    if state.ndim != 2 or state.shape[1] != cfg.state_dim:
        raise ValueError(
            f"state has shape {state.shape}; expected [B, {cfg.state_dim}] (batch, config.state_dim)"
        )
    arrive = cfg.cover_radius / 2 if arrive_radius is None else float(arrive_radius)
    layout = cfg.state_layout()
    b, n = state.shape[0], cfg.n_robots
    robots = state[:, layout["robots"]].reshape(b, cfg.max_robots, _ROBOT_FIELDS)[:, :n]
    alive = robots[..., _ALIVE] > 0.5
    type_index = robots[..., _TYPE : _TYPE + len(TYPE_NAMES)].argmax(-1)
    radius = _RADIUS[type_index]
    reach = _V_MAX[type_index] * cfg.control_period  # one control period at top speed, m
    position = robots[..., _X : _X + 2]
    heading = robots[..., _COS : _COS + 2]  # (cos, sin)
    targets = state[:, layout["targets"]].reshape(b, cfg.max_targets, _TARGET_FIELDS)
    target_position, valid = targets[..., 0:2], targets[..., 2] > 0.5

    # 1. Who goes where.
    offset_all = target_position[:, None, :, :] - position[:, :, None, :]  # [B, N, T, 2]
    distance = np.linalg.norm(offset_all, axis=-1)
    assigned = ASSIGNMENTS[assignment](np.where(alive[:, :, None] & valid[:, None, :], distance, np.inf))
    offset = np.take_along_axis(offset_all, np.maximum(assigned, 0)[:, :, None, None], axis=2)[:, :, 0]
    to_go = np.linalg.norm(offset, axis=-1)

    # 2. Which way, over the headings h = 0..3 (north, south, west, east).
    directions = _ACTION_DIRECTIONS[_HEADING_ACTIONS]
    h = np.arange(4)
    gain = offset @ directions.T  # [B, N, 4]: remaining offset along each heading
    facing = np.argmax(heading @ directions.T, axis=-1)  # the heading closest to the robot's
    faces = h == facing[..., None]

    # Blocked headings: probe half-way and at the end of the stretch the robot would drive.
    coast = reach[..., None] / cfg.substeps
    stretch = np.where(gain > 0, np.minimum(reach[..., None], gain) + coast, reach[..., None])  # [B, N, 4]
    probes = position[:, :, None, None, :] + (
        stretch[..., None, None] * np.array([0.5, 1.0])[:, None] * directions[:, None, :]
    )  # [B, N, 4 headings, 2 probes, 2]
    others = np.broadcast_to(position[:, None, :, :], (b, n, n, 2))  # [B, N (seeing), N (seen), 2]
    # A radius of -inf puts an entry out of the way: the robot itself and empty slots.
    others_radius = np.where(alive[:, None, :] & ~np.eye(n, dtype=bool), radius[:, None, :], -np.inf)
    gap_now = _gaps(cfg, position, radius, others, others_radius)
    gap_ahead = _gaps(
        cfg, probes, radius[:, :, None, None], others[:, :, None, None], others_radius[:, :, None, None]
    ).min(axis=-1)  # [B, N, 4]
    blocked = (gap_ahead < margin) & (gap_ahead < gap_now[..., None] - 1e-3)

    # Rank the headings (lower first, inf: never) as in the docstring's a-d; take the best free one.
    x_larger = np.abs(offset[..., 0]) >= np.abs(offset[..., 1])
    on_main_axis = np.where(x_larger[..., None], h >= 2, h < 2)  # [B, N, 4]
    # Headings that gain: more than the deadband, or at all along the main axis (so a robot that is
    # not there yet always has one, however small both offsets are).
    productive = (gain > deadband) | (on_main_axis & (gain > 0))
    rank = np.full((b, n, 4), np.inf)
    rank[productive & ~on_main_axis] = 2.0
    rank[productive & on_main_axis] = 1.0
    rank[productive & faces] = 0.0
    # The main heading: the facing one if it gains, else the gaining one on the main axis.
    main = np.where(
        (productive & faces).any(-1),
        facing,
        np.where((productive & on_main_axis).any(-1), np.argmax(productive & on_main_axis, -1), facing),
    )
    detouring = ~(productive & faces).any(-1) & (productive & blocked).any(-1)
    rank[detouring[..., None] & faces] = 3.0
    for fallback, heading_of in (
        (4.0, _RIGHT_OF[main]),
        (5.0, _RIGHT_OF[_REVERSE[main]]),
        (6.0, _REVERSE[main]),
    ):
        rank = np.where(np.isinf(rank) & (h == heading_of[..., None]), fallback, rank)
    rank[detouring[..., None] & (h == _REVERSE[facing][..., None])] = np.inf
    rank[blocked] = np.inf

    close_enough = (to_go <= arrive) | ((to_go <= cfg.cover_radius) & ~(productive & ~blocked).any(-1))
    # Only live robots have a target (empty slots stay out of the matching), so they alone move.
    moving = (assigned >= 0) & ~close_enough & np.isfinite(rank.min(-1))
    action = np.where(moving, _HEADING_ACTIONS[rank.argmin(-1)], STOP).astype(np.int64)
    if action_mask is not None:
        allowed = np.take_along_axis(np.asarray(action_mask, dtype=bool), action[..., None], axis=-1)[..., 0]
        action = np.where(allowed, action, STOP)
    return action


class GreedyAssignmentPolicy(NavigationPolicy):
    """The scripted reference team: greedy robot-target matching, axis-aligned driving.

    Uses only the global ``"state"`` (robot positions, headings and alive flags; target
    positions and valid flags); see :func:`greedy_assignment_actions` for the rule. Stateless and
    deterministic.

    Args:
        config: the task.
        arrive_radius: a robot this close (m) to its target stops; default half of
            ``config.cover_radius``.
        deadband: m; a robot keeps its heading while that gains more than this along its axis.
        margin: m; a heading is blocked if it would take the robot this close to a wall, an
            obstacle or a teammate.

    Keyword Args:
        state_key, action_mask_key, action_key: see :class:`NavigationPolicy`.

    Examples:
        >>> from c3f.envs.navigation import NavigationEnv, TASKS
        >>> env = NavigationEnv(TASKS["I"], batch_size=[2], seed=0)
        >>> policy = GreedyAssignmentPolicy(TASKS["I"])
        >>> td = env.rollout(3, policy)
        >>> td["next", "reward"].shape
        torch.Size([2, 3, 1])
    """

    #: The target assignment of step 1 of :func:`greedy_assignment_actions`.
    assignment = "matching"

    def __init__(
        self,
        config: NavigationConfig,
        arrive_radius: float | None = None,
        deadband: float = 0.1,
        margin: float = 0.03,
        **keys: NestedKey,
    ) -> None:
        super().__init__(config, **keys)
        arrive_radius = config.cover_radius / 2 if arrive_radius is None else arrive_radius
        for name, value in (("arrive_radius", arrive_radius), ("deadband", deadband), ("margin", margin)):
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} is invalid; expected a finite number >= 0 (m)")
        self.arrive_radius, self.deadband, self.margin = float(arrive_radius), float(deadband), float(margin)

    def actions(self, state: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
        action = greedy_assignment_actions(
            state.detach().cpu().numpy(),
            self.config,
            action_mask.cpu().numpy(),
            arrive_radius=self.arrive_radius,
            deadband=self.deadband,
            margin=self.margin,
            assignment=self.assignment,
        )
        return torch.from_numpy(action)


class NearestTargetPolicy(GreedyAssignmentPolicy):
    """The scripted team without coordination: every robot drives (as
    :class:`GreedyAssignmentPolicy` does) to its own nearest target, even when a teammate heads
    for the same one. A learner at this policy's level has learned to navigate but not to split
    the targets; the rest of the way to the scripted team is assignment.

    Examples:
        >>> from c3f.envs.navigation import NavigationEnv, TASKS
        >>> env = NavigationEnv(TASKS["2x2"], batch_size=[2], seed=0)
        >>> NearestTargetPolicy(TASKS["2x2"])(env.reset())["agents", "action"].shape
        torch.Size([2, 2])
    """

    assignment = "nearest"


#: The reference policies by the names :func:`reference_returns` reports them under.
POLICIES: dict[str, type[NavigationPolicy]] = {
    "stop": StopPolicy,
    "random": RandomPolicy,
    "scripted": GreedyAssignmentPolicy,
    "nearest": NearestTargetPolicy,
}


# eq=False: compare as the mapping of mean returns (Mapping's __eq__), not field by field over arrays.
@dataclass(frozen=True, eq=False)
class ReferenceReturns(Mapping):
    """What :func:`reference_returns` measured: a mapping policy name -> mean episode return.

    ``dict(refs)`` is ``{"stop": ..., "random": ..., "scripted": ..., "nearest": ...}`` (floats); the per-world
    numbers are in the attributes, each a dict policy name -> float64 array ``[episodes]``.

    Attributes:
        task: the task's name (or ``"config"`` for a bare config).
        seed: the evaluation worlds' seed (world ``k`` is seeded ``seed + k``).
        returns: undiscounted episode return of each world.
        covered: fraction of the targets covered by the end of each world's episode.
        collisions: ``N_col`` summed over each world's episode.
    """

    task: str
    seed: int
    returns: dict[str, np.ndarray]
    covered: dict[str, np.ndarray]
    collisions: dict[str, np.ndarray]
    mean: dict[str, float] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", {k: float(v.mean()) for k, v in self.returns.items()})

    def __getitem__(self, name: str) -> float:
        return self.mean[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.mean)

    def __len__(self) -> int:
        return len(self.mean)


def _resolve_task(task_or_config: Any) -> tuple[str, NavigationConfig]:
    if isinstance(task_or_config, Task):
        if task_or_config.family != "navigation":
            raise ValueError(
                f"task_or_config={task_or_config.name!r} is a {task_or_config.family!r} task; expected a navigation task"
            )
        return task_or_config.name, task_or_config.config
    if isinstance(task_or_config, str):
        if task_or_config not in TASKS:
            raise ValueError(
                f"task_or_config={task_or_config!r} is not a navigation task; expected one of {list(TASKS)}"
            )
        return task_or_config, TASKS[task_or_config]
    if isinstance(task_or_config, NavigationConfig):
        names = [name for name, cfg in TASKS.items() if cfg == task_or_config]
        return (names[0] if names else "config"), task_or_config
    raise ValueError(
        f"task_or_config={task_or_config!r} is invalid; expected a navigation Task, task name or NavigationConfig"
    )


def rollout_episode(env: NavigationEnv, policy: TensorDictModuleBase) -> dict[str, np.ndarray]:
    """One episode in every world of ``env`` (reset first, no auto-reset), driven by ``policy``
    (any TorchRL policy of the env, e.g. a trained actor): per-world ``"return"`` (undiscounted),
    ``"covered"`` (fraction of the targets covered at the episode's end) and ``"collisions"``
    (``N_col`` summed), each float64 ``[B]``. A world that terminates early stops counting then.

    Examples:
        >>> from c3f.envs.navigation import NavigationEnv, TASKS
        >>> env = NavigationEnv(TASKS["I"], batch_size=[2], seed=0)
        >>> out = rollout_episode(env, StopPolicy(TASKS["I"]))
        >>> out["covered"].tolist(), out["collisions"].tolist()
        ([0.0, 0.0], [0.0, 0.0])
    """
    cfg = env.config
    td = env.reset()
    shape = env.batch_size
    episode_return = torch.zeros(shape, dtype=torch.float64)
    covered = torch.zeros(shape, dtype=torch.float64)
    collisions = torch.zeros(shape, dtype=torch.float64)
    running = torch.ones(shape, dtype=torch.bool)
    for _ in range(cfg.max_steps):
        td = env.step(policy(td))
        nxt = td["next"]
        episode_return += torch.where(running, nxt["reward"].squeeze(-1).double(), 0.0)
        collisions += torch.where(running, nxt["collisions"].squeeze(-1).double(), 0.0)
        covered = torch.where(running, nxt["targets_covered"].squeeze(-1).double() / cfg.n_targets, covered)
        running &= ~nxt["done"].squeeze(-1)
        if not running.any():
            break
        td = step_mdp(td)
    return {"return": episode_return.numpy(), "covered": covered.numpy(), "collisions": collisions.numpy()}


def reference_returns(task_or_config: Any, episodes: int = 16, seed: int = 0) -> ReferenceReturns:
    """Rolls the stop, random, scripted and nearest-target policies out on the same ``episodes``
    seeded worlds.

    One batched :class:`~c3f.envs.navigation.NavigationEnv` of ``episodes`` worlds per policy,
    seeded ``seed`` (world ``k`` gets ``seed + k``, so every policy sees the same targets); the
    random policy's generator is seeded ``seed`` too. Same arguments, identical numbers.

    Args:
        task_or_config: a navigation :class:`~c3f.envs.Task`, a task name (``"I"`` .. ``"VIII"``)
            or a :class:`~c3f.envs.navigation.NavigationConfig`.
        episodes: evaluation worlds (one episode each).
        seed: an int.

    Returns:
        a :class:`ReferenceReturns`: ``refs["stop"]``, ``refs["random"]``, ``refs["scripted"]``,
        ``refs["nearest"]`` are mean returns; ``refs.returns``, ``refs.covered``, ``refs.collisions`` per world.

    Examples:
        >>> refs = reference_returns("I", episodes=2, seed=0)
        >>> sorted(refs), refs.covered["scripted"].shape
        (['nearest', 'random', 'scripted', 'stop'], (2,))
        >>> refs["stop"] < refs["scripted"]
        True
    """
    name, config = _resolve_task(task_or_config)
    if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 1:
        raise ValueError(f"episodes={episodes!r} is invalid; expected an int >= 1")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"seed={seed!r} is not an int; expected an int")
    results = {}
    for policy_name, policy_cls in POLICIES.items():
        policy = policy_cls(config, seed=seed) if policy_cls is RandomPolicy else policy_cls(config)
        env = NavigationEnv(config, batch_size=[episodes], seed=seed)
        results[policy_name] = rollout_episode(env, policy)
    return ReferenceReturns(
        task=name,
        seed=seed,
        returns={k: v["return"] for k, v in results.items()},
        covered={k: v["covered"] for k, v in results.items()},
        collisions={k: v["collisions"] for k, v in results.items()},
    )
