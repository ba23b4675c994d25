"""Scripted policies (attack-nearest, focus fire, random) in this skirmish env and in smaclite,
side by side: win rate, time-out rate and mean episode steps (``docs/skirmish.md``).

smaclite is not on PyPI: ``pip install git+https://github.com/uoe-agents/smaclite`` (it needs
numpy, gymnasium, scikit-learn, rtree and pygame); without it only this env's column is printed.
The policies are written once per env against its own API, with the same decision rules as
``c3f.envs.skirmish.policies``.

Run: ``python benchmarks/scripted_vs_smaclite.py [--battles 32]``.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch
from common import machine_description

from c3f.envs.skirmish import policies
from c3f.envs.skirmish.scenario import SkirmishScenario

SCENARIOS = {"2s3z_vs_2s3z": ((2, 3), (2, 3)), "1s4z_vs_2s3z": ((1, 4), (2, 3))}
POLICIES = ("attack_nearest", "focus_fire", "random")
LIMIT = 120  # SMAC's episode limit of 2s3z, in both envs


def c3f_outcome(name: str, policy: str, battles: int) -> tuple[float, float, float]:
    g = torch.Generator().manual_seed(0)
    act = {
        "attack_nearest": policies.attack_nearest,
        "focus_fire": policies.focus_fire,
        "random": lambda core: policies.random_actions(core, g),
    }[policy]
    out = policies.play(SkirmishScenario.from_name(name, episode_limit=LIMIT), act, battles=battles, seed=0)
    return out["win_rate"], out["timeout_rate"], out["steps"]


def _smaclite_map(name: str):
    from smaclite.env.maps.map import Group, MapPreset
    from smaclite.env.units.unit_type import StandardUnit
    from smaclite.env.util.faction import Faction

    (a_s, a_z), (e_s, e_z) = SCENARIOS[name]
    groups = [
        Group(9, 16, Faction.ALLY, [(StandardUnit.STALKER, a_s), (StandardUnit.ZEALOT, a_z)]),
        Group(23, 16, Faction.ENEMY, [(StandardUnit.STALKER, e_s), (StandardUnit.ZEALOT, e_z)]),
    ]
    return dataclasses.replace(MapPreset.MAP_2S3Z.map_info, name=name, groups=groups)


def _walk(unit, goal, avail) -> int:
    """The available move (2..5: north, south, east, west) that closes most of the gap, else stop."""
    from smaclite.env.util.direction import Direction

    best, best_gain = 1, 0.0
    for direction in Direction:
        gain = float(np.dot(direction.dx_dy, goal - unit.pos))
        if avail[2 + direction.value] and gain > best_gain:
            best, best_gain = 2 + direction.value, gain
    return best


def _smaclite_actions(env, policy: str, rng: np.random.Generator) -> list[int]:
    avail = env.get_avail_actions()
    live = [e for e in env.enemies.values() if e.hp > 0]
    focus = None
    if policy == "focus_fire":
        candidates = [e for e in live if any(avail[i][6 + e.id_in_faction] for i in env.agents)]
        focus = min(candidates, key=lambda e: (e.hp + e.shield, e.id_in_faction), default=None)
    actions = []
    for i in range(env.n_agents):
        if i not in env.agents:
            actions.append(0)
            continue
        unit = env.agents[i]
        if policy == "random":
            actions.append(int(rng.choice(np.flatnonzero(avail[i]))))
        elif focus is not None:
            can = avail[i][6 + focus.id_in_faction]
            actions.append(6 + focus.id_in_faction if can else _walk(unit, focus.pos, avail[i]))
        else:
            attackable = [e for e in live if avail[i][6 + e.id_in_faction]]
            pool = attackable or live
            if not pool:
                actions.append(1)
                continue
            nearest = min(pool, key=lambda e: np.linalg.norm(e.pos - unit.pos))
            actions.append(6 + nearest.id_in_faction if attackable else _walk(unit, nearest.pos, avail[i]))
    return actions


def smaclite_outcome(name: str, policy: str, battles: int) -> tuple[float, float, float]:
    from smaclite.env.smaclite import SMACliteEnv

    wins, timeouts, steps_all = 0, 0, []
    for b in range(battles):
        env = SMACliteEnv(map_info=_smaclite_map(name), seed=b, render_mode=None)
        env.reset(seed=b)
        rng = np.random.default_rng(b)
        done, steps, info = False, 0, {}
        while not done and steps < LIMIT:
            _, _, done, _, info = env.step(_smaclite_actions(env, policy, rng))
            steps += 1
        wins += bool(done and info.get("battle_won"))
        timeouts += not done
        steps_all.append(steps)
    return wins / battles, timeouts / battles, float(np.mean(steps_all))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--battles", type=int, default=32)
    args = parser.parse_args()
    try:
        import smaclite  # noqa: F401

        have_smaclite = True
    except ImportError:
        have_smaclite = False
    print(machine_description())
    print(f"{args.battles} battles per cell; win rate / time-out rate / mean steps")
    print(f"{'scenario':<14} {'policy':<15} {'c3f':>22} {'smaclite':>22}")
    for name in SCENARIOS:
        for policy in POLICIES:
            ours = "{:.2f} / {:.2f} / {:.1f}".format(*c3f_outcome(name, policy, args.battles))
            theirs = (
                "{:.2f} / {:.2f} / {:.1f}".format(*smaclite_outcome(name, policy, args.battles))
                if have_smaclite
                else "(not installed)"
            )
            print(f"{name:<14} {policy:<15} {ours:>22} {theirs:>22}", flush=True)


if __name__ == "__main__":
    main()
