"""Robot types, obstacles, crash schedules and the task config of the navigation env.

Everything here is a frozen, picklable dataclass; :class:`NavigationConfig` validates itself on
construction, so an invalid task can never reach the simulator. Lengths are in metres, angles in
radians, times in seconds; the world frame has its origin at the arena centre, ``x`` to the east
and ``y`` to the north.

Examples:
    >>> from c3f.envs.navigation.config import NavigationConfig
    >>> cfg = NavigationConfig(robot_types=("turtlebot3", "epuck"), start_positions=((-0.5, 0.0), (0.5, 0.0)))
    >>> cfg.n_robots, cfg.obs_dim, cfg.state_dim, cfg.n_actions
    (2, 83, 105, 5)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral

import numpy as np

from c3f._checks import is_real
from c3f.envs.conventions import EntitySlots

__all__ = [
    "ACTION_NAMES",
    "EPUCK",
    "ROBOT_TYPES",
    "TURTLEBOT3",
    "TYPE_NAMES",
    "UNIT_SCALES",
    "BoxObstacle",
    "CircleObstacle",
    "Crash",
    "NavigationConfig",
    "RobotType",
    "clearance",
]


@dataclass(frozen=True)
class RobotType:
    """A differential-drive robot model.

    The wheel-speed limit is ``v_max / wheel_radius`` (both wheels); the yaw rate is limited by
    both ``omega_max`` and what the wheels allow, ``2 * v_max / wheel_separation``.

    Args:
        name: the type's name (the key in :data:`ROBOT_TYPES`).
        radius: collision radius, m.
        mass: kg (robot-robot pushes are resolved with it).
        wheel_radius: m.
        wheel_separation: distance between the wheels, m.
        v_max: top forward speed, m/s.
        omega_max: top yaw rate, rad/s.
        sensor_range: range of the ring of range sensors, measured from the robot centre, m.

    Examples:
        >>> from c3f.envs.navigation.config import TURTLEBOT3, EPUCK
        >>> TURTLEBOT3.v_max, round(EPUCK.v_max, 3)
        (0.22, 0.129)
    """

    name: str
    radius: float
    mass: float
    wheel_radius: float
    wheel_separation: float
    v_max: float
    omega_max: float
    sensor_range: float


#: TurtleBot3 Burger (ROBOTIS model.sdf): collision radius 0.105 m, 1 kg, 0.22 m/s, 2.84 rad/s,
#: 360-degree LDS-01 lidar to 3.5 m.
TURTLEBOT3 = RobotType(
    name="turtlebot3",
    radius=0.105,
    mass=1.0,
    wheel_radius=0.033,
    wheel_separation=0.160,
    v_max=0.22,
    omega_max=2.84,
    sensor_range=3.5,
)
#: e-puck (Webots guide): diameter 71 mm, 0.16 kg, wheels 6.28 rad/s x 20.5 mm = 0.129 m/s,
#: 4.95 rad/s; infrared proximity sensing about 7 cm beyond its body (0.037 + 0.07 m from the centre).
EPUCK = RobotType(
    name="epuck",
    radius=0.037,
    mass=0.16,
    wheel_radius=0.0205,
    wheel_separation=0.052,
    v_max=0.0205 * 6.28,
    omega_max=4.95,
    sensor_range=0.107,
)
#: Robot-type index order: ``("agents", "robot_type")`` values and the type one-hot follow it.
TYPE_NAMES: tuple[str, ...] = ("turtlebot3", "epuck")
ROBOT_TYPES: dict[str, RobotType] = {"turtlebot3": TURTLEBOT3, "epuck": EPUCK}
#: metres -> reward distance unit (``NavigationConfig.distance_unit``).
UNIT_SCALES: dict[str, float] = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
#: The discrete actions: 0 stops; 1-4 are world-frame heading commands (north, south, west, east).
ACTION_NAMES: tuple[str, ...] = ("noop", "up", "down", "left", "right")


@dataclass(frozen=True)
class CircleObstacle:
    """A static round obstacle (the paper's oil barrels and plants).

    Args:
        center: ``(x, y)``, m.
        radius: m.
        kind: only used for drawing (``"barrel"`` or ``"plant"``).

    Examples:
        >>> CircleObstacle((1.0, 0.5), 0.3).radius
        0.3
    """

    center: tuple[float, float]
    radius: float
    kind: str = "barrel"


@dataclass(frozen=True)
class BoxObstacle:
    """A static rectangular obstacle (the paper's sofa).

    Args:
        center: ``(x, y)``, m.
        size: full extent ``(width, depth)`` along the box's own axes, m.
        angle: rotation of the box's width axis from the world ``x`` axis, rad.
        kind: only used for drawing.

    Examples:
        >>> BoxObstacle((0.0, 1.0), (1.6, 0.7)).size
        (1.6, 0.7)
    """

    center: tuple[float, float]
    size: tuple[float, float]
    angle: float = 0.0
    kind: str = "sofa"

    def corners(self) -> list[tuple[float, float]]:
        """The four corners in world coordinates, counter-clockwise.

        Examples:
            >>> BoxObstacle((0.0, 1.0), (2.0, 1.0)).corners()
            [(-1.0, 0.5), (1.0, 0.5), (1.0, 1.5), (-1.0, 1.5)]
        """
        c, s = math.cos(self.angle), math.sin(self.angle)
        hx, hy = self.size[0] / 2, self.size[1] / 2
        return [
            (self.center[0] + c * x - s * y, self.center[1] + s * x + c * y)
            for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))
        ]


@dataclass(frozen=True)
class Crash:
    """A scheduled crash: the robot in ``slot`` crashes at the end of env step ``step``.

    Args:
        step: 1-based env step of the episode at whose end the robot crashes.
        slot: the robot slot.
        substitute: type of the robot that takes over the slot in the same step: a type name,
            ``"other"`` (the other type than the crashed robot's) or ``None`` (the slot stays empty).

    Examples:
        >>> Crash(step=10, slot=2, substitute="epuck")
        Crash(step=10, slot=2, substitute='epuck')
    """

    step: int
    slot: int
    substitute: str | None = "other"


def _pair(value, name: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is not a pair of numbers; expected (x, y)") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name}={value!r} is not finite; expected finite (x, y)")
    return x, y


@dataclass(frozen=True)
class NavigationConfig:
    """One navigation task: the world, the team, the reward and the crash model.

    Observation size ``F`` (:attr:`obs_dim`) and state size ``S`` (:attr:`state_dim`) depend only on
    ``n_rays``, ``max_robots`` and ``max_targets`` (the padding capacities), not on the team, so one
    network serves every composition of a family.

    Args:
        robot_types: one type name (see :data:`ROBOT_TYPES`) per robot slot.
        start_positions: one ``(x, y)`` start position (m) per slot.
        start_headings: one start heading (rad) per slot; default: all facing north (pi/2).
        n_targets: targets (flags) drawn uniformly at each reset, clear of walls and obstacles.
        arena_size: ``(width, height)`` of the walled arena, m, centred on the origin.
        obstacles: static :class:`BoxObstacle` / :class:`CircleObstacle` entries.
        max_steps: ``N_max`` of eq. (6): the episode is truncated after this many env steps.
        reward_base: ``R_0`` of eq. (6).
        collision_penalty: ``lambda`` of eq. (6), per collision and step.
        distance_unit: unit of the distances in the reward: ``"m"``, ``"cm"`` (default, as in the
            paper's Table I) or ``"mm"``.
        cover_radius: a target counts as covered once a robot centre comes within this distance, m.
        comm_radius: robots closer than this (centre distance, m) communicate: they are adjacent in
            ``("agents", "adjacency")`` and see each other in their observations.
        n_rays: range-sensor rays per robot, evenly spread over 360 degrees (both types).
        max_robots: padding capacity for teammates in the observation and robots in the state.
        max_targets: padding capacity for targets in the observation and the state.
        control_period: seconds of simulated time per env step.
        substeps: physics substeps per env step (``dt = control_period / substeps``).
        crashes: scheduled :class:`Crash` events. A crashed robot's body leaves the world; a
            substitute enters at rest at the slot's start pose of the episode (if a robot stands
            there, the contact solver pushes them apart and the contact counts as a collision).
        crash_rate: per-step probability that each live robot crashes.
        crash_on_collision: a robot that collides during a step crashes at its end.
        substitute_type: the robot type that replaces a robot crashed at random or on collision:
            a type name, ``"other"`` or ``None`` (no replacement).

    Raises:
        ValueError: naming the offending argument, its value and what was expected.

    Examples:
        >>> cfg = NavigationConfig(robot_types=("epuck",), start_positions=((0.0, 0.0),))
        >>> cfg.n_robots, cfg.start_headings
        (1, (1.5707963267948966,))
        >>> NavigationConfig(robot_types=(), start_positions=())
        Traceback (most recent call last):
        ...
        ValueError: robot_types=() is empty; expected at least one robot
    """

    robot_types: tuple[str, ...]
    start_positions: tuple[tuple[float, float], ...]
    start_headings: tuple[float, ...] | None = None
    n_targets: int = 5
    arena_size: tuple[float, float] = (6.0, 6.0)
    obstacles: tuple[BoxObstacle | CircleObstacle, ...] = ()
    max_steps: int = 100
    reward_base: float = 5000.0
    collision_penalty: float = 200.0
    distance_unit: str = "cm"
    cover_radius: float = 0.2
    comm_radius: float = 2.0
    n_rays: int = 16
    max_robots: int = 8
    max_targets: int = 8
    control_period: float = 1.0
    substeps: int = 4
    crashes: tuple[Crash, ...] = ()
    crash_rate: float = 0.0
    crash_on_collision: bool = False
    substitute_type: str | None = "other"

    def __post_init__(self) -> None:
        # Normalise sequences to tuples so configs hash, compare and pickle the same however they
        # were written, then validate everything once.
        set_ = object.__setattr__
        set_(self, "robot_types", tuple(self.robot_types))
        set_(self, "start_positions", tuple(self.start_positions))
        set_(self, "obstacles", tuple(self.obstacles))
        set_(self, "crashes", tuple(self.crashes))
        self._validate_team()
        self._validate_world()
        self._validate_scalars()
        self._validate_crashes()

    # -- validation ------------------------------------------------------------------------------
    def _validate_team(self) -> None:
        n = len(self.robot_types)
        if n == 0:
            raise ValueError(f"robot_types={self.robot_types!r} is empty; expected at least one robot")
        for i, name in enumerate(self.robot_types):
            if name not in ROBOT_TYPES:
                raise ValueError(
                    f"robot_types[{i}]={name!r} is not a robot type; expected one of {sorted(ROBOT_TYPES)}"
                )
        if (
            not isinstance(self.max_robots, Integral)
            or isinstance(self.max_robots, bool)
            or self.max_robots < n
        ):
            raise ValueError(
                f"max_robots={self.max_robots!r} is smaller than the team; expected an int >= {n} (len(robot_types))"
            )
        if len(self.start_positions) != n:
            raise ValueError(
                f"start_positions has {len(self.start_positions)} entries; expected {n} (one per robot_types entry)"
            )
        positions = tuple(_pair(p, f"start_positions[{i}]") for i, p in enumerate(self.start_positions))
        object.__setattr__(self, "start_positions", positions)
        headings = self.start_headings
        if headings is None:
            headings = (math.pi / 2,) * n
        headings = tuple(float(h) for h in headings)
        if len(headings) != n or not all(math.isfinite(h) for h in headings):
            raise ValueError(
                f"start_headings={self.start_headings!r} is invalid; expected {n} finite angles (rad) or None"
            )
        object.__setattr__(self, "start_headings", headings)

    def _validate_world(self) -> None:
        w, h = _pair(self.arena_size, "arena_size")
        if w <= 0 or h <= 0:
            raise ValueError(f"arena_size={self.arena_size!r} is not positive; expected (width, height) > 0")
        object.__setattr__(self, "arena_size", (w, h))
        obstacles = []
        for k, ob in enumerate(self.obstacles):
            name = f"obstacles[{k}]"
            if isinstance(ob, CircleObstacle):
                c = _pair(ob.center, f"{name}.center")
                if not ob.radius > 0:
                    raise ValueError(f"{name}.radius={ob.radius!r} is not positive; expected a radius > 0")
                ob = CircleObstacle(c, float(ob.radius), ob.kind)
            elif isinstance(ob, BoxObstacle):
                c = _pair(ob.center, f"{name}.center")
                size = _pair(ob.size, f"{name}.size")
                if size[0] <= 0 or size[1] <= 0:
                    raise ValueError(f"{name}.size={ob.size!r} is not positive; expected (width, depth) > 0")
                ob = BoxObstacle(c, size, float(ob.angle), ob.kind)
            else:
                raise ValueError(
                    f"{name}={ob!r} is not an obstacle; expected a BoxObstacle or CircleObstacle"
                )
            if abs(c[0]) > w / 2 or abs(c[1]) > h / 2:
                raise ValueError(
                    f"{name}.center={c!r} lies outside the arena; expected |x| <= {w / 2:g} and |y| <= {h / 2:g}"
                )
            obstacles.append(ob)
        object.__setattr__(self, "obstacles", tuple(obstacles))
        self.check_placement(self.start_positions, [ROBOT_TYPES[t].radius for t in self.robot_types])

    def _validate_scalars(self) -> None:
        def positive_int(name: str) -> None:
            value = getattr(self, name)
            if not isinstance(value, Integral) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}={value!r} is invalid; expected an int >= 1")
            object.__setattr__(self, name, int(value))

        for name in ("n_targets", "max_steps", "n_rays", "max_targets", "substeps"):
            positive_int(name)
        if self.n_targets > self.max_targets:
            raise ValueError(
                f"n_targets={self.n_targets} exceeds max_targets={self.max_targets}; expected n_targets <= max_targets"
            )
        # is_real: finite and no bool (True would be taken for 1 without a word)
        for name in ("cover_radius", "control_period"):
            value = getattr(self, name)
            if not (is_real(value) and value > 0):
                raise ValueError(f"{name}={value!r} is invalid; expected a finite number > 0")
        for name in ("comm_radius", "collision_penalty"):
            value = getattr(self, name)
            if not (is_real(value) and value >= 0):
                raise ValueError(f"{name}={value!r} is invalid; expected a finite number >= 0")
        if not is_real(self.reward_base):
            raise ValueError(f"reward_base={self.reward_base!r} is invalid; expected a finite number")
        if not isinstance(self.crash_on_collision, bool):
            raise ValueError(f"crash_on_collision={self.crash_on_collision!r} is invalid; expected a bool")
        if self.distance_unit not in UNIT_SCALES:
            raise ValueError(
                f"distance_unit={self.distance_unit!r} is not a unit; expected one of {list(UNIT_SCALES)}"
            )

    def _validate_crashes(self) -> None:
        if not (is_real(self.crash_rate) and 0.0 <= self.crash_rate <= 1.0):
            raise ValueError(f"crash_rate={self.crash_rate!r} is invalid; expected a probability in [0, 1]")
        self._check_substitute(self.substitute_type, "substitute_type")
        for k, crash in enumerate(self.crashes):
            if not isinstance(crash, Crash):
                raise ValueError(
                    f"crashes[{k}]={crash!r} is not a Crash; expected Crash(step, slot, substitute)"
                )
            if not (isinstance(crash.step, Integral) and 1 <= crash.step <= self.max_steps):
                raise ValueError(
                    f"crashes[{k}].step={crash.step!r} is invalid; expected an int in [1, {self.max_steps}] (max_steps)"
                )
            if not (isinstance(crash.slot, Integral) and 0 <= crash.slot < self.n_robots):
                raise ValueError(
                    f"crashes[{k}].slot={crash.slot!r} is invalid; expected an int in [0, {self.n_robots})"
                )
            self._check_substitute(crash.substitute, f"crashes[{k}].substitute")

    @staticmethod
    def _check_substitute(value: str | None, name: str) -> None:
        if value is not None and value != "other" and value not in ROBOT_TYPES:
            raise ValueError(
                f"{name}={value!r} is not a substitute; expected a robot type {sorted(ROBOT_TYPES)}, 'other' or None"
            )

    def check_placement(
        self, positions: Sequence[Sequence[float]], radii: Sequence[float], name: str = "start_positions"
    ) -> None:
        """Raises ``ValueError`` unless robots of ``radii`` at ``positions`` fit: inside the arena,
        clear of the obstacles and of each other.

        Args:
            positions: ``(x, y)`` per robot, m.
            radii: collision radius per robot, m.
            name: how the error messages call ``positions``.

        Examples:
            >>> cfg = NavigationConfig(robot_types=("epuck",), start_positions=((0.0, 0.0),))
            >>> cfg.check_placement([(0.0, 0.0), (0.05, 0.0)], [0.037, 0.037])
            Traceback (most recent call last):
            ...
            ValueError: start_positions[1]=(0.05, 0.0) overlaps start_positions[0]=(0.0, 0.0): centre distance 0.05 m < 0.074 m (sum of the radii); expected non-overlapping robots
        """
        w, h = self.arena_size
        pts = [(float(p[0]), float(p[1])) for p in positions]
        for i, ((x, y), r) in enumerate(zip(pts, radii, strict=True)):
            if not (math.isfinite(x) and math.isfinite(y)) or abs(x) > w / 2 - r or abs(y) > h / 2 - r:
                raise ValueError(
                    f"{name}[{i}]={(x, y)!r} lies outside the arena: expected |x| <= {w / 2 - r:.4g} and "
                    f"|y| <= {h / 2 - r:.4g} (half of arena_size={self.arena_size!r} minus the robot radius {r:g} m)"
                )
            for k, ob in enumerate(self.obstacles):
                gap = float(clearance(ob, np.array([x, y]))[0]) - r
                if gap < 0:
                    raise ValueError(
                        f"{name}[{i}]={(x, y)!r} overlaps obstacles[{k}]={ob!r} by {-gap:.4g} m; "
                        f"expected a robot of radius {r:g} m clear of every obstacle"
                    )
            for j in range(i):
                d = math.dist(pts[i], pts[j])
                if d < r + radii[j]:
                    raise ValueError(
                        f"{name}[{i}]={pts[i]!r} overlaps {name}[{j}]={pts[j]!r}: centre distance {d:.4g} m < "
                        f"{r + radii[j]:.4g} m (sum of the radii); expected non-overlapping robots"
                    )

    # -- derived sizes ---------------------------------------------------------------------------
    @property
    def n_robots(self) -> int:
        """Number of robot slots ``N``."""
        return len(self.robot_types)

    @property
    def n_actions(self) -> int:
        """Number of discrete actions ``A`` (:data:`ACTION_NAMES`)."""
        return len(ACTION_NAMES)

    @property
    def unit_scale(self) -> float:
        """Factor from metres to :attr:`distance_unit`."""
        return UNIT_SCALES[self.distance_unit]

    @property
    def dt(self) -> float:
        """Physics substep, s."""
        return self.control_period / self.substeps

    def observation_layout(self) -> dict[str, slice]:
        """Where each part sits in a robot's observation vector of size :attr:`obs_dim`.

        * ``type``: one-hot over :data:`TYPE_NAMES`;
        * ``position``: ``x, y`` (m, world frame); ``heading``: ``cos, sin``;
        * ``velocity``: forward speed (m/s) and yaw rate (rad/s);
        * ``targets``: ``max_targets`` x ``(dx, dy, valid)``, target minus robot (m, world frame),
          zero-padded with ``valid = 0``;
        * ``ranges``: ``n_rays`` range readings / ``sensor_range``, in ``[0, 1]`` (1: nothing in
          range); ray ``k`` points at ``heading + 2 pi k / n_rays``;
        * ``teammates``: ``max_robots - 1`` x ``(in_range, dx, dy, is_turtlebot3, is_epuck)`` for
          the other slots in slot order (zeros when out of ``comm_radius``, empty or padding).

        Examples:
            >>> cfg = NavigationConfig(robot_types=("epuck",), start_positions=((0.0, 0.0),))
            >>> cfg.observation_layout()["ranges"]
            slice(32, 48, None)
        """
        sizes = {
            "type": len(TYPE_NAMES),
            "position": 2,
            "heading": 2,
            "velocity": 2,
            "targets": 3 * self.max_targets,
            "ranges": self.n_rays,
            "teammates": (3 + len(TYPE_NAMES)) * (self.max_robots - 1),
        }
        out, start = {}, 0
        for name, size in sizes.items():
            out[name] = slice(start, start + size)
            start += size
        return out

    def observation_entities(self) -> dict[str, EntitySlots]:
        """:meth:`observation_layout` as entity blocks (the tokens of UPDeT): ``self`` (type,
        position, heading, velocity), ``ranges`` (the range scan, one block), ``targets``
        (``max_targets`` x ``(dx, dy, valid)``, there when ``valid``) and ``teammates``
        (``max_robots - 1`` x ``(in_range, dx, dy, type one-hot)``, there when in range).

        Examples:
            >>> cfg = NavigationConfig(robot_types=("epuck",), start_positions=((0.0, 0.0),))
            >>> cfg.observation_entities()["targets"]
            EntitySlots(start=8, count=8, size=3, presence=2, first_action=None)
        """
        layout = self.observation_layout()
        return {
            "self": EntitySlots(0, 1, layout["velocity"].stop),
            "ranges": EntitySlots(layout["ranges"].start, 1, self.n_rays),
            "targets": EntitySlots(layout["targets"].start, self.max_targets, 3, presence=2),
            "teammates": EntitySlots(
                layout["teammates"].start, self.max_robots - 1, 3 + len(TYPE_NAMES), presence=0
            ),
        }

    @property
    def obs_dim(self) -> int:
        """Per-robot observation size ``F``."""
        return self.observation_layout()["teammates"].stop

    def state_layout(self) -> dict[str, slice]:
        """Where each part sits in the global state vector of size :attr:`state_dim`.

        * ``robots``: ``max_robots`` x ``(alive, is_turtlebot3, is_epuck, x, y, cos, sin, v, omega)``;
        * ``targets``: ``max_targets`` x ``(x, y, valid, covered)``;
        * ``time``: elapsed steps / ``max_steps``.

        Examples:
            >>> cfg = NavigationConfig(robot_types=("epuck",), start_positions=((0.0, 0.0),))
            >>> cfg.state_layout()["time"]
            slice(104, 105, None)
        """
        robots = (1 + len(TYPE_NAMES) + 6) * self.max_robots
        targets = 4 * self.max_targets
        return {
            "robots": slice(0, robots),
            "targets": slice(robots, robots + targets),
            "time": slice(robots + targets, robots + targets + 1),
        }

    @property
    def state_dim(self) -> int:
        """Global state size ``S``."""
        return self.state_layout()["time"].stop


def clearance(ob: BoxObstacle | CircleObstacle, points: np.ndarray) -> np.ndarray:
    """Signed distance (m) from each ``[K, 2]`` point to an obstacle's surface (negative inside).

    Examples:
        >>> clearance(CircleObstacle((0.0, 0.0), 0.5), np.array([[1.0, 0.0], [0.0, 0.25]])).tolist()
        [0.5, -0.25]
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if isinstance(ob, CircleObstacle):
        return np.hypot(points[:, 0] - ob.center[0], points[:, 1] - ob.center[1]) - ob.radius
    c, s = math.cos(ob.angle), math.sin(ob.angle)
    dx, dy = points[:, 0] - ob.center[0], points[:, 1] - ob.center[1]
    lx = np.abs(c * dx + s * dy) - ob.size[0] / 2
    ly = np.abs(-s * dx + c * dy) - ob.size[1] / 2
    outside = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
    return np.where(outside > 0, outside, np.maximum(lx, ly))
