"""Unit types and the fixed rules constants of the skirmish battles.

Numbers are SMAC's / StarCraft II's (LotV, "Faster" game speed, so seconds are real-time seconds at
22.4 game loops per second), as collected in ``reference/envs.md`` section 1.

Examples:
    >>> from c3f.envs.skirmish.units import STALKER, ZEALOT, UNIT_TYPES, hit_damage
    >>> STALKER.hp, STALKER.shield, ZEALOT.attacks
    (80.0, 80.0, 2)
    >>> hit_damage(STALKER, STALKER), hit_damage(STALKER, ZEALOT), hit_damage(ZEALOT, STALKER)
    (18.0, 13.0, 8.0)
    >>> list(UNIT_TYPES)
    ['stalker', 'zealot']
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "GAME_LOOPS_PER_SECOND",
    "LOOPS_PER_STEP",
    "MIN_HIT_DAMAGE",
    "MOVE_AMOUNT",
    "SCAN_RANGE",
    "SHIELD_REGEN_DELAY",
    "SHIELD_REGEN_RATE",
    "SHOOT_RANGE",
    "SIGHT_RANGE",
    "STALKER",
    "STEP_SECONDS",
    "UNIT_TYPES",
    "UnitType",
    "ZEALOT",
    "hit_damage",
]

#: StarCraft II game loops per real-time second at "Faster" speed.
GAME_LOOPS_PER_SECOND = 22.4
#: SMAC's ``step_mul``: game loops per env step.
LOOPS_PER_STEP = 8
#: The one time scale of the env: every step advances the battle by this many seconds (0.357 s).
STEP_SECONDS = LOOPS_PER_STEP / GAME_LOOPS_PER_SECOND
#: Units see other units strictly closer than this (centre to centre), SMAC's ``unit_sight_range``.
SIGHT_RANGE = 9.0
#: An ally may be ordered to attack an enemy at most this far away (centre to centre), SMAC's shoot range.
SHOOT_RANGE = 6.0
#: A move order targets the point this far away in the chosen direction (SMAC's ``move_amount``).
MOVE_AMOUNT = 2.0
#: The built-in AI's acquisition range: an attack-moving enemy picks up allies whose centre is within
#: ``SCAN_RANGE + ally radius`` (smaclite's ``minimum_scan_range``).
SCAN_RANGE = 5.0
#: Shields regenerate at this rate (per second) ...
SHIELD_REGEN_RATE = 2.0
#: ... once the unit has taken no damage for this many seconds.
SHIELD_REGEN_DELAY = 10.0
#: StarCraft II's floor on the hit-point damage of a hit that gets through the shield.
MIN_HIT_DAMAGE = 0.5


@dataclass(frozen=True)
class UnitType:
    """The stats of one unit type.

    Args:
        name: the type's name, also its key in :data:`UNIT_TYPES`.
        hp: maximum hit points.
        shield: maximum shield points (absorb damage before hit points, ignoring armor).
        armor: subtracted from the hit-point part of every hit.
        damage: damage of one hit.
        attacks: hits per attack (the zealot strikes twice).
        cooldown: seconds between attacks.
        attack_range: weapon range, from the attacker's edge to the target's edge (melee: 0.1).
        speed: movement speed, map units per second.
        radius: collision radius.
        armored: whether the unit has the ARMORED attribute.
        bonus_vs_armored: extra damage per hit against ARMORED targets.
        cooldown_norm: SMAC's normaliser of the weapon cooldown in the state, in game loops.

    Examples:
        >>> ZEALOT.damage * ZEALOT.attacks / ZEALOT.cooldown  # damage per second before armor
        18.6046511627907
    """

    name: str
    hp: float
    shield: float
    armor: float
    damage: float
    attacks: int
    cooldown: float
    attack_range: float
    speed: float
    radius: float
    armored: bool
    bonus_vs_armored: float
    cooldown_norm: float


STALKER = UnitType(
    name="stalker",
    hp=80.0,
    shield=80.0,
    armor=1.0,
    damage=13.0,
    attacks=1,
    cooldown=1.34,
    attack_range=6.0,
    speed=4.13,
    radius=0.625,
    armored=True,
    bonus_vs_armored=5.0,
    cooldown_norm=35.0,
)
ZEALOT = UnitType(
    name="zealot",
    hp=100.0,
    shield=50.0,
    armor=1.0,
    damage=8.0,
    attacks=2,
    cooldown=0.86,
    attack_range=0.1,
    speed=3.15,
    radius=0.5,
    armored=False,
    bonus_vs_armored=0.0,
    cooldown_norm=22.0,
)

#: Unit types by name; the order is the order of the unit-type one-hot in observations and states
#: (stalker = ``[1, 0]``, zealot = ``[0, 1]``) and of ``("agents", "robot_type")``.
UNIT_TYPES: dict[str, UnitType] = {"stalker": STALKER, "zealot": ZEALOT}


def hit_damage(attacker: UnitType, target: UnitType) -> float:
    """The damage of one hit of ``attacker`` on ``target`` before shields and armor.

    Args:
        attacker: the attacking unit type.
        target: the target's unit type.

    Examples:
        >>> hit_damage(STALKER, STALKER)  # 13 + 5 against ARMORED
        18.0
    """
    return attacker.damage + (attacker.bonus_vs_armored if target.armored else 0.0)
