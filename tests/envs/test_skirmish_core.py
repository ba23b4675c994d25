"""Battle rules of the skirmish core, checked against hand-computed and independent oracles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from c3f.envs.skirmish.core import N_ACTIONS_NO_ATTACK, SkirmishCore, action_name, resolve_attacks
from c3f.envs.skirmish.scenario import SkirmishScenario
from c3f.envs.skirmish.units import STALKER, STEP_SECONDS, ZEALOT, hit_damage

STOP, NOOP, ATTACK_0 = 1, 0, 6


def duel_core(allies, enemies, ally_pos, enemy_pos, **kwargs) -> SkirmishCore:
    """A core of one battle with fixed spawns on an open map (no terrain); the enemies attack-move
    to their own first spawn."""
    kwargs.setdefault("attack_point", enemy_pos[0])
    kwargs.setdefault("walkable", None)
    scenario = SkirmishScenario(
        allies=allies,
        enemies=enemies,
        ally_positions=ally_pos,
        enemy_positions=enemy_pos,
        spawn_noise=0.0,
        **kwargs,
    )
    return SkirmishCore(scenario, batch_size=1)


def masked_random(mask: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Uniform random available actions (argmax of uniform noise over the allowed entries)."""
    return (torch.rand(mask.shape, generator=g) * mask).argmax(-1)


# ---------------------------------------------------------------------------- damage arithmetic
def sequential_hits(hp: float, shield: float, armor: float, hits: list[float]) -> tuple[float, float]:
    """Oracle: one hit after the other, SC2 style (shield first, no armor; then hp - armor, >= 0.5)."""
    for d in hits:
        absorbed = min(shield, d)
        shield -= absorbed
        rest = d - absorbed
        if rest > 0:
            hp = max(hp - max(rest - armor, 0.5), 0.0)
    return hp, shield


def attacks_on_one_target(hp, shield, armor, attackers):
    """resolve_attacks with attacker slots 0..k-1 (``(hit damage, hits)`` each) on unit k."""
    k = len(attackers)
    hp_t = torch.tensor([[100.0] * k + [hp]])
    sh_t = torch.tensor([[0.0] * k + [shield]])
    armor_t = torch.tensor([1.0] * k + [armor])
    target = torch.full((1, k + 1), k)
    dmg = torch.tensor([[d for d, _ in attackers] + [0.0]])
    n_hits = torch.tensor([[1.0] * k + [0.0], [float(h >= 2) for _, h in attackers] + [0.0]])
    # resolve_attacks takes units first: [U, B], armor [U, 1], hits [H, U, 1]
    new_hp, new_sh, by = resolve_attacks(hp_t.T, sh_t.T, armor_t[:, None], target.T, dmg.T, n_hits[..., None])
    new_hp, new_sh, by = new_hp.T, new_sh.T, by.T
    assert new_hp[0, :k].tolist() == [100.0] * k, "attackers must be untouched"
    return new_hp[0, k].item(), new_sh[0, k].item(), by[0].tolist()


@pytest.mark.parametrize(
    ("hp", "shield", "armor", "attackers", "expected"),
    [
        # a stalker shot (13 + 5 vs ARMORED) on a full stalker: the shield takes all 18
        (80, 80, 1, [(18, 1)], (80, 62)),
        # shield 5 left: 5 absorbed, the remaining 13 minus armor 1 hits the hit points
        (80, 5, 1, [(18, 1)], (68, 0)),
        # a zealot's double strike (8 x 2) on shield 4: 4 absorbed + (4 - 1), then 8 - 1
        (80, 4, 1, [(8, 2)], (70, 0)),
        # a stalker (13, no bonus vs LIGHT) on a zealot's last 11 shield: 11 absorbed, 2 - 1 to hp
        (100, 11, 1, [(13, 1)], (99, 0)),
        # two attackers on one target, in slot order: 18 (10 absorbed, 8 - 1), then 8 - 1 twice
        (80, 10, 1, [(18, 1), (8, 2)], (59, 0)),
        # SC2's 0.5 floor: 1.25 through the shield against armor 1
        (10, 0, 1, [(1.25, 1)], (9.5, 0)),
        # overkill floors hp at 0
        (3, 0, 1, [(18, 1), (18, 1)], (0, 0)),
    ],
)
def test_hand_computed_hits(hp, shield, armor, attackers, expected):
    new_hp, new_sh, by = attacks_on_one_target(hp, shield, armor, attackers)
    assert (new_hp, new_sh) == pytest.approx(expected, abs=1e-5)
    assert by[-1] == len(attackers) - 1, "the last attacker is the highest slot that hit"


def test_unit_table_matches_smac():
    assert (STALKER.hp, STALKER.shield, STALKER.armor, STALKER.cooldown, STALKER.attack_range) == (
        80,
        80,
        1,
        1.34,
        6,
    )
    assert (ZEALOT.hp, ZEALOT.shield, ZEALOT.armor, ZEALOT.cooldown, ZEALOT.attacks) == (100, 50, 1, 0.86, 2)
    assert (STALKER.speed, ZEALOT.speed, STALKER.radius, ZEALOT.radius) == (4.13, 3.15, 0.625, 0.5)
    assert hit_damage(STALKER, STALKER) == 18 and hit_damage(STALKER, ZEALOT) == 13
    assert pytest.approx(8 / 22.4) == STEP_SECONDS


quarter = st.integers(0, 400).map(lambda v: v / 4)  # multiples of 0.25 are exact in float32


@settings(max_examples=150, deadline=None)
@given(
    hp=st.integers(1, 400).map(lambda v: v / 4),
    shield=quarter,
    armor=st.sampled_from([0.0, 1.0, 2.0]),
    attackers=st.lists(
        st.tuples(st.integers(1, 100).map(lambda v: v / 4), st.sampled_from([1, 2])), max_size=4
    ),
)
def test_simultaneous_hits_equal_sequential_oracle(hp, shield, armor, attackers):
    got = attacks_on_one_target(hp, shield, armor, attackers)[:2]
    hits = [d for d, n in attackers for _ in range(n)]
    assert got == pytest.approx(sequential_hits(hp, shield, armor, hits), abs=1e-4)


# ---------------------------------------------------------------------------- shield regeneration
def test_shield_regenerates_2_per_second_after_10_seconds_without_damage():
    core = duel_core(("stalker",), ("zealot",), ((5, 5),), ((28, 28),), episode_limit=200)
    core.shield[0, 0] = 0.0  # as if the last hit landed just now
    core.since_damage[0, 0] = 0.0
    compared = 0
    for step in range(1, 151):
        core.step(torch.tensor([[STOP]]))
        expected = min(80.0, 2.0 * max(0.0, step * STEP_SECONDS - 10.0))
        assert core.shield[0, 0].item() == pytest.approx(expected, abs=1e-3), step
        compared += 1
    assert compared == 150
    assert core.shield[0, 0].item() == 80.0  # capped at the maximum
    assert core.hp[0, 0].item() == 80.0  # hit points never regenerate


# ---------------------------------------------------------------------------- hand-computed duels
@pytest.mark.parametrize("substeps", [1, 4, 8])
def test_stalker_duel_duration_and_outcome_by_hand(substeps):
    """Ally stalker shoots first from 5.9 (outside the enemy's 5 + 0.625 scan range); the enemy
    stalker answers its attacker one tick later.

    Both need 10 shots of 18 (13 + 5 vs ARMORED): 4 shots eat 72 shield, the 5th takes the last 8
    shield and 10 - 1 hp (71 left), then 17 per shot: 54, 37, 20, 3, dead. The ally's 10th shot lands
    at 9 x 1.34 = 12.06 s, one tick before the enemy's 10th, so the ally wins with 3 hp, 0 shield.
    """
    core = duel_core(("stalker",), ("stalker",), ((10, 16),), ((15.9, 16),), substeps=substeps)
    dt = STEP_SECONDS / substeps
    expected_steps = math.floor(9 * 1.34 / dt) // substeps + 1
    assert expected_steps == 34  # 12.06 s / 0.357 s, the kill falling in step 34 at any substeps
    total, steps = 0.0, 0
    while not core.done.any():
        out = core.step(torch.tensor([[ATTACK_0]]))
        total += out["reward"].item()
        steps += 1
        assert out["won"].item() == bool(core.terminated.item())
        assert steps <= expected_steps
    assert steps == expected_steps
    assert core.terminated.item() and core.won.item() and not core.truncated.item()
    assert (core.hp[0, 0].item(), core.shield[0, 0].item()) == (3.0, 0.0)
    assert core.hp[0, 1].item() == 0.0
    # SMAC reward: dealt 160 + kill 10 - 0.5 x taken (80 + 77) + win 200, over max_reward / 20 = 370 / 20
    assert total == pytest.approx((160 + 10 - 0.5 * 157 + 200) / 18.5, abs=1e-4)
    assert core.ally_hp_loss.item() == pytest.approx(157 / 160)
    assert core.enemy_hp_loss.item() == pytest.approx(1.0)


def test_enemy_ai_approaches_engages_and_wins_against_passive_stalker():
    """An enemy zealot 14 away walks (3.15/s) toward the ally spawn, acquires the stalker and hits
    once within reach 0.1 + 0.5 + 0.625. With 4 ticks of 0.0893 s: it must walk 12.775 units, i.e.
    ceil(12.776 / 0.28125) = 46 ticks, so its first strike is tick 46, in step 12. Killing a stalker
    takes 11 attacks (5 for the 80 shield at 16 each, then 12 hits of 8 - 1 for the 80 hp), the
    last at 46 x dt + 10 x 0.86 = 12.71 s, tick 142, step 36.
    """
    core = duel_core(("stalker",), ("zealot",), ((9, 16),), ((23, 16),), attack_point=(9, 16), substeps=4)
    dt = STEP_SECONDS / 4
    first_tick = math.ceil((14 - 1.225 + 1e-3) / (3.15 * dt))
    assert first_tick == 46
    last_tick = math.floor((first_tick * dt + 10 * 0.86) / dt)
    first_hit_step, end_step = first_tick // 4 + 1, last_tick // 4 + 1
    assert (first_hit_step, end_step) == (12, 36)
    total, health, targets = 0.0, [], []
    for _ in range(end_step):
        out = core.step(torch.tensor([[STOP]]))
        total += out["reward"].item()
        health.append(core.hp[0, 0].item() + core.shield[0, 0].item())
        targets.append(core.target[0, 1].item())
    assert health[: first_hit_step - 1] == [160.0] * (first_hit_step - 1)  # still walking
    assert health[first_hit_step - 1] == 160.0 - 16.0  # engaged: both strikes on the shield
    assert targets[first_hit_step - 1 : -1] == [0] * (end_step - first_hit_step), "sticks to its target"
    assert core.terminated.item() and not core.won.item() and health[-1] == 0.0
    assert health[-2] > 0.0, "died exactly in the computed step"
    assert total == pytest.approx(-0.5 * (160 + 10) / ((10 + 200 + 150) / 20), abs=1e-4)


def test_enemy_ignores_allies_outside_scan_range():
    core = duel_core(("stalker",), ("stalker",), ((9, 16),), ((16, 16),))  # 7 apart, scan 5.625
    for _ in range(30):
        assert not core.action_mask[0, 0, ATTACK_0], "7 > shoot range 6"
        core.step(torch.tensor([[STOP]]))
    assert core.target[0, 1].item() == -1
    assert core.hp[0].tolist() == [80.0, 80.0] and core.shield[0].tolist() == [80.0, 80.0]
    assert core.pos[0, 1].tolist() == pytest.approx([16.0, 16.0])  # idle at its attack point


@pytest.mark.parametrize("substeps", [2, 4, 8])
def test_melee_attack_order_makes_a_zealot_close_in(substeps):
    """The stalker stands 5.5 away (within shoot range 6): the zealot walks 3.15 per second until it
    is within reach 0.1 + 0.5 + 0.625 = 1.225, i.e. k = ceil(4.276 / (3.15 dt)) ticks, and strikes
    (2 x 8 on the shield) in tick k."""
    core = duel_core(("zealot",), ("stalker",), ((10, 16),), ((15.5, 16),), substeps=substeps)
    dt = STEP_SECONDS / substeps
    strike_tick = math.ceil((5.5 - 1.225 + 1e-3) / (3.15 * dt))
    strike_step = strike_tick // substeps + 1
    assert strike_step in (4, 5)
    core.step(torch.tensor([[ATTACK_0]]))
    assert core.pos[0, 0, 0].item() == pytest.approx(10 + 3.15 * STEP_SECONDS, abs=1e-4)
    for _ in range(strike_step - 2):
        core.step(torch.tensor([[ATTACK_0]]))
    assert core.shield[0, 1].item() == 80.0, "not yet in reach"
    core.step(torch.tensor([[ATTACK_0]]))
    assert torch.dist(core.pos[0, 0], core.pos[0, 1]).item() == pytest.approx(1.225, abs=2e-3)
    assert core.shield[0, 1].item() == 80.0 - 16.0, "in reach, it strikes twice for 8"
    assert core.target[0, 1].item() == 0, "the enemy stalker answers (it has scanned the zealot)"


# ---------------------------------------------------------------------------- masks and layouts
def test_masks_obs_adjacency_against_independent_oracle():
    b, steps = 16, 150
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s4z"), batch_size=b, seed=3)
    n, m, w = core.n_allies, core.n_enemies, 32.0
    g = torch.Generator().manual_seed(0)
    compared, deaths_seen, attacks_seen = 0, 0, 0
    for _ in range(steps):
        pos, hp = core.pos.numpy(), core.hp.numpy()
        mask, obs, adj = core.action_mask.numpy(), core.observation.numpy(), core.adjacency.numpy()
        for k in range(b):
            for i in range(n):
                alive = hp[k, i] > 0
                if not alive:
                    assert mask[k, i].tolist() == [True] + [False] * (5 + m)
                    assert not obs[k, i].any() and not adj[k, i].any() and not adj[k, :, i].any()
                    deaths_seen += 1
                    continue
                assert not mask[k, i, 0] and mask[k, i, 1]
                for j, (dx, dy) in enumerate([(0, 1), (0, -1), (1, 0), (-1, 0)]):
                    x, y = pos[k, i, 0] + dx, pos[k, i, 1] + dy
                    assert mask[k, i, 2 + j] == (0 <= x < w and 8 <= y < 24)  # SIMPLE terrain
                for e in range(m):
                    d = np.hypot(*(pos[k, n + e] - pos[k, i]))
                    assert mask[k, i, 6 + e] == (hp[k, n + e] > 0 and d <= 6), (k, i, e, d)
                    attacks_seen += int(mask[k, i, 6 + e])
                for j in range(n):
                    d = np.hypot(*(pos[k, j] - pos[k, i]))
                    assert adj[k, i, j] == (j != i and hp[k, j] > 0 and d < 9)
        compared += 1
        core.step(masked_random(core.action_mask, g))
        if core.done.any():
            core.reset(core.done)
    assert compared == steps and deaths_seen > 0 and attacks_seen > 0


def test_sizes_equal_smac():
    def smac_sizes(n, m, types=2, last_action_obs=False):
        nf_en = 4 + types + 2  # visible/attackable, dist, dx, dy, type, health, shield
        nf_al = nf_en + (6 + m if last_action_obs else 0)
        obs = 4 + m * nf_en + (n - 1) * nf_al + 2 + types
        state = n * (4 + 1 + types) + m * (3 + 1 + types) + n * (6 + m)
        return obs, state, 6 + m

    for name, n, m in [("2s3z_vs_2s3z", 5, 5), ("1s4z_vs_2s3z", 5, 5), ("2s3z_vs_2s4z", 5, 6)]:
        core = SkirmishCore(SkirmishScenario.from_name(name))
        assert (core.obs_size, core.state_size, core.n_actions) == smac_sizes(n, m)
        assert core.observation.shape == (1, n, core.obs_size) and core.state.shape == (1, core.state_size)
    assert smac_sizes(5, 5) == (80, 120, 11)
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z", obs_last_action=True))
    assert core.obs_size == smac_sizes(5, 5, last_action_obs=True)[0] == 124
    padded = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), max_allies=6, max_enemies=7)
    assert (padded.obs_size, padded.state_size, padded.n_actions) == smac_sizes(6, 7)


def test_observation_and_state_layout_by_hand():
    core = duel_core(("stalker", "zealot"), ("zealot", "stalker"), ((10, 16), (10, 19)), ((13, 20), (25, 16)))
    obs, state = core.observation[0], core.state[0]
    assert obs.shape == (2, 4 + 2 * 8 + 8 + 4)
    ninth = 1 / 9
    expected_ally0 = (
        [1, 1, 1, 1]  # all four moves possible
        + [1, 5 * ninth, 3 * ninth, 4 * ninth, 1, 1, 0, 1]  # enemy zealot 5 away: attackable
        + [0] * 8  # enemy stalker 15 away: unseen
        + [1, 3 * ninth, 0, 3 * ninth, 1, 1, 0, 1]  # the other ally, a zealot
        + [1, 1, 1, 0]  # own health, shield, stalker one-hot
    )
    assert obs[0].tolist() == pytest.approx(expected_ally0, abs=1e-6)
    w = 32
    expected_state = (
        [1, 0, -6 / w, 0, 1, 1, 0]
        + [1, 0, -6 / w, 3 / w, 1, 0, 1]
        + [1, -3 / w, 4 / w, 1, 0, 1]
        + [1, 9 / w, 0, 1, 1, 0]
        + [0] * (2 * 8)
    )
    assert state.tolist() == pytest.approx(expected_state, abs=1e-6)
    core.step(torch.tensor([[ATTACK_0, STOP]]))
    # state cooldown = remaining loops / SMAC's 35: the stalker fired at the first of 4 ticks
    assert core.state[0, 1].item() == pytest.approx((1.34 - STEP_SECONDS) * 22.4 / 35, abs=1e-5)
    assert core.state[0, 14 + 12 + 6].item() == 1.0  # last action of ally 0 (6) in the one-hot block


def test_last_actions_in_observation_and_state():
    core = duel_core(
        ("stalker", "zealot"), ("zealot",), ((10, 16), (10, 19)), ((28, 28),), obs_last_action=True
    )
    assert core.obs_size == 4 + 8 + (8 + 7) + 4
    core.step(torch.tensor([[STOP, 4]]))  # ally 1 moves east
    ally_block = core.observation[0, 0, 4 + 8 : 4 + 8 + 15]
    assert ally_block[:8].tolist()[0] == 1.0  # ally 1 is visible to ally 0
    assert ally_block[8:].tolist() == [0, 0, 0, 0, 1, 0, 0]  # its last action, 4, one-hot
    last = core.state[0, -2 * 7 :].view(2, 7)
    assert last.argmax(-1).tolist() == [STOP, 4] and last.sum().item() == 2


def test_action_names_say_what_the_actions_do():
    """Each move's name is the way the unit goes; the attacks name their enemy slot."""
    heading = {"north": (0, 1), "south": (0, -1), "east": (1, 0), "west": (-1, 0)}
    for action in range(2, N_ACTIONS_NO_ATTACK):
        core = duel_core(("stalker",), ("zealot",), ((16, 16),), ((28, 28),))
        before = core.pos[0, 0].clone()
        core.step(torch.tensor([[action]]))
        moved = torch.sign(core.pos[0, 0] - before).tolist()
        assert action_name(action) == "move " + next(k for k, v in heading.items() if list(v) == moved)
    assert [action_name(a) for a in (0, 1, N_ACTIONS_NO_ATTACK, N_ACTIONS_NO_ATTACK + 4)] == [
        *("no-op", "stop", "attack enemy 0", "attack enemy 4")
    ]
    with pytest.raises(ValueError, match="action=-1; expected an action index >= 0"):
        action_name(-1)


# ---------------------------------------------------------------------------- collisions
def test_head_on_movers_do_not_overlap_and_stay_on_the_map():
    core = duel_core(("stalker", "stalker"), ("zealot",), ((10, 16), (11.5, 16)), ((28, 28),))
    for _ in range(5):
        core.step(torch.tensor([[4, 5]]))  # east into west
        assert torch.dist(core.pos[0, 0], core.pos[0, 1]).item() >= 1.25 - 1e-4
    core = duel_core(("stalker",), ("zealot",), ((31, 30),), ((5, 5),))
    for _ in range(5):
        core.step(torch.tensor([[2 if core.action_mask[0, 0, 2] else STOP]]))
    assert core.pos[0, 0].tolist() == pytest.approx([31.0, 32 - 0.625])


def test_crowds_stay_nearly_separated():
    core = SkirmishCore(SkirmishScenario.from_name("3s2z_vs_3s3z"), batch_size=32, seed=1)
    g = torch.Generator().manual_seed(1)
    eye = torch.eye(core.n_units, dtype=torch.bool)
    worst, total_overlap, pairs = 0.0, 0.0, 0
    for _ in range(150):
        core.step(masked_random(core.action_mask, g))
        alive = core.hp > 0
        both = alive.unsqueeze(-1) & alive.unsqueeze(-2) & ~eye
        overlap = ((core._rsum - torch.cdist(core.pos, core.pos)).clamp(min=0) * both).float()
        worst = max(worst, overlap.max().item())
        total_overlap += overlap.sum().item()
        pairs += both.sum().item()
        if core.done.any():
            core.reset(core.done)
    assert pairs > 10_000
    assert total_overlap / pairs < 0.01  # on average a pair overlaps by well under 1% of a unit
    assert worst < 0.5  # even in a melee crowd no two units come much closer than their radii allow


# ---------------------------------------------------------------------------- episodes, batching, seeds
def test_episode_limit_truncates_and_done_battles_are_frozen():
    core = duel_core(("stalker",), ("zealot",), ((5, 5),), ((28, 28),), episode_limit=3)
    for t in range(3):
        out = core.step(torch.tensor([[STOP]]))
        assert out["truncated"].item() == (t == 2) and not out["terminated"].item()
    before = (core.pos.clone(), core.state.clone())
    out = core.step(torch.tensor([[4]]))
    assert out["reward"].item() == 0.0 and out["truncated"].item()
    assert torch.equal(core.pos, before[0]) and torch.equal(core.state, before[1])
    core.reset()
    assert not core.done.any() and core.step_count.item() == 0


def test_a_battle_that_is_over_takes_any_action_in_range():
    core = duel_core(("stalker",), ("zealot",), ((5, 5),), ((28, 28),), episode_limit=1)
    core.step(torch.tensor([[STOP]]))
    assert core.done.item() and not core.action_mask[0, 0, ATTACK_0]  # the enemy is out of reach
    before = core.state.clone()
    out = core.step(torch.tensor([[ATTACK_0]]))  # masked, but the battle is over: accepted, frozen
    assert out["reward"].item() == 0.0 and torch.equal(core.state, before)
    with pytest.raises(ValueError, match="out of range"):  # the range still holds
        core.step(torch.tensor([[99]]))
    core.reset()
    with pytest.raises(ValueError, match=r"actions\[0, 0\] = 6 is not available"):
        core.step(torch.tensor([[ATTACK_0]]))


def test_batch_equals_single_battles_with_the_same_seeds():
    b, steps, seed = 4, 120, 11
    scenario = SkirmishScenario.from_name("1s4z_vs_2s3z")
    batched = SkirmishCore(scenario, batch_size=b, seed=seed)
    singles = [SkirmishCore(scenario, batch_size=1, seed=seed + k) for k in range(b)]
    g = torch.Generator().manual_seed(0)
    compared, episodes = 0, 0
    for _ in range(steps):
        for k, single in enumerate(singles):
            assert torch.equal(batched.observation[k], single.observation[0])
            assert torch.equal(batched.state[k], single.state[0])
            assert torch.equal(batched.action_mask[k], single.action_mask[0])
        actions = masked_random(batched.action_mask, g)
        out = batched.step(actions)
        for k, single in enumerate(singles):
            one = single.step(actions[k : k + 1])
            for key in ("reward", "terminated", "truncated", "won"):
                assert torch.equal(out[key][k], one[key][0]), key
            if single.done.any():
                single.reset()
        compared += 1
        episodes += int(batched.done.sum())
        if batched.done.any():
            batched.reset(batched.done)
    assert compared == steps and episodes >= 2


def test_a_partial_reset_refreshes_its_battles_as_a_full_refresh_does():
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=5, seed=3)
    g = torch.Generator().manual_seed(1)
    for _ in range(12):
        core.step(masked_random(core.action_mask, g))
    keys = ("observation", "state", "action_mask", "adjacency", "alive", "ally_hp_loss", "enemy_hp_loss")
    handed_out = {k: getattr(core, k) for k in keys}
    kept = {k: v.clone() for k, v in handed_out.items()}
    core.reset(torch.tensor([False, True, False, True, False]))
    partial = {k: getattr(core, k).clone() for k in keys}
    partial_dist = core._dist.clone()
    core._refresh()  # the whole batch from the same state: the oracle
    for k in keys:
        assert torch.equal(partial[k], getattr(core, k)), k
        assert torch.equal(handed_out[k], kept[k]), f"{k} handed out before the reset was overwritten"
    assert torch.equal(partial_dist, core._dist)
    for k in ("observation", "state"):  # the reset battles did change
        assert not torch.equal(partial[k][[1, 3]], kept[k][[1, 3]]), k
        assert torch.equal(partial[k][[0, 2, 4]], kept[k][[0, 2, 4]]), k


def test_seeds_control_the_spawn_jitter_only():
    scenario = SkirmishScenario.from_name("2s3z_vs_2s3z")
    a, b, c = (SkirmishCore(scenario, seed=s) for s in (5, 5, 6))
    assert torch.equal(a.pos, b.pos) and not torch.equal(a.pos, c.pos)
    a.reset()
    assert torch.equal(a.pos, b.pos), "the first reset after construction draws the constructed battle"
    a.reset()
    assert not torch.equal(a.pos, b.pos), "every further reset draws new jitter"
    a.seed(5)
    a.reset()
    assert torch.equal(a.pos, b.pos)
    fixed = SkirmishScenario.from_name("2s3z_vs_2s3z", spawn_noise=0.0)
    assert torch.equal(SkirmishCore(fixed, seed=1).pos, SkirmishCore(fixed, seed=2).pos)


def test_core_never_touches_the_global_rng():
    state = torch.random.get_rng_state()
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=3)
    for _ in range(5):
        core.step(torch.ones(3, 5, dtype=torch.long))
    core.reset()
    assert torch.equal(torch.random.get_rng_state(), state)


# ---------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    ("actions", "match"),
    [
        (torch.ones(2, 4, dtype=torch.long), r"actions has shape \(2, 4\); expected \(2, 5\)"),
        (torch.full((2, 5), 11), r"actions\[0, 0\] = 11 is out of range; expected an action in \[0, 11\)"),
        (torch.full((2, 5), -1), r"actions\[0, 0\] = -1 is out of range"),
        (
            torch.full((2, 5), ATTACK_0),
            r"actions\[0, 0\] = 6 is not available .* expected one of \[1, 2, 3, 4, 5\]",
        ),
        (torch.zeros(2, 5, dtype=torch.long), r"actions\[0, 0\] = 0 is not available"),
        (torch.ones(2, 5), "expected an integer dtype"),
        ([[1] * 5] * 2, "expected an int tensor"),
    ],
)
def test_invalid_actions_raise(actions, match):
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=2)
    with pytest.raises(ValueError, match=match):
        core.step(actions)


def test_dead_agents_may_only_noop_and_non_strict_mode_falls_back():
    core = duel_core(("stalker", "zealot"), ("zealot",), ((5, 5), (7, 5)), ((28, 28),))
    core.hp[0, 0] = 0.0
    core._refresh()
    assert core.action_mask[0, 0].tolist() == [True] + [False] * 6
    with pytest.raises(ValueError, match=r"actions\[0, 0\] = 1 is not available .* expected one of \[0\]"):
        core.step(torch.tensor([[STOP, STOP]]))
    core.step(torch.tensor([[STOP, ATTACK_0]]), strict=False)  # -> no-op for the dead, stop for the live
    assert core.last_action[0].tolist() == [NOOP, STOP]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            {"allies": ("stalker", "marine")},
            r"allies=\('stalker', 'marine'\) has unknown unit types \['marine'\]",
        ),
        ({"allies": ()}, "allies=.*expected a non-empty sequence"),
        ({"enemies": "zealot"}, "enemies='zealot'; expected a non-empty sequence"),
        ({"episode_limit": 0}, "episode_limit=0; expected an int >= 1"),
        ({"substeps": 0}, "substeps=0; expected an int >= 1"),
        ({"map_size": (0, 32)}, r"map_size=\(0, 32\); expected a finite, positive"),
        ({"ally_spawn": (40, 16)}, r"ally_spawn=\(40, 16\) lies outside the map"),
        ({"spawn_noise": -1}, "spawn_noise=-1; expected a finite float >= 0"),
        ({"ally_positions": ((1, 1),)}, "ally_positions=.*expected 2 .* points"),
        ({"enemy_positions": ((1, 10), (50, 10))}, r"enemy_positions\[1\]=\(50, 10\) lies outside the map"),
        (
            {"enemy_positions": ((1, 10), (5, 7))},
            r"enemy_positions\[1\]=\(5, 7\) is not walkable; expected .* 8 <= y <= 24",
        ),
        ({"attack_point": (9, 30)}, r"attack_point=\(9, 30\) is not walkable"),
        (
            {"walkable": ((0, 32), (24, 8))},
            r"walkable=.*expected 0 <= x_min < x_max <= 32.0 and 0 <= y_min < y_max",
        ),
        (
            {"walkable": (0, 32)},
            r"walkable=\(0, 32\); expected None or \(\(x_min, x_max\), \(y_min, y_max\)\)",
        ),
        ({"reward_scale_rate": 0}, "reward_scale_rate=0; expected a finite float > 0"),
    ],
)
def test_invalid_scenarios_raise(kwargs, match):
    base = {"allies": ("stalker", "zealot"), "enemies": ("zealot", "zealot")}
    with pytest.raises(ValueError, match=match):
        SkirmishScenario(**{**base, **kwargs})


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda s: SkirmishScenario.from_name("2s3z"), "name='2s3z'; expected '<a>s<b>z_vs_<c>s<d>z'"),
        (lambda s: s.with_ally_type(5, "zealot"), r"slot=5; expected an int in \[0, 5\)"),
        (lambda s: s.with_ally_type(0, "marine"), "new_type='marine'; expected one of"),
        (lambda s: SkirmishCore(s, max_allies=4), "max_allies=4; expected an int >= the scenario's 5 allies"),
        (lambda s: SkirmishCore(s, max_enemies=0), "max_enemies=0; expected an int >= 1"),
        (lambda s: SkirmishCore(s, batch_size=0), "batch_size=0; expected an int >= 1"),
        (lambda s: SkirmishCore("2s3z_vs_2s3z"), "scenario='2s3z_vs_2s3z'; expected a SkirmishScenario"),
        (lambda s: SkirmishCore(s).reset(torch.ones(2, dtype=torch.bool)), r"mask has shape \(2,\)"),
    ],
)
def test_invalid_arguments_raise(call, match):
    with pytest.raises(ValueError, match=match):
        call(SkirmishScenario.from_name("2s3z_vs_2s3z"))
