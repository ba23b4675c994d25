"""Scripted reference policies for the skirmish battles, and their outcomes.

They read the battle core directly (positions, health: privileged information an RL agent does
not get) and return one action per allied slot, always one the action mask allows:

* :func:`attack_nearest`: every ally attacks the nearest enemy it may attack (within shoot range);
  with none, it walks toward the nearest live enemy;
* :func:`focus_fire`: every ally that can attacks the same enemy, the attackable one with the
  least hit points + shield left (ties: the lowest slot); the others walk toward it (or toward the
  nearest live enemy when nobody can attack);
* :func:`random_actions`: a uniformly random available action per ally.

:func:`play` runs a policy on battles of a scenario and returns the win rate, the draws and
time-outs, and the allied health lost; it is how the rules are checked against what these
policies do in SMAC / smaclite (``tests/envs/test_skirmish_rules.py``).
:func:`scripted_references` plays the three on fixed battles, the references of a learning curve.

Examples:
    >>> from c3f.envs.skirmish.scenario import SkirmishScenario
    >>> out = play(SkirmishScenario.from_name("2s3z_vs_2s3z"), focus_fire, battles=4, seed=0)
    >>> sorted(out)
    ['ally_hp_loss', 'draw_rate', 'steps', 'timeout_rate', 'win_rate']
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from c3f.envs.skirmish.core import N_ACTIONS_NO_ATTACK, SkirmishCore
from c3f.envs.skirmish.scenario import SkirmishScenario

__all__ = ["attack_nearest", "focus_fire", "play", "random_actions", "scripted_references"]

_STOP = 1
# (axis, sign) of the moves north, south, east, west: actions 2..5
_MOVES = ((1, 1.0), (1, -1.0), (0, 1.0), (0, -1.0))


def _enemy_distances(core: SkirmishCore) -> torch.Tensor:
    """``[B, N, M]`` centre distances from every ally to every enemy, inf to a dead enemy."""
    n = core.n_allies
    d = torch.cdist(core.pos[:, :n], core.pos[:, n:])
    return d.masked_fill(~(core.hp[:, None, n:] > 0), math.inf)


def _walk_toward(core: SkirmishCore, goal: torch.Tensor) -> torch.Tensor:
    """``[B, N]`` the available move that closes most of the distance to ``goal`` (``[B, N, 2]``):
    along the axis of the larger gap first, else the other axis, else stop."""
    n = core.n_allies
    delta = goal - core.pos[:, :n]
    gain = torch.stack([delta[..., axis] * sign for axis, sign in _MOVES], -1)  # [B, N, 4]
    gain = gain.masked_fill(~core.action_mask[..., 2:6] | (gain <= 0), -math.inf)
    best_gain, best = gain.max(-1)
    return torch.where(best_gain > -math.inf, best + 2, _STOP)


def _act(core: SkirmishCore, attack: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Attack ``attack`` (``[B, N]`` enemy index, -1 none), else walk toward ``goal``; the dead no-op."""
    actions = torch.where(attack >= 0, N_ACTIONS_NO_ATTACK + attack, _walk_toward(core, goal))
    return torch.where(core.hp[:, : core.n_allies] > 0, actions, 0)


def _nearest_live_enemy(core: SkirmishCore, d: torch.Tensor) -> torch.Tensor:
    """``[B, N, 2]`` the position of each ally's nearest live enemy (its own position if none)."""
    n = core.n_allies
    nearest = d.argmin(-1)
    goal = core.pos[:, n:].gather(1, nearest.unsqueeze(-1).expand(-1, -1, 2))
    return torch.where(torch.isfinite(d.min(-1).values).unsqueeze(-1), goal, core.pos[:, :n])


def attack_nearest(core: SkirmishCore) -> torch.Tensor:
    """``[B, N]``: attack the nearest attackable enemy, else walk toward the nearest live enemy."""
    d = _enemy_distances(core)
    attackable = core.action_mask[..., N_ACTIONS_NO_ATTACK:]
    near_d, near = d.masked_fill(~attackable, math.inf).min(-1)
    return _act(core, torch.where(torch.isfinite(near_d), near, -1), _nearest_live_enemy(core, d))


def focus_fire(core: SkirmishCore) -> torch.Tensor:
    """``[B, N]``: everyone who can attacks the weakest enemy that any ally can attack."""
    n = core.n_allies
    d = _enemy_distances(core)
    attackable = core.action_mask[..., N_ACTIONS_NO_ATTACK:]  # [B, N, M]
    health = (core.hp[:, n:] + core.shield[:, n:]).masked_fill(~attackable.any(1), math.inf)  # [B, M]
    weakest_health, weakest = health.min(-1)  # [B]
    focus = torch.where(torch.isfinite(weakest_health), weakest, -1)
    can = attackable.gather(-1, focus.clamp(min=0)[:, None, None].expand(-1, n, 1)).squeeze(-1)
    attack = torch.where(can & (focus >= 0).unsqueeze(-1), focus.unsqueeze(-1), -1)
    focus_pos = core.pos[torch.arange(core.batch_size), n + focus.clamp(min=0)]  # [B, 2]
    goal = torch.where((focus >= 0)[:, None, None], focus_pos.unsqueeze(1), _nearest_live_enemy(core, d))
    return _act(core, attack, goal)


def random_actions(core: SkirmishCore, generator: torch.Generator) -> torch.Tensor:
    """``[B, N]``: a uniformly random available action of every ally (from ``generator``)."""
    weights = core.action_mask.flatten(0, 1).float()
    return torch.multinomial(weights, 1, generator=generator).view(core.batch_size, core.n_allies)


def play(
    scenario: SkirmishScenario,
    policy: Callable[[SkirmishCore], torch.Tensor],
    *,
    battles: int,
    seed: int,
) -> dict[str, float]:
    """``policy`` (called as ``policy(core)``) on ``battles`` battles seeded ``seed, seed + 1, ...``.

    Returns:
        ``win_rate``, ``draw_rate`` (both teams dead), ``timeout_rate`` (the episode limit),
        ``ally_hp_loss`` (mean fraction of the allies' hit points + shields lost) and ``steps``
        (mean episode length).
    """
    core = SkirmishCore(scenario, batch_size=battles, seed=seed)
    steps = torch.zeros(battles)
    while not bool(core.done.all()):
        steps += ~core.done
        core.step(policy(core))
    ended = core.terminated
    both_dead = ~core.alive.any(-1) & ~(core.hp[:, core.n_allies :] > 0).any(-1)
    return {
        "win_rate": float(core.won.float().mean()),
        "draw_rate": float((ended & both_dead).float().mean()),
        "timeout_rate": float(core.truncated.float().mean()),
        "ally_hp_loss": float(core.ally_hp_loss.mean()),
        "steps": float(steps.mean()),
    }


def scripted_references(
    scenario: SkirmishScenario, *, battles: int, seed: int
) -> dict[str, dict[str, float]]:
    """The win rate and allied health lost of random, attack-nearest and focus fire on the battles
    seeded ``seed, seed + 1, ...`` (:func:`play`; random actions from a generator seeded 0).

    Examples:
        >>> refs = scripted_references(SkirmishScenario.from_name("2s3z_vs_2s3z"), battles=2, seed=0)
        >>> list(refs), sorted(refs["random"])
        (['random', 'attack-nearest', 'focus fire'], ['ally_hp_loss', 'win'])
    """
    generator = torch.Generator().manual_seed(0)
    policies = {
        "random": lambda core: random_actions(core, generator),
        "attack-nearest": attack_nearest,
        "focus fire": focus_fire,
    }
    out = {}
    for name, policy in policies.items():
        played = play(scenario, policy, battles=battles, seed=seed)
        out[name] = {"win": played["win_rate"], "ally_hp_loss": played["ally_hp_loss"]}
    return out
