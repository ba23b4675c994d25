"""The skirmish rules that follow SMAC / smaclite (issue 12, section 1), each against an oracle.

* the enemy AI's targets, tick by tick, against an independent re-statement of smaclite's
  attack-move (``AttackMoveCommand``: keep a target in reach or one whose order names you, else
  the nearest ally in scan range, else an ally ordered to attack you);
* the SIMPLE terrain: every unit inside the walkable band, the move mask SMAC's probe;
* the spawn grid, computed by hand;
* the outcome of a step that kills both teams: a draw, as SMAC's ``update_units``;
* scripted policies on 2s3z and 1s4z_vs_2s3z: what the rules imply for them.
"""

import math

import numpy as np
import pytest
import torch

from c3f.envs.skirmish.core import SkirmishCore
from c3f.envs.skirmish.policies import attack_nearest, focus_fire, play, random_actions
from c3f.envs.skirmish.scenario import SkirmishScenario
from c3f.envs.skirmish.units import SCAN_RANGE, UNIT_TYPES

STOP, ATTACK_0 = 1, 6


def expected_enemy_targets(before_target, orders, dist, alive, reach, radius, n):
    """smaclite's attack-move for every enemy of every battle, from the tick's start distances,
    the alive flags after its attacks and the allies' orders (``[B, N]`` enemy index, -1 none)."""
    b_count, u = alive.shape
    out = np.full((b_count, u - n), -1)
    for b in range(b_count):
        ordered = {  # enemy -> allies whose order names it (orders lapse with a dead target)
            e: [a for a in range(n) if alive[b, a] and orders[b, a] == e and alive[b, n + e]]
            for e in range(u - n)
        }
        for e in range(u - n):
            if not alive[b, n + e]:
                continue
            cur = before_target[b, n + e]
            in_reach = cur >= 0 and dist[b, n + e, cur] <= reach[n + e] + radius[cur]
            if cur >= 0 and alive[b, cur] and (in_reach or cur in ordered[e]):
                out[b, e] = cur
                continue
            in_scan = [a for a in range(n) if alive[b, a] and dist[b, n + e, a] < SCAN_RANGE + radius[a]]
            if in_scan:
                out[b, e] = min(in_scan, key=lambda a: dist[b, n + e, a])
            elif ordered[e]:
                out[b, e] = min(ordered[e])
    return out


@pytest.mark.parametrize("name", ["2s3z_vs_2s3z", "1s4z_vs_2s3z"])
def test_enemy_targets_follow_smaclites_attack_move(name):
    # One tick per step: the oracle sees exactly the distances and deaths the tick saw.
    core = SkirmishCore(SkirmishScenario.from_name(name, substeps=1), batch_size=16, seed=5)
    n = core.n_allies
    g = torch.Generator().manual_seed(2)
    reach, radius = core._reach.numpy(), core._radius.numpy()
    seen = {"keep_in_reach": 0, "keep_ordered": 0, "scan": 0, "ordered_from_afar": 0}
    for _ in range(300):
        # attack-nearest half of the time, so that orders from far away (up to range 6) happen
        actions = attack_nearest(core) if bool(torch.rand((), generator=g) < 0.5) else random_actions(core, g)
        before = core.target.numpy().copy()
        dist = core._dist.permute(2, 0, 1).numpy().copy()  # the core keeps them units first
        orders = np.where(actions.numpy() >= ATTACK_0, actions.numpy() - ATTACK_0, -1)
        running = ~core.done.numpy()
        core.step(actions)
        alive = (core.hp > 0).numpy()
        expected = expected_enemy_targets(before, orders, dist, alive, reach, radius, n)
        got = core.target[:, n:].numpy()
        assert (got[running] == expected[running]).all()
        for b in np.flatnonzero(running):
            for e in range(core.n_enemies):
                t, cur = got[b, e], before[b, n + e]
                if t < 0:
                    continue
                if t == cur and dist[b, n + e, t] <= reach[n + e] + radius[t]:
                    seen["keep_in_reach"] += 1
                elif t == cur:
                    seen["keep_ordered"] += 1
                elif dist[b, n + e, t] < SCAN_RANGE + radius[t]:
                    seen["scan"] += 1
                else:
                    seen["ordered_from_afar"] += 1
        if core.done.any():
            core.reset(core.done)
    assert all(count > 0 for count in seen.values()), seen


def test_units_stay_in_the_walkable_band_and_moves_out_of_it_are_masked():
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=16, seed=0)
    g = torch.Generator().manual_seed(0)
    radius = core._radius
    for _ in range(200):
        core.step(random_actions(core, g))
        alive = core.hp > 0
        y = core.pos[..., 1]
        assert bool(((y >= 8 + radius - 1e-5) & (y <= 24 - radius + 1e-5) | ~alive).all())
        if core.done.any():
            core.reset(core.done)
    # an ally walking north stops a radius short of the band's edge, and north is then masked
    scenario = SkirmishScenario(
        allies=("stalker",),
        enemies=("zealot",),
        ally_positions=((16, 21),),
        enemy_positions=((30, 9),),
        attack_point=(30, 9),
        spawn_noise=0.0,
    )
    core = SkirmishCore(scenario)
    for _ in range(6):
        core.step(torch.tensor([[2 if core.action_mask[0, 0, 2] else STOP]]))
    assert core.pos[0, 0, 1].item() == pytest.approx(24 - 0.625)
    assert not core.action_mask[0, 0, 2] and core.action_mask[0, 0, 3]  # SMAC: y + 1 >= 24 is not walkable


def test_the_spawn_grids_by_hand():
    # 2s3z: 3 per row (ceil sqrt 5), radii 0.625 / 0.5, gaps 0.05. Width 1.25 + 1.25 + 1 = 3.5;
    # height 2 (0.625 + 0.5 + 0) + 2 x 0.05 = 2.35 (the third, empty row counts, as in smaclite).
    # Allies from (9 - 1.75, 16 - 1.175): row 0 at y = 15.45, x = 7.875, 9.175, 10.35;
    # row 1 at y = 15.45 + 0.625 + 0.05 + 0.5 = 16.625, x = 7.75, 8.8. Enemies: point-mirrored about (23, 16).
    allies = [(7.875, 15.45), (9.175, 15.45), (10.35, 15.45), (7.75, 16.625), (8.8, 16.625)]
    enemies = [(24.125, 16.55), (22.825, 16.55), (21.65, 16.55), (24.25, 15.375), (23.2, 15.375)]
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z", spawn_noise=0.0))
    assert core.pos[0].flatten().tolist() == pytest.approx(np.ravel(allies + enemies).tolist(), abs=1e-5)
    # 1s4z: the stalker first, then zealots: row 0 = S, Z, Z; row 1 = Z, Z
    core = SkirmishCore(SkirmishScenario.from_name("1s4z_vs_2s3z", spawn_noise=0.0))
    s, z = UNIT_TYPES["stalker"].radius, UNIT_TYPES["zealot"].radius
    x0 = 9 - (2 * s + 4 * z) / 2
    y0 = 16 - (2 * (s + z) + 2 * 0.05) / 2 + s
    row0 = [x0 + s, x0 + 2 * s + 0.05 + z, x0 + 2 * s + 0.05 + 2 * z + 0.05 + z]
    assert core.pos[0, :3, 0].tolist() == pytest.approx(row0, abs=1e-5)
    assert core.pos[0, :3, 1].tolist() == pytest.approx([y0] * 3, abs=1e-5)
    assert core.pos[0, 3:5, 1].tolist() == pytest.approx([y0 + s + 0.05 + z] * 2, abs=1e-5)


def test_both_teams_dead_in_one_step_is_a_draw():
    """Two stalkers 5 apart (inside the enemy's scan range 5.625): the enemy acquires the ally in
    the first tick and fires from the second; the ally, ordered to attack in the second, fires
    then too. Same unit, same damage, same cooldown: both die in the same tick -- SMAC's draw."""
    scenario = SkirmishScenario(
        allies=("stalker",),
        enemies=("stalker",),
        ally_positions=((10, 16),),
        enemy_positions=((15, 16),),
        attack_point=(15, 16),
        spawn_noise=0.0,
        substeps=1,
    )
    core = SkirmishCore(scenario)
    out = core.step(torch.tensor([[STOP]]))
    assert core.target[0, 1].item() == 0
    total = out["reward"].item()
    while not core.done.any():
        out = core.step(torch.tensor([[ATTACK_0]]))
        total += out["reward"].item()
    assert core.terminated.item() and not core.won.item() and not out["won"].item()
    assert core.hp[0].tolist() == [0.0, 0.0]
    # no win bonus: dealt 160 + kill 10 - 0.5 x (160 + 10), over max_reward / 20
    assert total == pytest.approx((160 + 10 - 0.5 * 170) / ((10 + 200 + 160) / 20), abs=1e-4)


# The scripted policies (128 battles, seeds 0..127); docs/skirmish.md compares them with
# smaclite. What holds in both envs, and follows from the rules:
# * random allies never win: a random action attacks with probability ~(attackable)/(6 + attackable)
#   and walks about otherwise, against an AI that attacks every tick it has a target;
# * the walkable band keeps random walkers within the AI's reach, so time-outs are rare (3 %; 19 %
#   on the open 32 x 32 map, where units wandered out of every enemy's scan range);
# * attack-nearest wins most battles and never times out.
# The ranges are this core's measured win rates (regression anchors): the order of attack-nearest
# and focus fire depends on the collision model (smaclite's RVO2 against the push-apart here), see
# the doc.
OUTCOMES = {
    ("2s3z_vs_2s3z", "random"): (0.0, 0.0),
    ("2s3z_vs_2s3z", "attack_nearest"): (0.6, 0.9),
    ("2s3z_vs_2s3z", "focus_fire"): (0.3, 0.65),
    ("1s4z_vs_2s3z", "random"): (0.0, 0.0),
    ("1s4z_vs_2s3z", "attack_nearest"): (0.8, 1.0),
    ("1s4z_vs_2s3z", "focus_fire"): (0.65, 0.95),
}


@pytest.mark.parametrize(("name", "policy"), sorted(OUTCOMES))
def test_scripted_policies_on_2s3z_and_1s4z(name, policy):
    g = torch.Generator().manual_seed(0)
    act = {"attack_nearest": attack_nearest, "focus_fire": focus_fire}.get(
        policy, lambda c: random_actions(c, g)
    )
    out = play(SkirmishScenario.from_name(name), act, battles=128, seed=0)
    low, high = OUTCOMES[name, policy]
    assert low <= out["win_rate"] <= high, out
    if policy == "random":
        assert out["timeout_rate"] < 0.1 and out["ally_hp_loss"] > 0.9, out
    else:
        assert out["timeout_rate"] == 0.0, out
    assert math.isfinite(out["steps"])


@pytest.mark.slow
@pytest.mark.parametrize("batch_size", [8, 300])  # one graph per step / one per tick (B > 256)
def test_the_compiled_step_plays_the_eager_rules(batch_size):
    """``compile=True`` (up to ~2 min to compile): the same battles as the eager core, step by
    step from the same state, to float tolerance (the compiler reorders arithmetic)."""
    scenario = SkirmishScenario.from_name("1s4z_vs_2s3z")
    eager = SkirmishCore(scenario, batch_size=batch_size, seed=4)
    compiled = SkirmishCore(scenario, batch_size=batch_size, seed=4, compile=True)
    g = torch.Generator().manual_seed(0)
    for _ in range(60):
        actions = (
            attack_nearest(eager) if bool(torch.rand((), generator=g) < 0.5) else random_actions(eager, g)
        )
        for name in ("pos", "hp", "shield", "cooldown", "since_damage", "target", "moving", "move_goal"):
            getattr(compiled, name).copy_(getattr(eager, name))  # from the same state every step
        compiled._refresh()
        out_e, out_c = eager.step(actions), compiled.step(actions)
        for key in out_e:
            torch.testing.assert_close(out_c[key], out_e[key], rtol=1e-4, atol=1e-4)
        for name in ("pos", "hp", "shield", "cooldown", "observation", "state"):
            torch.testing.assert_close(getattr(compiled, name), getattr(eager, name), rtol=1e-4, atol=1e-4)
        for name in ("target", "action_mask", "adjacency", "alive"):
            assert torch.equal(getattr(compiled, name), getattr(eager, name)), name
        if eager.done.any():
            eager.reset(eager.done)
        for name in ("terminated", "truncated", "won", "step_count", "last_action", "fired_at"):
            getattr(compiled, name).copy_(getattr(eager, name))


@pytest.mark.slow
@pytest.mark.parametrize("batch_size", [8, 300])  # one graph per step / one per tick (B > 256)
def test_partial_resets_do_not_recompile_the_compiled_step(batch_size):
    """A reset of some battles hands the compiled step tensors of the layout it was compiled for
    (a stride mismatch recompiled the step after every partial reset: 70 env-steps/s at B = 64)."""
    core = SkirmishCore(
        SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=batch_size, seed=1, compile=True
    )
    g = torch.Generator().manual_seed(0)
    core.step(random_actions(core, g))  # compiles
    partial = 0
    with torch._dynamo.config.patch(error_on_recompile=True):
        for _ in range(200):
            core.step(random_actions(core, g))
            done = core.done
            if done.any():
                partial += int(not done.all())
                core.reset(done)
    assert partial >= 2


@pytest.mark.slow
@pytest.mark.parametrize("batch_size", [1, 8, 300])
def test_one_compiled_step_serves_every_setting_of_a_team_size(batch_size):
    """The settings of a protocol's sequence share their sizes (5 v 5 here): after the first step
    of the first, neither its later steps nor the other settings' cores compile again (a Python
    float per setting, and at B = 1 the strides of the state after a step, each recompiled it)."""
    g = torch.Generator().manual_seed(0)
    first = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=batch_size, compile=True)
    first.step(random_actions(first, g))  # compiles
    with torch._dynamo.config.patch(error_on_recompile=True):
        for name in ("2s3z_vs_2s3z", "3s2z_vs_3s2z", "1s4z_vs_1s4z"):
            core = (
                first
                if name == "2s3z_vs_2s3z"
                else SkirmishCore(
                    SkirmishScenario.from_name(name), batch_size=batch_size, seed=3, compile=True
                )
            )
            for _ in range(150):
                core.step(random_actions(core, g))
                if core.done.any():
                    core.reset(None if batch_size == 1 else core.done)


def test_compile_must_be_a_bool():
    with pytest.raises(ValueError, match="compile='yes'; expected a bool"):
        SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), compile="yes")


def test_the_torchrl_env_passes_compile_core_to_its_core():
    from c3f.envs.skirmish import SkirmishEnv

    assert SkirmishEnv("2s3z_vs_2s3z", compile_core=True).core.compiled
    assert not SkirmishEnv("2s3z_vs_2s3z").core.compiled
