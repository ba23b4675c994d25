"""The one simulator core of the navigation env: ``B`` independent pymunk worlds stepped together.

Both front-ends (:class:`~c3f.envs.navigation.NavigationEnv` for TorchRL and
:class:`~c3f.envs.navigation.NavigationParallelEnv` for PettingZoo) only convert this core's
numpy arrays; all simulation logic lives here.

Dynamics (per env step of ``control_period`` seconds, ``substeps`` pymunk steps of ``dt``):

* every robot is a DYNAMIC pymunk circle. A heading controller turns the discrete command
  (0 stop, 1-4 face north/south/west/east) into a forward speed ``v`` and yaw rate ``omega``:
  ``omega = clip(e / dt, +-omega_max)`` on the heading error ``e``, ``v = v_max * max(cos e, 0)``,
  then both are scaled down together until each wheel speed ``(v +- omega * L / 2) / r`` is within
  ``v_max / r`` (so the curvature is kept).
* The controller does not overwrite body velocities (that would throw away the contact impulses
  and let robots sink into walls); it applies the force and torque that take the body to the
  commanded velocity within one substep, so pymunk's contact solver then corrects it. pymunk
  integrates positions before it applies forces, hence a command acts from the next substep on
  (one substep of actuator latency); the controller aims at the heading the robot will have by
  then (``theta + omega * dt``), which keeps it dead-beat.
* Contacts are frictionless, so a contact never turns a robot.

Collisions: ``N_col(t)`` of eq. (6) is the number of distinct pairs (robot-robot, robot-obstacle,
robot-wall) that touch during any substep of step ``t``, from pymunk ``begin``/``separate``
callbacks (a pair that keeps touching counts once per step).

Range sensing is computed in numpy for all rays x robots x envs at once (pymunk ray queries would
dominate the step time): walls, box and circle obstacles and the other live robots.

Examples:
    >>> import numpy as np
    >>> from c3f.envs.navigation.config import NavigationConfig
    >>> from c3f.envs.navigation.core import NavigationCore
    >>> cfg = NavigationConfig(robot_types=("turtlebot3",), start_positions=((0.0, 0.0),), start_headings=(0.0,))
    >>> core = NavigationCore(cfg, num_envs=2, seed=0)
    >>> result = core.step(np.full((2, 1), 4))  # drive east for one control period
    >>> core.positions[:, 0, 0].round(3)  # one substep of latency: 3 of 4 substeps at 0.22 m/s
    array([0.165, 0.165])
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
import pymunk
import pymunk.batch as pmb

from c3f.envs.conventions import check_world_seeds
from c3f.envs.navigation.config import (
    ROBOT_TYPES,
    TYPE_NAMES,
    BoxObstacle,
    CircleObstacle,
    Crash,
    NavigationConfig,
    clearance,
)

__all__ = ["NavigationCore", "StepResult"]

#: World-frame heading of each action (index 0, stop, has none).
_ACTION_HEADINGS = np.array([0.0, math.pi / 2, -math.pi / 2, math.pi, 0.0])
_READ_FIELDS = (
    pmb.BodyFields.ANGLE | pmb.BodyFields.POSITION | pmb.BodyFields.VELOCITY | pmb.BodyFields.ANGULAR_VELOCITY
)
_WRITE_FIELDS = pmb.BodyFields.FORCE | pmb.BodyFields.TORQUE
_WALL_RADIUS = 0.05  # m; wall segments sit outside the arena so their inner face is the boundary
_TARGET_CLEARANCE = 0.15  # m between a drawn target and any wall or obstacle surface
# pymunk's default collision slop is 0.1 world units: 10 cm of tolerated overlap in metres.
_COLLISION_SLOP = 1e-3
_TYPE_INDEX = {name: i for i, name in enumerate(TYPE_NAMES)}


class StepResult(NamedTuple):
    """What :meth:`NavigationCore.step` returns (``B`` envs, ``N`` slots).

    Examples:
        >>> StepResult._fields
        ('reward', 'collisions', 'crashed', 'terminated', 'truncated')
    """

    #: ``[B]`` float64: the team reward of eq. (6) for this step.
    reward: np.ndarray
    #: ``[B]`` int64: ``N_col(t)``, distinct touching pairs during the step.
    collisions: np.ndarray
    #: ``[B, N]`` bool: slots whose robot crashed at the end of this step (the newcomer, if any,
    #: is already in the slot).
    crashed: np.ndarray
    #: ``[B]`` bool: no robot is left.
    terminated: np.ndarray
    #: ``[B]`` bool: ``max_steps`` reached.
    truncated: np.ndarray


class _Contacts:
    """Contact bookkeeping of one pymunk space (the ``data`` of its collision callbacks)."""

    __slots__ = ("step", "touching")

    def __init__(self) -> None:
        self.touching: set[frozenset] = set()
        self.step: set[frozenset] = set()


def _begin(arbiter: pymunk.Arbiter, space: pymunk.Space, data: _Contacts) -> None:
    key = frozenset(arbiter.shapes)
    data.touching.add(key)
    data.step.add(key)


def _separate(arbiter: pymunk.Arbiter, space: pymunk.Space, data: _Contacts) -> None:
    data.touching.discard(frozenset(arbiter.shapes))


class NavigationCore:
    """``num_envs`` navigation worlds of one :class:`NavigationConfig`, as numpy arrays.

    The state lives in public arrays (``B = num_envs``, ``N = config.n_robots``,
    ``T = config.n_targets``): :attr:`positions` ``[B, N, 2]``, :attr:`headings` ``[B, N]``,
    :attr:`velocities` ``[B, N, 2]``, :attr:`yaw_rates` ``[B, N]``, :attr:`alive` ``[B, N]``,
    :attr:`types` ``[B, N]`` (index into :data:`~c3f.envs.navigation.config.TYPE_NAMES`),
    :attr:`generation` ``[B, N]`` (substitutions of the slot this episode), :attr:`targets`
    ``[B, T, 2]``, :attr:`covered` ``[B, T]``, :attr:`steps`, :attr:`episode_collisions` and
    :attr:`episode_crashes` ``[B]``. Treat them as read-only; change the worlds only through
    :meth:`reset` and :meth:`step`. After each call, :attr:`observation` ``[B, N, F]``,
    :attr:`state` ``[B, S]``, :attr:`action_mask` ``[B, N, A]``, :attr:`adjacency`
    ``[B, N, N]`` and :attr:`potential` ``[B]`` hold fresh arrays.

    :attr:`potential` is ``-sum_j min_i dist(i, j) / N_max`` over the live robots (in the reward's
    distance unit): the distance part of eq. (6)'s per-step reward, evaluated at the current
    state, i.e. ``Phi(s)`` for potential-based shaping ``r + k (gamma Phi(s') - Phi(s))``
    (Ng et al., 1999), which keeps the optimal policy (0 when no robot is left).

    Randomness (target positions, random crashes) comes from one numpy generator per env; env
    ``b`` is seeded with ``seed + b``, so a batch equals ``B`` single envs seeded ``seed, seed + 1, ...``.

    Args:
        config: the task.
        num_envs: number of independent worlds ``B``.
        seed: see :meth:`seed`; ``None`` draws fresh OS entropy.

    Examples:
        >>> from c3f.envs.navigation.tasks import TASKS
        >>> core = NavigationCore(TASKS["IV"], num_envs=3, seed=1)
        >>> core.observation.shape, core.state.shape, core.adjacency.shape
        ((3, 5, 83), (3, 105), (3, 5, 5))
    """

    def __init__(self, config: NavigationConfig, num_envs: int = 1, seed: int | None = None) -> None:
        if not isinstance(config, NavigationConfig):
            raise ValueError(f"config={config!r} is not a NavigationConfig; expected a NavigationConfig")
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid; expected an int >= 1")
        self.config = config
        self.num_envs = b = num_envs
        self.n_robots = n = config.n_robots
        self.n_targets = t = config.n_targets
        specs = [ROBOT_TYPES[name] for name in TYPE_NAMES]
        # Per-type parameter tables, indexed by type index.
        self._radius = np.array([s.radius for s in specs])
        self._mass = np.array([s.mass for s in specs])
        self._moment = np.array([pymunk.moment_for_circle(s.mass, 0.0, s.radius) for s in specs])
        self._v_max = np.array([s.v_max for s in specs])
        self._omega_max = np.array([s.omega_max for s in specs])
        self._half_axle = np.array([s.wheel_separation / 2 for s in specs])
        self._range = np.array([s.sensor_range for s in specs])
        self._start_types = np.array([_TYPE_INDEX[name] for name in config.robot_types], dtype=np.int64)
        self._ray_offsets = 2 * math.pi * np.arange(config.n_rays) / config.n_rays
        # Static geometry for the range sensors.
        circles = [ob for ob in config.obstacles if isinstance(ob, CircleObstacle)]
        boxes = [ob for ob in config.obstacles if isinstance(ob, BoxObstacle)]
        self._circle_xy = np.array([ob.center for ob in circles], dtype=np.float64).reshape(-1, 2)
        self._circle_r = np.array([ob.radius for ob in circles], dtype=np.float64)
        self._box_xy = np.array([ob.center for ob in boxes], dtype=np.float64).reshape(-1, 2)
        self._box_half = np.array([ob.size for ob in boxes], dtype=np.float64).reshape(-1, 2) / 2
        self._box_cos = np.cos([ob.angle for ob in boxes])
        self._box_sin = np.sin([ob.angle for ob in boxes])
        self._schedule: dict[int, list[Crash]] = {}
        for crash in config.crashes:
            self._schedule.setdefault(crash.step, []).append(crash)
        # Teammate order in each robot's observation: the other slots in slot order.
        self._mate_index = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64)
        self._mate_index = self._mate_index.reshape(n, n - 1)
        self._not_self = ~np.eye(n, dtype=bool)
        self._one_hot = np.eye(len(TYPE_NAMES))
        # Circles seen by the range sensors, [C, B, (x, y, r)]: static obstacles, then the robots.
        n_static = len(self._circle_r)
        self._circles = np.zeros((n_static + n, b, 3))
        self._circles[:n_static, :, 0:2] = self._circle_xy[:, None, :]
        self._circles[:n_static, :, 2] = self._circle_r[:, None]

        self.positions = np.zeros((b, n, 2))
        self.headings = np.zeros((b, n))
        self.velocities = np.zeros((b, n, 2))
        self.yaw_rates = np.zeros((b, n))
        self.alive = np.zeros((b, n), dtype=bool)
        self.types = np.zeros((b, n), dtype=np.int64)
        self.generation = np.zeros((b, n), dtype=np.int64)
        self.targets = np.zeros((b, t, 2))
        self.covered = np.zeros((b, t), dtype=bool)
        self.steps = np.zeros(b, dtype=np.int64)
        self.episode_collisions = np.zeros(b, dtype=np.int64)
        self.episode_crashes = np.zeros(b, dtype=np.int64)
        # Per-episode start poses (the config's, or reset options'); newcomers enter there.
        self._episode_start = np.broadcast_to(np.array(config.start_positions), (b, n, 2)).copy()
        self._episode_heading = np.broadcast_to(np.array(config.start_headings), (b, n)).copy()

        self._spaces: list[pymunk.Space | None] = [None] * b
        self._bodies: list[list[pymunk.Body | None]] = [[None] * n for _ in range(b)]
        self._shape_slot: list[dict[pymunk.Shape, int]] = [{} for _ in range(b)]
        self._contacts = [_Contacts() for _ in range(b)]
        self._read = pmb.Buffer()
        self._rngs: list[np.random.Generator] = []
        self.seed(seed)
        self.reset()
        # Seed again, so that the first explicit reset draws what this initial one drew:
        # constructing with a seed equals constructing, then seeding, then resetting.
        self.seed(seed)

    # -- seeding and reset -----------------------------------------------------------------------
    def seed(self, seed: int | Sequence[int] | None) -> None:
        """Re-seeds the per-env generators (env ``b`` gets ``seed + b``, or ``seed[b]`` given one
        seed per env); takes effect from the next draw, i.e. the next :meth:`reset`.

        Args:
            seed: any int (taken modulo 2**64), a sequence of ``num_envs`` ints, or ``None`` for
                fresh OS entropy.

        Examples:
            >>> from c3f.envs.navigation.tasks import TASKS
            >>> a, b = NavigationCore(TASKS["I"]), NavigationCore(TASKS["I"])
            >>> a.seed(3); a.reset(); b.seed(3); b.reset()
            >>> bool((a.targets == b.targets).all())
            True
        """
        if seed is None:
            root = np.random.SeedSequence()
            self._rngs = [np.random.default_rng(s) for s in root.spawn(self.num_envs)]
        elif not isinstance(seed, numbers.Integral):
            seeds = check_world_seeds(seed, self.num_envs)
            self._rngs = [np.random.default_rng(s % 2**64) for s in seeds]
        else:
            self._rngs = [np.random.default_rng((int(seed) + i) % 2**64) for i in range(self.num_envs)]

    def reset(
        self,
        env_ids: np.ndarray | list[int] | None = None,
        options: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Starts a new episode in the envs ``env_ids`` (default: all).

        Robots (re)start at the task's start poses as the task's types; targets are drawn at
        random, clear of walls and obstacles. Each reset env's pymunk space is rebuilt from
        scratch, so its future does not depend on its past.

        Args:
            env_ids: indices of the envs to reset.
            options: optional placements, one row per reset env: ``"target_positions"``
                ``[len(env_ids), T, 2]``, ``"robot_positions"`` ``[len(env_ids), N, 2]`` and
                ``"robot_headings"`` ``[len(env_ids), N]`` (m, rad). Unknown keys raise.

        Raises:
            ValueError: for a bad env id, an unknown option, a wrong shape, or placements outside
                the arena, overlapping each other or the obstacles.

        Examples:
            >>> from c3f.envs.navigation.tasks import TASKS
            >>> core = NavigationCore(TASKS["I"], num_envs=2, seed=0)
            >>> core.reset([1], {"target_positions": np.zeros((1, 5, 2))})
            >>> core.targets[1].sum(), core.steps.tolist()
            (np.float64(0.0), [0, 0])
        """
        cfg, n, t = self.config, self.n_robots, self.n_targets
        ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise ValueError(
                f"env_ids={ids.tolist()} is out of range; expected indices in [0, {self.num_envs})"
            )
        options = dict(options or {})
        known = {"target_positions": (t, 2), "robot_positions": (n, 2), "robot_headings": (n,)}
        for key in options:
            if key not in known:
                raise ValueError(f"reset option {key!r} is unknown; expected some of {sorted(known)}")
        arrays = {}
        for key, shape in known.items():
            if key in options:
                value = np.asarray(options[key], dtype=np.float64)
                if value.shape != (len(ids), *shape):
                    raise ValueError(
                        f"{key} has shape {value.shape}; expected {(len(ids), *shape)} (reset envs, {shape})"
                    )
                if not np.isfinite(value).all():
                    raise ValueError(f"{key}={value.tolist()} is not finite; expected finite values")
                arrays[key] = value
        # Validate every placement before changing any world, so a bad option leaves all as it was.
        w2, h2 = cfg.arena_size[0] / 2, cfg.arena_size[1] / 2
        for row in range(len(ids)):
            if "robot_positions" in arrays:
                radii = self._radius[self._start_types]
                cfg.check_placement(arrays["robot_positions"][row], radii, name=f"robot_positions[{row}]")
            if "target_positions" in arrays:
                tg = arrays["target_positions"][row]
                bad = np.flatnonzero((np.abs(tg[:, 0]) > w2) | (np.abs(tg[:, 1]) > h2))
                if bad.size:
                    raise ValueError(
                        f"target_positions[{row}][{bad[0]}]={tuple(tg[bad[0]].tolist())} lies outside the arena; "
                        f"expected |x| <= {w2:g} and |y| <= {h2:g}"
                    )
        for row, b in enumerate(ids):
            start = arrays["robot_positions"][row] if "robot_positions" in arrays else cfg.start_positions
            heading = arrays["robot_headings"][row] if "robot_headings" in arrays else cfg.start_headings
            if "target_positions" in arrays:
                self.targets[b] = arrays["target_positions"][row]
            else:
                self.targets[b] = self._sample_targets(self._rngs[b])
            self._episode_start[b] = start
            self._episode_heading[b] = heading
            self.types[b] = self._start_types
            self.alive[b] = True
            self.generation[b] = 0
            self.positions[b] = start
            self.headings[b] = heading
            self.velocities[b] = 0.0
            self.yaw_rates[b] = 0.0
            self.steps[b] = 0
            self.episode_collisions[b] = 0
            self.episode_crashes[b] = 0
            self._build_space(int(b))
        self._update_covered(ids)
        self._rebuild_rows()
        self._update_observations()

    def _sample_targets(self, rng: np.random.Generator) -> np.ndarray:
        cfg, t = self.config, self.n_targets
        half = np.array(cfg.arena_size) / 2 - _TARGET_CLEARANCE
        out: list[np.ndarray] = []
        # Rejection sampling in fixed-size batches keeps the number of draws a function of the
        # seed alone.
        for _ in range(1000):
            cand = rng.uniform(-half, half, size=(4 * t, 2))
            ok = np.ones(len(cand), dtype=bool)
            for ob in cfg.obstacles:
                ok &= clearance(ob, cand) >= _TARGET_CLEARANCE
            out.extend(cand[ok])
            if len(out) >= t:
                return np.array(out[:t])
        raise RuntimeError(
            f"could not place {t} targets clear of the obstacles in arena_size={cfg.arena_size}; "
            "the obstacles leave too little free space"
        )

    # -- pymunk worlds ---------------------------------------------------------------------------
    def _build_space(self, b: int) -> None:
        cfg = self.config
        space = pymunk.Space()
        space.collision_slop = _COLLISION_SLOP
        contacts = _Contacts()
        space.on_collision(None, None, begin=_begin, separate=_separate, data=contacts)
        static = space.static_body
        w2, h2, r = cfg.arena_size[0] / 2 + _WALL_RADIUS, cfg.arena_size[1] / 2 + _WALL_RADIUS, _WALL_RADIUS
        corners = [(-w2, -h2), (w2, -h2), (w2, h2), (-w2, h2)]
        shapes: list[pymunk.Shape] = [
            pymunk.Segment(static, corners[i], corners[(i + 1) % 4], r) for i in range(4)
        ]
        for ob in cfg.obstacles:
            if isinstance(ob, CircleObstacle):
                shapes.append(pymunk.Circle(static, ob.radius, ob.center))
            else:
                verts = ob.corners()
                shapes.append(pymunk.Poly(static, verts))
        for shape in shapes:
            shape.friction = 0.0
            shape.elasticity = 0.0
        space.add(*shapes)
        self._spaces[b] = space
        self._contacts[b] = contacts
        self._shape_slot[b] = {}
        self._bodies[b] = [None] * self.n_robots
        for slot in range(self.n_robots):
            self._add_robot(b, slot)

    def _add_robot(self, b: int, slot: int) -> None:
        """Adds the body of slot ``slot`` from the state arrays (type, position, heading; at rest)."""
        kind = int(self.types[b, slot])
        body = pymunk.Body(float(self._mass[kind]), float(self._moment[kind]))
        body.position = tuple(self.positions[b, slot])
        body.angle = float(self.headings[b, slot])
        shape = pymunk.Circle(body, float(self._radius[kind]))
        shape.friction = 0.0
        shape.elasticity = 0.0
        self._spaces[b].add(body, shape)
        self._bodies[b][slot] = body
        self._shape_slot[b][shape] = slot

    def _remove_robot(self, b: int, slot: int) -> None:
        body = self._bodies[b][slot]
        for shape in body.shapes:
            del self._shape_slot[b][shape]
        self._spaces[b].remove(body, *body.shapes)
        self._bodies[b][slot] = None

    def _rebuild_rows(self) -> None:
        """Maps pymunk's native body order (all spaces, concatenated) to (env, slot) rows.

        pymunk's batch API reads and writes bodies in its own iteration order, which changes when
        bodies are added or removed (and includes the static body), so it is looked up by body id.
        """
        envs, slots, starts = [], [], [0]
        ids = pmb.Buffer()
        for b, space in enumerate(self._spaces):
            ids.clear()
            pmb.get_space_bodies(space, pmb.BodyFields.BODY_ID, ids)
            slot_of = {body.id: s for s, body in enumerate(self._bodies[b]) if body is not None}
            row_ids = np.frombuffer(ids.int_buf(), dtype=np.uintp).tolist()
            envs.extend([b] * len(row_ids))
            slots.extend(slot_of.get(i, -1) for i in row_ids)
            starts.append(len(envs))
        self._row_env = np.array(envs, dtype=np.int64)
        self._row_slot = np.array(slots, dtype=np.int64)
        self._row_robot = robot = self._row_slot >= 0
        # Per-row constants until the next add/remove (rows of static bodies get zero force).
        self._row_slot_c = slot_c = np.where(robot, self._row_slot, 0)
        kind = self.types[self._row_env, slot_c]
        inv_dt = 1.0 / self.config.dt
        self._row_k_force = np.where(robot, self._mass[kind], 0.0) * inv_dt
        self._row_k_torque = np.where(robot, self._moment[kind], 0.0) * inv_dt
        self._row_omega_max, self._row_half_axle = self._omega_max[kind], self._half_axle[kind]
        self._row_v_max = self._v_max[kind]
        self._row_inv_v_max = 1.0 / self._row_v_max
        self._rows = None  # the last body records read; rebuilt from the state arrays when None
        # The force buffer is shared: each space's Buffer views its own rows of it.
        self._force = np.zeros((len(envs), 3))
        self._write = []
        for b in range(self.num_envs):
            buf = pmb.Buffer()
            buf.set_float_buf(self._force[starts[b] : starts[b + 1]])
            self._write.append(buf)
        layout = pmb.get_body_layout(_READ_FIELDS)
        self._read_stride = layout.float_stride
        # Float columns of (angle, x, y, vx, vy, omega) in a read record.
        f = pmb.BodyFields
        self._read_cols = np.array(
            [
                layout[f.ANGLE][0],
                layout[f.POSITION][0],
                layout[f.POSITION][0] + 1,
                layout[f.VELOCITY][0],
                layout[f.VELOCITY][0] + 1,
                layout[f.ANGULAR_VELOCITY][0],
            ]
        )

    # -- stepping --------------------------------------------------------------------------------
    def check_actions(self, actions: np.ndarray, name: str = "actions") -> np.ndarray:
        """Validates a ``[B, N]`` integer action array and returns it as int64.

        Args:
            actions: one action index per env and slot.
            name: how the error messages call ``actions``.

        Raises:
            ValueError: wrong shape, non-integer values, out of ``[0, A)``, or masked (a dead or
                empty slot may only take action 0).

        Examples:
            >>> from c3f.envs.navigation.tasks import TASKS
            >>> NavigationCore(TASKS["I"]).check_actions(np.array([[0, 1, 2, 3, 9]]))
            Traceback (most recent call last):
            ...
            ValueError: actions has values outside [0, 5): 9 at (env, slot) (0, 4); expected action indices in [0, 5)
        """
        a = np.asarray(actions)
        expected = (self.num_envs, self.n_robots)
        if a.shape != expected:
            raise ValueError(f"{name} has shape {a.shape}; expected {expected} (envs, robot slots)")
        if a.dtype.kind not in "iu":
            raise ValueError(f"{name} has dtype {a.dtype}; expected integer action indices")
        n_actions = self.config.n_actions
        # Cheap checks first; the offending entry is located only when there is one.
        if a.size and (a.min() < 0 or a.max() >= n_actions):
            e, s = np.argwhere((a < 0) | (a >= n_actions))[0].tolist()
            raise ValueError(
                f"{name} has values outside [0, {n_actions}): {a[e, s]} at (env, slot) ({e}, {s}); "
                f"expected action indices in [0, {n_actions})"
            )
        empty = ~self.alive
        if empty.any() and (a[empty] != 0).any():
            e, s = np.argwhere(empty & (a != 0))[0].tolist()
            raise ValueError(
                f"{name} takes masked action {a[e, s]} at (env, slot) ({e}, {s}) where the slot has no live robot; "
                "expected an action allowed by the action mask (0, no-op)"
            )
        return a.astype(np.int64, copy=False)

    def step(self, actions: np.ndarray, name: str = "actions") -> StepResult:
        """Advances every env by one control period.

        Order within a step: physics substeps (collisions counted), reward of eq. (6) from the
        robots that were alive during the step, targets covered, crashes (and newcomers), then the
        new observations.

        Args:
            actions: ``[B, N]`` integer actions (see :meth:`check_actions`).
            name: how the error messages call ``actions``.

        Examples:
            >>> from c3f.envs.navigation.tasks import TASKS
            >>> core = NavigationCore(TASKS["I"], seed=0)
            >>> r = core.step(np.zeros((1, 5), dtype=np.int64))
            >>> r.collisions.tolist(), r.truncated.tolist(), core.steps.tolist()
            ([0], [False], [1])
        """
        a = self.check_actions(actions, name)
        cfg = self.config
        alive_before = self.alive.copy()
        for contacts in self._contacts:
            # Pairs still touching from the last step count for this one too.
            contacts.step = set(contacts.touching)
        self._physics(a)
        self.steps += 1

        # Reward, eq. (6): (R0 - sum_j min_i dist(i, j) - lambda * N_col) / N_max, over live robots.
        dist = self._target_distances()
        dist = np.where(alive_before[:, :, None], dist, np.inf)
        nearest = dist.min(axis=1)
        any_alive = alive_before.any(axis=1)
        total = np.where(any_alive, nearest.sum(axis=1), 0.0) * cfg.unit_scale
        collisions = np.array([len(c.step) for c in self._contacts], dtype=np.int64)
        reward = (cfg.reward_base - total - cfg.collision_penalty * collisions) / cfg.max_steps
        # A world with no robot left is terminated; stepping it further pays nothing.
        reward = np.where(any_alive, reward, 0.0)
        self.covered |= (dist <= cfg.cover_radius).any(axis=1)
        self.episode_collisions += collisions

        crashed = self._crashes(collisions)
        self.episode_crashes += crashed.sum(axis=1)
        terminated = ~self.alive.any(axis=1)
        truncated = self.steps >= cfg.max_steps
        self._update_observations()
        return StepResult(reward, collisions, crashed, terminated, truncated)

    def _physics(self, actions: np.ndarray) -> None:
        cfg = self.config
        dt, inv_dt = cfg.dt, 1.0 / cfg.dt
        env, slot, robot, slot_c = self._row_env, self._row_slot, self._row_robot, self._row_slot_c
        act = np.where(robot, actions[env, slot_c], 0)
        gate = (act != 0).astype(np.float64)
        command = _ACTION_HEADINGS[act] + math.pi
        k_force, k_torque = self._row_k_force, self._row_k_torque
        omega_max, half_axle = self._row_omega_max, self._row_half_axle
        v_max, inv_v_max = self._row_v_max, self._row_inv_v_max
        rows = self._rows
        if rows is None:
            # Columns: angle, x, y, vx, vy, omega (the order of _read_cols).
            rows = np.stack(
                [
                    self.headings[env, slot_c],
                    self.positions[env, slot_c, 0],
                    self.positions[env, slot_c, 1],
                    self.velocities[env, slot_c, 0],
                    self.velocities[env, slot_c, 1],
                    self.yaw_rates[env, slot_c],
                ],
                axis=1,
            )
        cols, stride = self._read_cols, self._read_stride
        force, read, write, spaces = self._force, self._read, self._write, self._spaces
        for _ in range(cfg.substeps):
            angle, vx, vy, omega = rows[:, 0], rows[:, 3], rows[:, 4], rows[:, 5]
            # The force set now acts from the next substep on, when the heading will be this:
            theta = angle + omega * dt
            err = np.remainder(command - theta, 2 * math.pi) - math.pi
            w_cmd = np.minimum(np.maximum(err * inv_dt, -omega_max), omega_max)
            v_cmd = v_max * np.maximum(np.cos(err), 0.0)
            # Scale (v, omega) together so that neither wheel exceeds v_max / wheel_radius.
            g = gate / np.maximum(1.0, (v_cmd + np.abs(w_cmd) * half_axle) * inv_v_max)
            v_cmd *= g
            w_cmd *= g
            force[:, 0] = k_force * (v_cmd * np.cos(theta) - vx)
            force[:, 1] = k_force * (v_cmd * np.sin(theta) - vy)
            force[:, 2] = k_torque * (w_cmd - omega)
            read.clear()
            for space, buf in zip(spaces, write, strict=True):
                pmb.set_space_bodies(space, _WRITE_FIELDS, buf)
                space.step(dt)
                pmb.get_space_bodies(space, _READ_FIELDS, read)
            rows = np.frombuffer(read.float_buf(), dtype=np.float64).reshape(-1, stride)[:, cols]
        self._rows = rows
        e, s = env[robot], slot[robot]
        mine = rows[robot]
        self.headings[e, s] = mine[:, 0]
        self.positions[e, s] = mine[:, 1:3]
        self.velocities[e, s] = mine[:, 3:5]
        self.yaw_rates[e, s] = mine[:, 5]

    def _target_distances(self) -> np.ndarray:
        """``[B, N, T]`` centre distances (m) from every slot's robot to every target."""
        d = self.targets[:, None, :, :] - self.positions[:, :, None, :]
        return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)

    def _update_covered(self, ids: np.ndarray) -> None:
        dist = np.where(self.alive[ids, :, None], self._target_distances()[ids], np.inf)
        self.covered[ids] = (dist <= self.config.cover_radius).any(axis=1)

    def _substitute_index(self, substitute: str | None, old: int) -> int:
        if substitute is None:
            return -1
        if substitute == "other":
            return 1 - old
        return _TYPE_INDEX[substitute]

    def _crashes(self, collisions: np.ndarray) -> np.ndarray:
        """Applies this step's crashes; returns the ``[B, N]`` crashed mask."""
        cfg = self.config
        crashed = np.zeros((self.num_envs, self.n_robots), dtype=bool)
        if not (self._schedule or cfg.crash_rate > 0 or cfg.crash_on_collision):
            return crashed
        newcomer = np.full((self.num_envs, self.n_robots), -1, dtype=np.int64)
        for b in range(self.num_envs):
            for crash in self._schedule.get(int(self.steps[b]), ()):
                if self.alive[b, crash.slot] and not crashed[b, crash.slot]:
                    crashed[b, crash.slot] = True
                    newcomer[b, crash.slot] = self._substitute_index(
                        crash.substitute, self.types[b, crash.slot]
                    )
            hit = np.zeros(self.n_robots, dtype=bool)
            if cfg.crash_rate > 0:
                # Always one draw per slot, so the stream does not depend on who is alive.
                hit |= self._rngs[b].random(self.n_robots) < cfg.crash_rate
            if cfg.crash_on_collision and collisions[b]:
                slot_of = self._shape_slot[b]
                for pair in self._contacts[b].step:
                    for shape in pair:
                        if shape in slot_of:
                            hit[slot_of[shape]] = True
            for s in np.flatnonzero(hit & self.alive[b] & ~crashed[b]):
                crashed[b, s] = True
                newcomer[b, s] = self._substitute_index(cfg.substitute_type, self.types[b, s])
        if not crashed.any():
            return crashed
        for b, s in np.argwhere(crashed).tolist():
            self._remove_robot(b, s)
            kind = int(newcomer[b, s])
            if kind < 0:
                self.alive[b, s] = False
                self.velocities[b, s] = 0.0
                self.yaw_rates[b, s] = 0.0
                continue
            # The newcomer enters at rest at the slot's start pose of this episode.
            self.types[b, s] = kind
            self.generation[b, s] += 1
            self.positions[b, s] = self._episode_start[b, s]
            self.headings[b, s] = self._episode_heading[b, s]
            self.velocities[b, s] = 0.0
            self.yaw_rates[b, s] = 0.0
            self._add_robot(b, s)
        self._rebuild_rows()
        return crashed

    # -- observations ----------------------------------------------------------------------------
    def _ranges(self) -> np.ndarray:
        """``[B, N, R]`` range readings in metres, float32 (``>= 1e3`` where nothing is hit).

        Vectorised over shapes x envs x robots x rays, shapes first so that the reductions over
        shapes are elementwise. Shapes a robot must not see (itself, empty slots) are moved 1 km
        away instead of masked, which keeps the 4-d arrays mask-free.
        """
        cfg, n = self.config, self.n_robots
        f32 = np.float32
        pos = self.positions
        theta = self.headings[:, :, None] + self._ray_offsets  # [B, N, R]
        dx, dy = np.cos(theta).astype(f32), np.sin(theta).astype(f32)
        ox, oy = pos[:, :, 0:1], pos[:, :, 1:2]  # [B, N, 1]
        w2, h2 = cfg.arena_size[0] / 2, cfg.arena_size[1] / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            # Walls: the ray origin is inside the arena, so the exit distance along each axis
            # (a ray parallel to an axis divides by zero: +-inf, which abs() makes +inf).
            tx = np.abs((np.where(dx > 0, w2, -w2) - ox).astype(f32) / dx)
            ty = np.abs((np.where(dy > 0, h2, -h2) - oy).astype(f32) / dy)
            best = np.minimum(tx, ty)
            # Circles, [C, B, N(, R)]: static obstacles, then the robots.
            circles = self._circles
            circles[-n:, :, 0] = pos[..., 0].T
            circles[-n:, :, 1] = pos[..., 1].T
            circles[-n:, :, 2] = self._radius[self.types].T
            ocx = circles[:, :, None, 0] - pos[None, :, :, 0]  # centre seen from each robot
            ocy = circles[:, :, None, 1] - pos[None, :, :, 1]
            hidden = ~(self.alive.T[:, :, None] & self._not_self[:, None, :])  # [N (seen), B, N (seeing)]
            ocx[-n:][hidden] = 1e3
            ocy[-n:][hidden] = 1e3
            c2 = ocx**2 + ocy**2 - circles[:, :, None, 2] ** 2
            # A robot whose centre is inside a shape reads 0 on every ray.
            inside = (c2 < 0).any(axis=0)
            ocx, ocy, c2 = ocx.astype(f32)[..., None], ocy.astype(f32)[..., None], c2.astype(f32)[..., None]
            tb = ocx * dx + ocy * dy
            # First intersection t = tb - sqrt(tb^2 - c2): NaN if the ray misses, negative if the
            # circle is behind. The nearest hit has the largest positive 1 / t, and fmax skips NaN.
            inv = np.fmax.reduce(1 / (tb - np.sqrt(tb * tb - c2)), axis=0)
            best = np.minimum(best, np.where(inv > 0, 1 / inv, np.inf))
            if len(self._box_xy):
                # Boxes: slab test in each box's frame, [X, B, N, R].
                c, s = (
                    self._box_cos.astype(f32)[:, None, None, None],
                    self._box_sin.astype(f32)[:, None, None, None],
                )
                rx, ry = ox - self._box_xy[:, 0, None, None, None], oy - self._box_xy[:, 1, None, None, None]
                ux = (
                    rx * self._box_cos[:, None, None, None] + ry * self._box_sin[:, None, None, None]
                ).astype(f32)
                uy = (
                    ry * self._box_cos[:, None, None, None] - rx * self._box_sin[:, None, None, None]
                ).astype(f32)
                inv_x = 1 / (dx * c + dy * s)
                inv_y = 1 / (dy * c - dx * s)
                hx = self._box_half[:, 0, None, None, None].astype(f32)
                hy = self._box_half[:, 1, None, None, None].astype(f32)
                t1, t2 = (-hx - ux) * inv_x, (hx - ux) * inv_x
                t3, t4 = (-hy - uy) * inv_y, (hy - uy) * inv_y
                t_in = np.maximum(np.maximum(np.minimum(t1, t2), np.minimum(t3, t4)), 0)
                t_out = np.minimum(np.maximum(t1, t2), np.maximum(t3, t4))
                best = np.minimum(best, np.where(t_out >= t_in, t_in, np.inf).min(axis=0))
        best[inside] = 0.0
        return best

    def _update_observations(self) -> None:
        cfg = self.config
        b, n, t = self.num_envs, self.n_robots, self.n_targets
        alive, types, pos = self.alive, self.types, self.positions
        live = alive[..., None]
        one_hot = self._one_hot[types] * live  # [B, N, types]
        cos, sin = np.cos(self.headings), np.sin(self.headings)
        speed = self.velocities[..., 0] * cos + self.velocities[..., 1] * sin

        rel = pos[:, None, :, :] - pos[:, :, None, :]  # [B, i, j, 2]: robot j seen from robot i
        near = (rel**2).sum(-1) <= cfg.comm_radius**2
        adjacency = near & live & alive[:, None, :] & self._not_self

        # Observation, part by part in the order of NavigationConfig.observation_layout().
        own = np.concatenate(
            [one_hot, pos, cos[..., None], sin[..., None], speed[..., None], self.yaw_rates[..., None]], -1
        )
        targets = np.zeros((b, n, cfg.max_targets, 3))
        targets[:, :, :t, 0:2] = self.targets[:, None, :, :] - pos[:, :, None, :]
        targets[:, :, :t, 2] = 1.0
        sensor_range = self._range[types][..., None]
        ranges = np.minimum(self._ranges(), sensor_range) / sensor_range
        mates = np.zeros((b, n, cfg.max_robots - 1, 3 + len(TYPE_NAMES)))
        if n > 1:
            rows = np.arange(n)[:, None]
            link = adjacency[:, rows, self._mate_index][..., None]  # [B, N, N-1, 1]
            mates[:, :, : n - 1, 0:1] = link
            mates[:, :, : n - 1, 1:3] = rel[:, rows, self._mate_index] * link
            mates[:, :, : n - 1, 3:] = one_hot[:, self._mate_index] * link
        obs = np.concatenate(
            [own, targets.reshape(b, n, -1), ranges, mates.reshape(b, n, -1)], -1, dtype=np.float32
        )
        obs *= live

        robots = np.zeros((b, cfg.max_robots, 9))
        robots[:, :n] = np.concatenate([live, own], -1) * live
        tgt = np.zeros((b, cfg.max_targets, 4))
        tgt[:, :t, 0:2] = self.targets
        tgt[:, :t, 2] = 1.0
        tgt[:, :t, 3] = self.covered
        state = np.concatenate(
            [robots.reshape(b, -1), tgt.reshape(b, -1), (self.steps / cfg.max_steps)[:, None]],
            -1,
            dtype=np.float32,
        )

        mask = np.ones((b, n, cfg.n_actions), dtype=bool)
        mask[~alive, 1:] = False

        self.observation, self.state, self.action_mask, self.adjacency = obs, state, mask, adjacency
        dist = np.where(alive[:, :, None], self._target_distances(), np.inf).min(axis=1)  # [B, T]
        nearest = np.where(alive.any(axis=1), dist.sum(axis=1), 0.0)
        self.potential = -nearest * cfg.unit_scale / cfg.max_steps
