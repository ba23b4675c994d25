"""The skirmish scenario: a frozen, picklable description of one battle setting (a task config).

Examples:
    >>> from c3f.envs.skirmish.scenario import SkirmishScenario
    >>> s = SkirmishScenario.from_name("1s4z_vs_2s3z")
    >>> s.allies, s.name, s.n_allies, s.n_enemies
    (('stalker', 'zealot', 'zealot', 'zealot', 'zealot'), '1s4z_vs_2s3z', 5, 5)
    >>> s.with_ally_type(0, "zealot").name
    '0s5z_vs_2s3z'
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from c3f._checks import check_fields
from c3f.envs.registry import replace_slot_type
from c3f.envs.skirmish.units import UNIT_TYPES

__all__ = ["SkirmishScenario"]

_NAME = re.compile(r"^(\d+)s(\d+)z_vs_(\d+)s(\d+)z$")


def _team(value: Any, arg: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) == 0:
        raise ValueError(
            f"{arg}={value!r}; expected a non-empty sequence of unit names from {list(UNIT_TYPES)}"
        )
    bad = [v for v in value if v not in UNIT_TYPES]
    if bad:
        raise ValueError(
            f"{arg}={tuple(value)!r} has unknown unit types {bad}; expected names from {list(UNIT_TYPES)}"
        )
    return tuple(value)


def _point(
    value: Any,
    arg: str,
    size: tuple[float, float],
    walkable: tuple[tuple[float, float], tuple[float, float]],
) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{arg}={value!r}; expected an (x, y) pair of numbers") from None
    if not (0.0 <= x <= size[0] and 0.0 <= y <= size[1]):
        raise ValueError(
            f"{arg}={value!r} lies outside the map; expected 0 <= x <= {size[0]} and 0 <= y <= {size[1]}"
        )
    (x0, x1), (y0, y1) = walkable
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        raise ValueError(
            f"{arg}={value!r} is not walkable; expected {x0:g} <= x <= {x1:g} and {y0:g} <= y <= {y1:g} "
            "(walkable)"
        )
    return (x, y)


def _rectangle(value: Any, size: tuple[float, float]) -> tuple[tuple[float, float], tuple[float, float]]:
    """The walkable rectangle ``((x_min, x_max), (y_min, y_max))`` inside the map (None: all of it)."""
    if value is None:
        return ((0.0, size[0]), (0.0, size[1]))
    try:
        (x0, x1), (y0, y1) = ((float(a), float(b)) for a, b in value)
    except (TypeError, ValueError):
        raise ValueError(f"walkable={value!r}; expected None or ((x_min, x_max), (y_min, y_max))") from None
    if not (0.0 <= x0 < x1 <= size[0] and 0.0 <= y0 < y1 <= size[1]):
        raise ValueError(
            f"walkable={value!r}; expected 0 <= x_min < x_max <= {size[0]} and 0 <= y_min < y_max <= {size[1]}"
        )
    return ((x0, x1), (y0, y1))


@dataclass(frozen=True)
class SkirmishScenario:
    """One battle setting: the two teams, the map, the episode limit and the reward constants.

    The map is SMAC's 2s3z arena as smaclite lays it out: 32 x 32 with its SIMPLE terrain, a
    walkable band ``8 <= y < 24`` across the whole width (``walkable``); allies spawn in a grid
    around ``ally_spawn``, enemies in the mirrored grid around ``enemy_spawn``, and the enemies
    attack-move to ``attack_point``.

    Args:
        allies: the unit type of every allied slot, e.g. ``("stalker", "stalker", "zealot", ...)``.
        enemies: the unit type of every enemy slot.
        episode_limit: steps after which the episode is truncated (SMAC: 120 for 2s3z).
        map_size: ``(width, height)`` of the arena in map units.
        walkable: the walkable rectangle ``((x_min, x_max), (y_min, y_max))`` (smaclite's SIMPLE
            terrain by default); units stay inside it (their centres a radius from its edges) and
            a move is available only if the point 1 unit ahead is inside it (SMAC's pathing-grid
            probe). None: the whole map.
        ally_spawn: centre of the allied formation: smaclite's grid, ``ceil(sqrt(n))`` units per
            row in slot order, touching (0.05 apart), filled from the bottom-left corner.
        enemy_spawn: centre of the enemy formation, the same grid mirrored through its centre
            (filled from the top-right), so that equal teams face each other symmetrically.
        attack_point: where the enemy AI attack-moves to (default: ``ally_spawn``).
        spawn_noise: every unit's spawn point is shifted by an offset drawn uniformly from
            ``[-spawn_noise, spawn_noise]^2`` (the only randomness of the env; 0 for fixed spawns).
        ally_positions: explicit spawn points, one per ally, instead of the formation.
        enemy_positions: explicit spawn points, one per enemy.
        substeps: integration ticks per env step, each ``STEP_SECONDS / substeps`` long. The
            default 8 is SC2's own clock (one tick per game loop, 22.4 Hz): the built-in AI reacts,
            and idle allies wait for their next order, on that clock. Fewer ticks run
            proportionally faster but bias battles toward the agents (the time an ally idles after
            its target dies, and the AI's reaction time, grow with the tick), so win rates measured
            at different ``substeps`` are not comparable.
        reward_only_positive: SMAC's flag; ``False`` (the paper's choice) subtracts damage taken.
        reward_death_value: reward per enemy killed (and, times ``reward_negative_scale``, the
            penalty per ally lost).
        reward_win: bonus for winning.
        reward_defeat: bonus (usually <= 0) for losing.
        reward_negative_scale: weight of the damage-taken terms.
        reward_scale: divide every reward by ``max_reward / reward_scale_rate`` as SMAC does.
        reward_scale_rate: see ``reward_scale``.
        obs_last_action: append every visible ally's last action (one-hot) to its observation
            features (SMAC's ``obs_last_action``; off by default, as in SMAC).
        state_last_action: append every ally's last action (one-hot) to the state (SMAC default).

    Examples:
        >>> s = SkirmishScenario(allies=("stalker", "zealot"), enemies=("zealot",), episode_limit=60)
        >>> s.name, s.n_allies, s.n_enemies, s.substeps
        ('1s1z_vs_0s1z', 2, 1, 8)
        >>> SkirmishScenario(allies=("stalker",), enemies=("marine",))
        Traceback (most recent call last):
        ...
        ValueError: enemies=('marine',) has unknown unit types ['marine']; expected names from ['stalker', 'zealot']
    """

    allies: tuple[str, ...]
    enemies: tuple[str, ...]
    episode_limit: int = 120
    map_size: tuple[float, float] = (32.0, 32.0)
    walkable: tuple[tuple[float, float], tuple[float, float]] | None = ((0.0, 32.0), (8.0, 24.0))
    ally_spawn: tuple[float, float] = (9.0, 16.0)
    enemy_spawn: tuple[float, float] = (23.0, 16.0)
    attack_point: tuple[float, float] | None = None
    spawn_noise: float = 0.5
    ally_positions: tuple[tuple[float, float], ...] | None = None
    enemy_positions: tuple[tuple[float, float], ...] | None = None
    substeps: int = 8
    reward_only_positive: bool = False
    reward_death_value: float = 10.0
    reward_win: float = 200.0
    reward_defeat: float = 0.0
    reward_negative_scale: float = 0.5
    reward_scale: bool = True
    reward_scale_rate: float = 20.0
    obs_last_action: bool = False
    state_last_action: bool = True

    def __post_init__(self) -> None:
        # Normalise sequences to tuples so that configs are hashable, comparable and picklable.
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        put("allies", _team(self.allies, "allies"))
        put("enemies", _team(self.enemies, "enemies"))
        if (
            not isinstance(self.episode_limit, int)
            or isinstance(self.episode_limit, bool)
            or self.episode_limit < 1
        ):
            raise ValueError(f"episode_limit={self.episode_limit!r}; expected an int >= 1")
        if not isinstance(self.substeps, int) or isinstance(self.substeps, bool) or self.substeps < 1:
            raise ValueError(f"substeps={self.substeps!r}; expected an int >= 1")
        try:
            w, h = (float(v) for v in self.map_size)
        except (TypeError, ValueError):
            raise ValueError(
                f"map_size={self.map_size!r}; expected a (width, height) pair of numbers"
            ) from None
        if not (w > 0 and h > 0 and math.isfinite(w) and math.isfinite(h)):
            raise ValueError(f"map_size={self.map_size!r}; expected a finite, positive width and height")
        put("map_size", (w, h))
        put("walkable", _rectangle(self.walkable, (w, h)))
        area = self.walkable
        put("ally_spawn", _point(self.ally_spawn, "ally_spawn", (w, h), area))
        put("enemy_spawn", _point(self.enemy_spawn, "enemy_spawn", (w, h), area))
        if self.attack_point is not None:
            put("attack_point", _point(self.attack_point, "attack_point", (w, h), area))
        check_fields(self, "nonnegative_real", "spawn_noise", "reward_negative_scale", "reward_death_value")
        for arg, team in (("ally_positions", self.allies), ("enemy_positions", self.enemies)):
            value = getattr(self, arg)
            if value is None:
                continue
            if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != len(team):
                raise ValueError(f"{arg}={value!r}; expected {len(team)} (x, y) points, one per unit")
            put(arg, tuple(_point(p, f"{arg}[{i}]", (w, h), area) for i, p in enumerate(value)))
        check_fields(self, "positive_real", "reward_scale_rate")
        check_fields(self, "real", "reward_win", "reward_defeat")
        check_fields(
            self, "bool", "reward_only_positive", "reward_scale", "obs_last_action", "state_last_action"
        )

    @classmethod
    def from_name(cls, name: str, **kwargs: Any) -> SkirmishScenario:
        """The scenario of a SMAC-style name ``"<a>s<b>z_vs_<c>s<d>z"`` (stalkers first, as SMAC sorts them).

        Args:
            name: e.g. ``"2s3z_vs_2s4z"``.
            **kwargs: any other field of :class:`SkirmishScenario`.

        Examples:
            >>> SkirmishScenario.from_name("2s3z_vs_2s4z", episode_limit=150).enemies
            ('stalker', 'stalker', 'zealot', 'zealot', 'zealot', 'zealot')
        """
        match = _NAME.match(name) if isinstance(name, str) else None
        if match is None:
            raise ValueError(f"name={name!r}; expected '<a>s<b>z_vs_<c>s<d>z', e.g. '2s3z_vs_2s3z'")
        a_s, a_z, e_s, e_z = (int(g) for g in match.groups())
        return cls(
            allies=("stalker",) * a_s + ("zealot",) * a_z,
            enemies=("stalker",) * e_s + ("zealot",) * e_z,
            **kwargs,
        )

    @property
    def name(self) -> str:
        """The SMAC-style name of the team compositions.

        Examples:
            >>> SkirmishScenario(allies=("zealot", "stalker"), enemies=("stalker",)).name
            '1s1z_vs_1s0z'
        """

        def short(team: tuple[str, ...]) -> str:
            return f"{team.count('stalker')}s{team.count('zealot')}z"

        return f"{short(self.allies)}_vs_{short(self.enemies)}"

    @property
    def n_allies(self) -> int:
        """Number of allied units.

        Examples:
            >>> SkirmishScenario.from_name("2s3z_vs_2s4z").n_allies
            5
        """
        return len(self.allies)

    @property
    def n_enemies(self) -> int:
        """Number of enemy units.

        Examples:
            >>> SkirmishScenario.from_name("2s3z_vs_2s4z").n_enemies
            6
        """
        return len(self.enemies)

    def with_ally_type(self, slot: int, new_type: str) -> SkirmishScenario:
        """This scenario with the allied unit in ``slot`` replaced by a ``new_type`` unit.

        Args:
            slot: the allied slot, ``0 <= slot < n_allies``.
            new_type: a unit name from :data:`~c3f.envs.skirmish.units.UNIT_TYPES`.

        Examples:
            >>> SkirmishScenario.from_name("2s3z_vs_2s3z").with_ally_type(4, "stalker").allies
            ('stalker', 'stalker', 'zealot', 'zealot', 'stalker')
        """
        return replace_slot_type(self, "allies", slot, new_type, UNIT_TYPES)
