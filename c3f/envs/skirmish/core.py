"""The vectorised battle core of the skirmish env: ``B`` SMAC-like battles as tensors.

Every rule of the game lives here, once; the TorchRL and PettingZoo front-ends only convert.

**Units and slots.** A battle has ``U = N + M`` unit slots: ``N`` allied slots (the agents) then ``M``
enemy slots. ``N``/``M`` default to the scenario's team sizes; larger ``max_allies``/``max_enemies`` pad
the teams with *absent* slots (never alive, never observed, never attackable), so that scenarios
with different team sizes share one observation/state/action layout. All state is batched
(``pos [B, U, 2]``, ``hp [B, U]``, ...) and every step is a fixed sequence of tensor operations
over all battles and units (no per-unit Python loop), so the core runs unchanged on CUDA. The
ticks and the observations are computed units first (``[U, B]``, ``[U, U, B]``: the battles are
the contiguous dim, so elementwise ops and reductions over units vectorise over battles; with
``U = 10`` innermost they do not), and the results turned batch-first.

**Time.** One step is SMAC's 8 game loops, :data:`~c3f.envs.skirmish.units.STEP_SECONDS` = 0.357 s
(22.4 loops/s), integrated in ``scenario.substeps`` equal ticks of ``dt`` (default 8: one tick per
game loop, SC2's own clock). The allies' actions become orders at the start of the step (SMAC's
units execute them; an attack order ends when its target dies, and the ally then idles until its
next order: SMAC's allied units are passive). Within a tick, in order:

1. *Attacks.* A unit whose target is within reach (weapon range + both radii, edge to edge)
   attacks if its weapon gets ready during the tick. Hits are resolved simultaneously and, per
   target, in attacker order: shields absorb damage first (ignoring armor), the rest minus armor
   (at least :data:`~c3f.envs.skirmish.units.MIN_HIT_DAMAGE`) hits the hit points. The weapon
   cooldown carries the sub-tick remainder, so the attack rate is exactly ``1 / cooldown`` at any
   ``substeps``.
2. *Shields* regenerate 2/s once a unit has taken no damage for 10 s (exactly, per tick overlap);
   units with no hit points left die.
3. *Targets.* An ally's attack order lapses if its target died. An enemy (the built-in AI,
   smaclite's attack-move) keeps its target while the target is alive and either within attack
   reach (weapon range + both radii) or ordered to attack this enemy; otherwise it acquires the
   nearest live ally whose centre is within ``SCAN_RANGE`` + that ally's radius, else an ally
   ordered to attack it, wherever that ally is (the lowest slot first); with no target it walks
   toward the scenario's attack point (stopping 2 units short, so an idle group gathers around it).
4. *Movement.* Units out of reach walk toward their target (stopping just inside reach), allies
   with a move order toward its point (2 units from where they stood), at most ``speed * dt``.
   Then overlapping live units are pushed apart along the line of centres (Jacobi passes: one per
   tick at 4 or more ticks per step, else two); a unit attacking in reach holds its ground (as
   in SC2) and yields only 5% of an overlap to a unit that is not, and everything is clamped to
   the walkable area (smaclite's SIMPLE terrain: ``8 <= y < 24``). Distances for the next tick's attacks and targets are those before this push.

**Spawn.** Each team in smaclite's grid (``ceil(sqrt(n))`` units per row, touching), the enemy
grid mirrored, then every unit jittered (``scenario.spawn_noise``) and the formations settled so
that nobody overlaps.

**Randomness.** The only random quantity is the spawn jitter, drawn at reset from battle ``b``'s
private ``torch.Generator`` seeded with ``seed + b``: a batch of ``B`` battles seeded with ``s``
reproduces ``B`` single battles seeded with ``s, s + 1, ...``. (smaclite's randomness is the
order in which units act within a tick, which decides who strikes first; here hits within a tick
are simultaneous, so that order does not exist.)

**Outcome.** As SMAC's ``update_units``: a step that ends with allies alive and no enemy is a win,
one with enemies alive and no ally a defeat, and one that ends with both teams dead a draw
(smaclite counts that last case as a win).

Examples:
    >>> import torch
    >>> from c3f.envs.skirmish.core import SkirmishCore
    >>> from c3f.envs.skirmish.scenario import SkirmishScenario
    >>> core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=2, seed=0)
    >>> core.obs_size, core.state_size, core.n_actions
    (80, 120, 11)
    >>> out = core.step(torch.ones(2, 5, dtype=torch.long))  # everybody stops
    >>> out["reward"].tolist(), out["terminated"].tolist()
    ([0.0, 0.0], [False, False])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Literal

import torch

from c3f.envs.conventions import EntitySlots, check_world_seeds
from c3f.envs.skirmish.scenario import SkirmishScenario
from c3f.envs.skirmish.units import (
    GAME_LOOPS_PER_SECOND,
    MIN_HIT_DAMAGE,
    MOVE_AMOUNT,
    SCAN_RANGE,
    SHIELD_REGEN_DELAY,
    SHIELD_REGEN_RATE,
    SHOOT_RANGE,
    SIGHT_RANGE,
    STEP_SECONDS,
    UNIT_TYPES,
)

__all__ = ["N_ACTIONS_NO_ATTACK", "SkirmishCore", "action_name", "resolve_attacks", "spawn_grid"]

#: Actions 0..5: no-op, stop, move north, south, east, west; action 6 + i attacks enemy slot i.
N_ACTIONS_NO_ATTACK = 6
#: (dx, dy) of the moves north, south, east, west (actions 2..5).
_MOVE_DIRS = ((0.0, 1.0), (0.0, -1.0), (1.0, 0.0), (-1.0, 0.0))
_ACTION_NAMES = ("no-op", "stop", "move north", "move south", "move east", "move west")


def action_name(action: int) -> str:
    """What the action index ``action`` of an allied unit does, in words.

    Examples:
        >>> action_name(1), action_name(5), action_name(N_ACTIONS_NO_ATTACK + 2)
        ('stop', 'move west', 'attack enemy 2')
    """
    if action < 0:
        raise ValueError(f"action={action}; expected an action index >= 0")
    if action < N_ACTIONS_NO_ATTACK:
        return _ACTION_NAMES[action]
    return f"attack enemy {action - N_ACTIONS_NO_ATTACK}"


#: The gap between neighbouring units of a spawn grid (smaclite's ``GROUP_BUFFER``), map units.
_GRID_GAP = 0.05
#: An attack-moving enemy ranks an ally that ordered an attack on it but is out of its scan range
#: after every ally in that range: smaclite gives it distance 2e9; any rank above every distance on
#: the map does, and this one leaves float32 room for the tie-break by slot (+ 0, 1, 2, ...).
_ORDERED_RANK = 1e4
#: A chasing unit stops this far inside its reach, so float noise cannot leave it just outside.
_REACH_SLACK = 1e-3
#: Attack-moving enemies without a target stop this close to the attack point, so that an idle
#: group gathers around the point instead of piling onto it.
_ARRIVAL_RADIUS = 2.0
#: Collision passes (Jacobi) per tick: 1 at 4 or more ticks per step, 2 for coarser ticks, whose
#: longer moves leave more overlap to resolve.
_FINE_SUBSTEPS = 4
#: How readily a unit attacking in reach yields in a collision, relative to 1 for everybody else.
_HOLD_GIVE = 0.05
#: ``compile=True`` compiles the whole step up to this many battles, else each tick (see __init__).
_COMPILE_WHOLE_STEP_UP_TO = 256
#: Inductor's options for those graphs. ``cpp_wrapper``: the generated code that allocates the
#: graph's ~200 buffers and calls its kernels is C++, not Python. At one battle the whole step is
#: one fused kernel of ~60 us, and the Python wrapper's allocations cost several times that
#: (docs/skirmish.md, "The C++ wrapper": +28 % env-steps/s at B = 1, +10 % at B = 64, within noise
#: at B = 1,024; first compilation at B = 1 175 s against 165 s). The kernels, and the results, are
#: the same.
_COMPILE_OPTIONS = {"cpp_wrapper": True}
#: The whole-step graph's options: also ``memory_planning``, which carves those buffers out of one
#: pool allocated per call instead of one allocation each (+4-6 % env-steps/s at B = 1 in a
#: same-process A/B; per tick at B = 1,024, where the buffers are few and large, no gain; see
#: docs/skirmish.md, "One buffer pool per step").
_WHOLE_STEP_COMPILE_OPTIONS = {**_COMPILE_OPTIONS, "memory_planning": True}
#: ``compile="aot"``: the whole-step options for AOTInductor, whose generated code is C++ anyway
#: (``memory_planning`` matters more there: 524 -> 298 us of generated code per step at B = 1).
_AOT_STEP_OPTIONS = {k: v for k, v in _WHOLE_STEP_COMPILE_OPTIONS.items() if k != "cpp_wrapper"}


def resolve_attacks(
    hp: torch.Tensor,
    shield: torch.Tensor,
    armor: torch.Tensor,
    target: torch.Tensor,
    hit_damage: torch.Tensor,
    n_hits: torch.Tensor,
    earlier: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Resolves one tick's attacks: all at once, but on each target in attacker order, hit by hit.

    Per hit, the shield absorbs damage first (ignoring armor); what gets through, minus the
    target's armor but at least :data:`~c3f.envs.skirmish.units.MIN_HIT_DAMAGE`, hits the hit points.

    Units first, as the core's ticks run: ``[U, B]`` tensors, unit ``u`` of battle ``b`` at ``[u, b]``.

    Args:
        hp: ``[U, B]`` hit points of every unit.
        shield: ``[U, B]`` shield points.
        armor: ``[U, 1]`` armor.
        target: int ``[U, B]``, the unit each attacker hits (ignored where ``hit_damage`` is 0).
        hit_damage: ``[U, B]`` damage of one hit of each attacker (0: does not attack).
        n_hits: ``[H, U, 1]`` float, 1 where attacker ``u`` deals hit ``h`` (e.g. two rows for the
            zealot's double strike).
        earlier: optional precomputed bool ``[U, U, 1]``, ``earlier[i, k] = k < i``.

    Returns:
        ``(hp, shield, last_attacker)``: ``hp`` floored at 0; ``last_attacker`` int ``[U, B]`` is the
        highest-indexed unit that hit each unit, -1 for none.

    Examples:
        >>> import torch
        >>> hp, sh, by = resolve_attacks(  # unit 1 (80 hp, 5 shield) takes two 18-damage hits from unit 0
        ...     torch.tensor([[80.0], [80.0]]), torch.tensor([[80.0], [5.0]]), torch.tensor([[1.0], [1.0]]),
        ...     torch.tensor([[1], [0]]), torch.tensor([[18.0], [0.0]]),
        ...     torch.tensor([[[1.0], [1.0]], [[1.0], [0.0]]]))
        >>> hp.T.tolist(), sh.T.tolist(), by.T.tolist()  # 5 to the shield, 13 - 1, then 18 - 1 to the hit points
        ([[80.0, 51.0]], [[80.0, 0.0]], [[-1, 0]])
    """
    u = hp.shape[0]
    if earlier is None:
        earlier = torch.ones(u, u, dtype=torch.bool, device=hp.device).tril(-1).unsqueeze(-1)
    total = hit_damage * n_hits.sum(0)  # all hits of each attacker
    # Raw damage of the earlier attackers (lower slots) on the same target this tick: [i, k, B].
    same = (target.unsqueeze(1) == target.unsqueeze(0)) & earlier
    prior = (same * total.unsqueeze(0)).sum(1)  # (a multiply: torch.where is slow on big CPU tensors)
    shield_t, armor_t = shield.gather(0, target), armor.squeeze(-1)[target]
    to_shield = torch.zeros_like(hp)
    to_hp = torch.zeros_like(hp)
    for hit in n_hits:  # the (at most 2) hits of an attack, in order
        dmg = hit_damage * hit
        # While shield is left a hit goes to it in full; the hit that breaks it spills over.
        absorbed = torch.minimum((shield_t - prior).clamp(min=0.0), dmg)
        rest = dmg - absorbed
        # 1e-4, not 0: a float crumb of spill-over must not cost the 0.5 minimum damage.
        to_hp = to_hp + torch.where(rest > 1e-4, (rest - armor_t).clamp(min=MIN_HIT_DAMAGE), 0.0)
        to_shield = to_shield + absorbed
        prior = prior + dmg
    zeros = torch.zeros_like(hp)
    hp = (hp - zeros.scatter_add(0, target, to_hp)).clamp(min=0.0)
    shield = shield - zeros.scatter_add(0, target, to_shield)
    ids = torch.arange(u, device=hp.device).unsqueeze(-1).expand_as(target)
    by = torch.full_like(target, -1).scatter_reduce(
        0, target, torch.where(total > 0, ids, -1), reduce="amax", include_self=True
    )
    return hp, shield, by


def spawn_grid(
    types: Sequence[str], centre: tuple[float, float], mirrored: bool = False
) -> list[tuple[float, float]]:
    """Spawn points of a team as smaclite places a group: ``q = ceil(sqrt(n))`` units per row in
    the given order, neighbours touching with a 0.05 gap, rows likewise, the ``q x q`` grid
    centred on ``centre`` and filled from its bottom-left corner (``mirrored``: point-reflected
    through ``centre``, filled from the top-right, as the enemy group).

    Examples (two zealots, radius 0.5: a 2 x 2 grid of one filled row, as smaclite computes it:
    the grid is 2 wide and 2 * 0.5 + 0.05 high, the row sits in its lower half):
        >>> [(round(x, 3), round(y, 3)) for x, y in spawn_grid(["zealot"] * 2, (10.0, 10.0))]
        [(9.5, 9.975), (10.55, 9.975)]
        >>> [(round(x, 3), round(y, 3)) for x, y in spawn_grid(["zealot"] * 2, (10.0, 10.0), mirrored=True)]
        [(10.5, 10.025), (9.45, 10.025)]
    """
    side = math.ceil(math.sqrt(len(types)))
    rows = [[UNIT_TYPES[t].radius for t in types[i : i + side]] for i in range(0, len(types), side)]
    row_radii = [max(row) for row in rows] + [0.0] * (side - len(rows))  # the grid has side rows
    height = 2 * sum(row_radii) + (side - 1) * _GRID_GAP
    width = max(2 * sum(row) for row in rows)
    sign = -1.0 if mirrored else 1.0
    y = centre[1] - sign * height / 2
    points, below = [], 0.0
    for i, row in enumerate(rows):
        y += sign * (below + row_radii[i])
        below = row_radii[i]
        x, left = centre[0] - sign * width / 2, 0.0
        for radius in row:
            x += sign * (left + radius)
            left = radius
            points.append((x, y))
            x += sign * _GRID_GAP
        y += sign * _GRID_GAP
    return points


def _norm(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The length of ``(x, y)``, as ``torch.linalg.vector_norm`` rounds it (``sqrt`` and ``hypot``
    round differently in the last bit, and one bit can decide a whole battle)."""
    return torch.linalg.vector_norm(torch.stack([x, y], -1), dim=-1)


def _batch_first(t: torch.Tensor) -> torch.Tensor:
    """A units-first ``[..., B]`` tensor as a contiguous ``[B, ...]`` one.

    As one 2-d transpose: on CPU that copy is faster than ``permute(-1, 0, ...)`` of the n-d tensor
    (``[5, 80, 1024]``, one thread: 0.39 against 0.65 ms from a hot cache, about 0.9 against 1.3 ms
    from a cold one on a loaded machine).
    """
    return t.reshape(-1, t.shape[-1]).t().contiguous().view(t.shape[-1], *t.shape[:-1])


def _rows_replaced(t: torch.Tensor, dim: int, idx: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """A copy of ``t`` with its entries ``idx`` along ``dim`` replaced by ``rows``, in ``t``'s memory
    layout: a compiled step guards on the strides of what it reads (``index_copy`` would return a
    contiguous tensor, and the next step would recompile)."""
    out = t.clone()  # preserves the strides
    return out.index_copy_(dim, idx, rows)


def _int_at_least(value, arg: str, minimum: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{arg}={value!r}; expected an int >= {minimum}")
    return value


class SkirmishCore:
    """``B`` batched skirmish battles of one scenario (see the module docstring for the rules).

    Observation (per ally, SMAC's layout, all zeros for a dead ally; distances over sight range 9):
    ``[4 move-availability bits] + M x [attackable, dist, dx, dy, hp, shield, type one-hot]
    + (N - 1) x [visible, dist, dx, dy, hp, shield, type one-hot (, last-action one-hot)]
    + [own hp, own shield, own type one-hot]``; enemy/ally features are zero unless the unit is
    alive and strictly within sight. Health and shield are fractions of their maxima; the type
    one-hot is ``[stalker, zealot]`` for both teams (SMAC's enemy one-hot is swapped, an artefact of
    SC2's unit ids that is not reproduced).

    State: ``N x [hp, cooldown, x, y, shield, type one-hot]`` (x, y relative to the map centre over the
    map width/height; cooldown in game loops over SMAC's normaliser 35 / 22), then
    ``M x [hp, x, y, shield, type one-hot]``, then ``N x`` last-action one-hot; dead units are zeros.

    Action mask: a dead (or absent) ally may only no-op (0); a live ally may stop (1) always, move
    (2-5) if the point 1 unit ahead is walkable, and attack enemy ``i`` (6 + i) if it is
    alive and at most 6 away (centre to centre).

    Args:
        scenario: the battle setting.
        batch_size: number of battles ``B``.

    Keyword Args:
        max_allies: allied slots ``N`` (default: ``scenario.n_allies``); extra slots are absent units.
        max_enemies: enemy slots ``M`` (default: ``scenario.n_enemies``).
        device: torch device of all tensors.
        seed: seed of battle 0's generator (battle ``b`` uses ``seed + b``).
        compile: advance the battles through ``torch.compile``: up to 256 battles one graph per
            step (the orders, all ticks, the reward and the new observations; the action check
            stays eager), above that one graph per tick. The same rules, in a few fused kernels
            instead of hundreds of small ops: several times the steps per second, after 10 s
            (per tick) to 2 min (whole step) of compilation on first use (per process and batch
            size). Float results may differ from the eager path in the last bits (the compiler
            reorders arithmetic). ``"aot"`` (CPU, up to 256 battles): the same whole step built
            ahead of time into a C++ library (:mod:`c3f.envs.skirmish.aot`) and called without
            dynamo's per-call Python: about 1.9x the steps per second of ``True`` at B = 1,
            after a build of minutes per setting and batch size that is kept on disk
            (:func:`~c3f.envs.skirmish.aot.cache_dir`); its results equal ``True``'s (tested: 2s3z
            at B = 1, 3s2z at B = 2).

    Examples:
        >>> from c3f.envs.skirmish.scenario import SkirmishScenario
        >>> core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s4z"), batch_size=3, max_allies=6)
        >>> core.observation.shape, core.state.shape, core.action_mask.shape
        (torch.Size([3, 6, 96]), torch.Size([3, 150]), torch.Size([3, 6, 12]))
        >>> core.alive[0].tolist()  # slot 5 is padding: an absent unit
        [True, True, True, True, True, False]
    """

    def __init__(
        self,
        scenario: SkirmishScenario,
        batch_size: int = 1,
        *,
        max_allies: int | None = None,
        max_enemies: int | None = None,
        device: torch.device | str | None = None,
        seed: int = 0,
        compile: bool | Literal["aot"] = False,
    ) -> None:
        if not isinstance(scenario, SkirmishScenario):
            raise ValueError(f"scenario={scenario!r}; expected a SkirmishScenario")
        self.scenario = scenario
        self.batch_size = _int_at_least(batch_size, "batch_size", 1)
        n = scenario.n_allies if max_allies is None else _int_at_least(max_allies, "max_allies", 1)
        m = scenario.n_enemies if max_enemies is None else _int_at_least(max_enemies, "max_enemies", 1)
        if n < scenario.n_allies:
            raise ValueError(
                f"max_allies={max_allies!r}; expected an int >= the scenario's {scenario.n_allies} allies"
            )
        if m < scenario.n_enemies:
            raise ValueError(
                f"max_enemies={max_enemies!r}; expected an int >= the scenario's {scenario.n_enemies} enemies"
            )
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.n_allies, self.n_enemies, self.n_units = n, m, n + m
        self.n_actions = N_ACTIONS_NO_ATTACK + m
        self.n_types = len(UNIT_TYPES)
        self.dt = STEP_SECONDS / scenario.substeps
        self._passes = 1 if scenario.substeps >= _FINE_SUBSTEPS else 2
        if not (isinstance(compile, bool) or compile == "aot"):
            raise ValueError(f"compile={compile!r}; expected a bool or 'aot'")
        if compile == "aot" and self.device.type != "cpu":
            raise ValueError(f"compile='aot' with device={self.device}; expected a CPU device")
        if compile == "aot" and self.batch_size > _COMPILE_WHOLE_STEP_UP_TO:
            raise ValueError(
                f"compile='aot' with batch_size={self.batch_size}; expected at most "
                f"{_COMPILE_WHOLE_STEP_UP_TO} (larger batches are faster tick by tick: compile=True)"
            )
        self.compiled = compile
        # Skipping a tick's hit resolution when nobody fires is a data-dependent branch: eager on
        # CPU only (on an accelerator the check costs a device sync; a compiled graph cannot branch).
        self._skip_idle_ticks = self.device.type == "cpu" and not compile
        type_feats = self.n_types
        ally_feats = 4 + 2 + type_feats + (self.n_actions if scenario.obs_last_action else 0)
        #: per-ally observation size F (80 for SMAC's 5 v 5 Protoss)
        self.obs_size = 4 + m * (4 + 2 + type_feats) + (n - 1) * ally_feats + 2 + type_feats
        #: state size S (120 for SMAC's 5 v 5 Protoss)
        self.state_size = (
            n * (4 + 1 + type_feats)
            + m * (3 + 1 + type_feats)
            + (n * self.n_actions if scenario.state_last_action else 0)
        )
        self._build_constants()
        self._obs_layout = self.observation_entities()
        self._allocate()
        if compile is True:
            # fullgraph: a graph break would silently fall back to many small eager ops. Small
            # batches compile the whole step (one graph: the launch costs of small ops are what a
            # small batch pays for); large ones each tick alone, with the rest eager: inductor
            # fuses a whole step's ticks into one slow kernel at large B (2s3z, one thread:
            # whole step 47k / 24k env-steps/s at B = 256 / 1024, tick by tick 35k / 74k).
            if self.batch_size <= _COMPILE_WHOLE_STEP_UP_TO:
                self._advance = torch.compile(
                    self._advance, dynamic=False, fullgraph=True, options=_WHOLE_STEP_COMPILE_OPTIONS
                )
            else:
                self._tick = torch.compile(
                    self._tick, dynamic=False, fullgraph=True, options=_COMPILE_OPTIONS
                )
        self.seed(seed)
        self.reset()
        # Seed again, so that the first explicit reset draws what this initial one drew (as the
        # navigation core does): constructing with a seed equals constructing, seeding, resetting,
        # and both front-ends' first battle after seed s is the same.
        self.seed(seed)
        if compile == "aot":  # built from the whole state, so after the first reset made it
            from c3f.envs.skirmish.aot import AOTStep

            self._advance = AOTStep(self, _AOT_STEP_OPTIONS)

    # ------------------------------------------------------------------ construction
    def _build_constants(self) -> None:
        s, n, u, dev = self.scenario, self.n_allies, self.n_units, self.device
        names = list(UNIT_TYPES)
        slots: list[str | None] = [*s.allies, *[None] * (n - s.n_allies), *s.enemies]
        slots += [None] * (u - len(slots))
        stats = [UNIT_TYPES[t] if t is not None else UNIT_TYPES[names[0]] for t in slots]

        def const(values, dtype=torch.float32) -> torch.Tensor:
            return torch.tensor(values, dtype=dtype, device=dev)

        self._present = const([t is not None for t in slots], torch.bool)
        #: unit type index of every slot, -1 for absent slots
        self.unit_type = const([names.index(t) if t is not None else -1 for t in slots], torch.long)
        present = self._present.float()
        self._hp_max = const([st.hp for st in stats]) * present
        self._sh_max = const([st.shield for st in stats]) * present
        inv_hp_max = torch.where(self._hp_max > 0, 1.0 / self._hp_max.clamp(min=1e-9), 0.0)
        inv_sh_max = torch.where(self._sh_max > 0, 1.0 / self._sh_max.clamp(min=1e-9), 0.0)
        armor = const([st.armor for st in stats])
        damage = const([st.damage for st in stats])
        bonus = const([st.bonus_vs_armored for st in stats])
        self._armored = const([float(st.armored) for st in stats])
        max_hits = max(st.attacks for st in UNIT_TYPES.values())
        hit_slots = const([[float(h < st.attacks) for st in stats] for h in range(max_hits)])  # [H, U]
        cd_max = const([st.cooldown for st in stats])
        self._radius = const([st.radius for st in stats])
        speed = const([st.speed for st in stats])
        step_len = speed * self.dt  # the farthest a unit walks in one tick
        arrival = torch.where(torch.arange(u, device=dev) >= n, _ARRIVAL_RADIUS, 0.0)
        self._reach = const([st.attack_range + st.radius for st in stats])  # + target radius at use
        cd_state = const([GAME_LOOPS_PER_SECOND / st.cooldown_norm for st in stats])
        onehot = torch.zeros(u, self.n_types, device=dev)
        for i, t in enumerate(slots):
            if t is not None:
                onehot[i, names.index(t)] = 1.0
        is_enemy = torch.arange(u, device=dev) >= n
        enemy_slots = torch.arange(n, u, device=dev)
        ordered_rank = _ORDERED_RANK + torch.arange(n, device=dev, dtype=torch.float32)
        scan_a = SCAN_RANGE + self._radius[:n]  # acquisition distance of each ally as a target
        self._rsum = self._radius[:, None] + self._radius[None, :]
        offdiag = ~torch.eye(u, dtype=torch.bool, device=dev)
        earlier = torch.ones(u, u, dtype=torch.bool, device=dev).tril(-1)
        self._others = torch.tensor(
            [[j for j in range(n) if j != i] for i in range(n)], dtype=torch.long, device=dev
        ).reshape(n, n - 1)
        # A tiny fixed offset between every pair so that two units on the same point still have a
        # line of centres to be pushed apart along (the lower slot goes west).
        sign = torch.sign(torch.arange(u, device=dev)[None, :] - torch.arange(u, device=dev)[:, None]).float()
        tie = sign * 1e-5
        w, h = s.map_size
        self._size = const([w, h])
        self._centre = self._size / 2
        (x0, x1), (y0, y1) = s.walkable
        self._walk_lo, self._walk_hi = const([x0, y0]), const([x1, y1])
        lo = self._walk_lo + self._radius[:, None]
        hi = self._walk_hi - self._radius[:, None]
        dirs = torch.zeros(self.n_actions, 2, device=dev)
        dirs[2:6] = const(_MOVE_DIRS)
        self._action_dirs = dirs * MOVE_AMOUNT
        probe_dirs = const(_MOVE_DIRS) * (MOVE_AMOUNT / 2)  # SMAC probes half the move amount
        self._attack_point = const(s.attack_point if s.attack_point is not None else s.ally_spawn)
        self._spawn = self._formation()
        # The ticks run units first ([U, B] tensors: the battles are the contiguous dim, so every
        # elementwise op and every reduction over units vectorises over battles), with these
        # per-unit constants as columns.
        self._col = SimpleNamespace(
            reach=self._reach[:, None],
            armor=armor[:, None],
            damage=damage[:, None],
            bonus=bonus[:, None],
            hit_slots=hit_slots[..., None],
            earlier=earlier[..., None],
            cd_max=cd_max[:, None],
            sh_max=self._sh_max[:, None],
            enemy_slots=enemy_slots[:, None, None],
            scan_a=scan_a[None, :, None],
            ordered_rank=ordered_rank[None, :, None],
            is_enemy=is_enemy[:, None],
            step_len=step_len[:, None],
            arrival=arrival[:, None],
            rsum=self._rsum[..., None],
            tie=tie[..., None],
            lo_x=lo[:, :1],
            lo_y=lo[:, 1:],
            hi_x=hi[:, :1],
            hi_y=hi[:, 1:],
            inv_hp_max=inv_hp_max[:, None],
            inv_sh_max=inv_sh_max[:, None],
            probe_x=probe_dirs[:, :1],  # [4, 1]
            probe_y=probe_dirs[:, 1:],
            onehot=onehot[..., None],  # [U, T, 1]
            cd_state=cd_state[:, None],
            offdiag=offdiag[..., None],
        )
        team_max = self._hp_max + self._sh_max
        self._ally_total = team_max[:n].sum()
        self._enemy_total = team_max[n:].sum()
        # SMAC's max_reward: every enemy killed, all their hit points and shields, and the win bonus.
        self.max_reward = s.n_enemies * s.reward_death_value + s.reward_win + float(self._enemy_total)
        # A tensor, not a float: a compiled step guards on the value of every Python number it
        # reads, and this is the one that differs between the settings of one team size (3s2z,
        # 2s3z, 1s4z), so as a float every setting compiled the step anew.
        self._reward_div = torch.tensor(
            self.max_reward / s.reward_scale_rate if s.reward_scale else 1.0, device=self.device
        )

    def _formation(self) -> torch.Tensor:
        """Spawn points ``[U, 2]`` before jitter (absent slots sit at the spawn, unused)."""
        s, n = self.scenario, self.n_allies
        allies = (
            list(s.ally_positions) if s.ally_positions is not None else spawn_grid(s.allies, s.ally_spawn)
        )
        enemies = (
            list(s.enemy_positions)
            if s.enemy_positions is not None
            else spawn_grid(s.enemies, s.enemy_spawn, mirrored=True)
        )
        allies += [s.ally_spawn] * (n - s.n_allies)
        enemies += [s.enemy_spawn] * (self.n_enemies - s.n_enemies)
        return torch.tensor(allies + enemies, dtype=torch.float32, device=self.device)

    def _allocate(self) -> None:
        b, u, n, dev = self.batch_size, self.n_units, self.n_allies, self.device
        self.pos = torch.zeros(b, u, 2, device=dev)
        self.hp = torch.zeros(b, u, device=dev)
        self.shield = torch.zeros(b, u, device=dev)
        self.cooldown = torch.zeros(b, u, device=dev)  # seconds until the weapon is ready
        self.since_damage = torch.zeros(b, u, device=dev)  # seconds since the unit last took damage
        self.target = torch.full((b, u), -1, dtype=torch.long, device=dev)  # unit slot index, -1 none
        self.moving = torch.zeros(b, u, dtype=torch.bool, device=dev)  # allies with a move order
        self.move_goal = torch.zeros(b, u, 2, device=dev)
        self.fired_at = torch.full((b, u), -1, dtype=torch.long, device=dev)  # during the last step
        self.last_action = torch.full((b, n), -1, dtype=torch.long, device=dev)  # -1: none yet
        self.step_count = torch.zeros(b, dtype=torch.long, device=dev)
        self.terminated = torch.zeros(b, dtype=torch.bool, device=dev)
        self.truncated = torch.zeros(b, dtype=torch.bool, device=dev)
        self.won = torch.zeros(b, dtype=torch.bool, device=dev)

    # ------------------------------------------------------------------ seeding and reset
    def seed(self, seed: int | Sequence[int]) -> None:
        """Seeds battle ``b``'s private generator with ``seed + b`` (or ``seed[b]``, given one seed
        per battle).

        Args:
            seed: an int, or a sequence of ``batch_size`` ints; negative seeds and seeds above
                2**63 are folded into range.

        Examples:
            >>> from c3f.envs.skirmish.scenario import SkirmishScenario
            >>> a, b = (SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=2) for _ in "ab")
            >>> a.seed(7); a.reset(); b.seed(8); b.reset()
            >>> torch.equal(a.pos[1], b.pos[0])  # battle 1 of seed 7 is battle 0 of seed 8
            True
        """
        if isinstance(seed, (list, tuple)):
            seeds = check_world_seeds(seed, self.batch_size)
        elif isinstance(seed, int) and not isinstance(seed, bool):
            seeds = [seed + b for b in range(self.batch_size)]
        else:
            raise ValueError(f"seed={seed!r}; expected an int or a list of {self.batch_size} ints")
        self._generators = []
        for s in seeds:
            g = torch.Generator(device=self.device)
            g.manual_seed(s % (2**63))
            self._generators.append(g)

    @property
    def done(self) -> torch.Tensor:
        """bool ``[B]``: the battle has ended (terminated or truncated) and awaits a reset.

        Examples:
            >>> from c3f.envs.skirmish.scenario import SkirmishScenario
            >>> SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z")).done.tolist()
            [False]
        """
        return self.terminated | self.truncated

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Starts new episodes in the battles selected by ``mask`` (bool ``[B]``; default: all).

        Args:
            mask: which battles to reset.

        Examples:
            >>> from c3f.envs.skirmish.scenario import SkirmishScenario
            >>> core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=2)
            >>> _ = core.step(torch.ones(2, 5, dtype=torch.long))
            >>> core.reset(torch.tensor([True, False]))
            >>> core.step_count.tolist()
            [0, 1]
        """
        b = self.batch_size
        if mask is None:
            mask = torch.ones(b, dtype=torch.bool, device=self.device)
        elif mask.shape != (b,) or mask.dtype != torch.bool:
            raise ValueError(
                f"mask has shape {tuple(mask.shape)} and dtype {mask.dtype}; expected bool ({b},)"
            )
        idx = mask.nonzero().squeeze(-1)
        k = idx.numel()
        if k == 0:
            return  # nothing changes
        pos = self._spawn.expand(k, -1, -1).clone()
        if self.scenario.spawn_noise > 0:
            noise = torch.stack(
                [
                    torch.rand(self.n_units, 2, generator=self._generators[i], device=self.device)
                    for i in idx.tolist()
                ]
            )
            pos = pos + (2 * noise - 1) * self.scenario.spawn_noise
        # Settle the jittered formations so that nobody starts overlapping.
        x, y, _ = self._separate(pos[..., 0].T, pos[..., 1].T, self._present.expand(k, -1).float().T, 8)
        pos = torch.stack([x.T, y.T], -1)
        self.pos[idx] = pos
        self.hp[idx] = self._hp_max
        self.shield[idx] = self._sh_max
        for t in (self.cooldown, self.since_damage):
            t[idx] = 0.0
        for t in (self.target, self.fired_at, self.last_action):
            t[idx] = -1
        self.moving[idx] = False
        self.move_goal[idx] = self._attack_point  # enemies attack-move there; allies set theirs
        self.step_count[idx] = 0
        for t in (self.terminated, self.truncated, self.won):
            t[idx] = False
        self._refresh(None if k == b else idx)

    # ------------------------------------------------------------------ stepping
    def step(
        self, actions: torch.Tensor, *, strict: bool = True, name: str = "actions"
    ) -> dict[str, torch.Tensor]:
        """Advances every battle by one step (``STEP_SECONDS``) under the allies' actions.

        Battles that are already done are frozen: they do not change and report reward 0 and
        their done flags again until they are reset.

        Args:
            actions: int ``[B, N]``, one action per allied slot.

        Keyword Args:
            strict: raise ``ValueError`` on an action the mask forbids; if ``False``, such an action
                becomes stop (live unit) or no-op (dead unit), as smaclite does.
            name: how the actions are called in error messages.

        Returns:
            ``reward`` float ``[B]``, ``terminated``, ``truncated``, ``won`` bool ``[B]``.

        Examples:
            >>> from c3f.envs.skirmish.scenario import SkirmishScenario
            >>> core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z"), batch_size=2)
            >>> out = core.step(torch.tensor([[1, 2, 3, 4, 5]] * 2))  # stop, north, south, east, west
            >>> sorted(out), out["reward"].shape
            (['reward', 'terminated', 'truncated', 'won'], torch.Size([2]))
        """
        return self._advance(self._check_actions(actions, strict, name))

    def _advance(self, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """:meth:`step` after the action check: the orders, the ticks, reward, outcome, refresh."""
        n = self.n_allies
        active = ~self.done
        active_u = active.unsqueeze(-1)
        prev_alive = self.hp > 0
        prev_health = self.hp + self.shield
        self._apply_orders(actions, active)
        self._run_ticks(active)

        alive = self.hp > 0
        # SMAC's reward_battle: the drop in (hp + shield) of units alive at the start of the step
        # (a unit that died counts its whole previous health; shield regeneration counts negative).
        lost = (prev_health - self.hp - self.shield) * prev_alive
        died = (prev_alive & ~alive).float()
        dealt, kills = lost[:, n:].sum(-1), died[:, n:].sum(-1)
        taken, deaths = lost[:, :n].sum(-1), died[:, :n].sum(-1)
        s = self.scenario
        if s.reward_only_positive:
            reward = (dealt + s.reward_death_value * kills).abs()
        else:
            reward = (
                dealt
                + s.reward_death_value * kills
                - s.reward_negative_scale * (taken + s.reward_death_value * deaths)
            )
        allies_left, enemies_left = alive[:, :n].any(-1), alive[:, n:].any(-1)
        won = active & allies_left & ~enemies_left
        lost_battle = active & ~allies_left & enemies_left
        terminated = active & ~(allies_left & enemies_left)  # a win, a defeat or a draw
        reward = reward + s.reward_win * won + s.reward_defeat * lost_battle
        reward = torch.where(active, reward / self._reward_div, 0.0)
        self.step_count += active
        truncated = active & ~terminated & (self.step_count >= s.episode_limit)
        self.terminated |= terminated
        self.truncated |= truncated
        self.won |= won
        self.last_action = torch.where(active_u, actions, self.last_action)
        self._refresh()
        return {
            "reward": reward,
            "terminated": self.terminated.clone(),
            "truncated": self.truncated.clone(),
            "won": won,
        }

    def _check_actions(self, actions: torch.Tensor, strict: bool, name: str) -> torch.Tensor:
        shape = (self.batch_size, self.n_allies)
        if not isinstance(actions, torch.Tensor):
            raise ValueError(f"{name}={actions!r}; expected an int tensor of shape {shape}")
        if tuple(actions.shape) != shape:
            raise ValueError(
                f"{name} has shape {tuple(actions.shape)}; expected {shape} (battles, allied slots)"
            )
        if actions.dtype.is_floating_point or actions.dtype.is_complex or actions.dtype == torch.bool:
            raise ValueError(f"{name} has dtype {actions.dtype}; expected an integer dtype")
        actions = actions.to(device=self.device, dtype=torch.long)
        # The common case in few ops (at one battle each op costs microseconds, a tenth of a
        # compiled step): one min/max for the range, one gather for the masks.
        low, high = torch.aminmax(actions)
        if low.item() < 0 or high.item() >= self.n_actions:
            out_of_range = (actions < 0) | (actions >= self.n_actions)
            b, i = out_of_range.nonzero()[0].tolist()
            raise ValueError(
                f"{name}[{b}, {i}] = {actions[b, i].item()} is out of range; expected an action in [0, {self.n_actions})"
            )
        ok = self.action_mask.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        if ok.all():
            return actions
        ok = ok | self.done.unsqueeze(-1)  # a battle that is over takes any action
        if strict:
            if not ok.all():
                b, i = (~ok).nonzero()[0].tolist()
                allowed = self.action_mask[b, i].nonzero().squeeze(-1).tolist()
                raise ValueError(
                    f"{name}[{b}, {i}] = {actions[b, i].item()} is not available to agent {i} of battle {b}; "
                    f"expected one of {allowed} (a dead agent may only no-op (0); attack 6 + j needs enemy j "
                    f"alive and within {SHOOT_RANGE:g})"
                )
            return actions
        fallback = (self.hp[:, : self.n_allies] > 0).long()  # stop if alive, no-op if dead
        return torch.where(ok, actions, fallback)

    def _apply_orders(self, actions: torch.Tensor, active: torch.Tensor) -> None:
        n = self.n_allies
        live = (self.hp[:, :n] > 0) & active.unsqueeze(-1)
        is_move = live & (actions >= 2) & (actions < N_ACTIONS_NO_ATTACK)
        is_attack = live & (actions >= N_ACTIONS_NO_ATTACK)
        self.moving[:, :n] = is_move
        self.move_goal[:, :n] = self.pos[:, :n] + self._action_dirs[actions]
        self.target[:, :n] = torch.where(is_attack, actions - N_ACTIONS_NO_ATTACK + n, -1)

    def _run_ticks(self, active: torch.Tensor) -> None:
        """The step's ``substeps`` ticks, on the battle state turned units first (``[U, B]``)."""
        tick = {
            "x": self.pos[..., 0].T,
            "y": self.pos[..., 1].T,
            "hp": self.hp.T,
            "shield": self.shield.T,
            "cooldown": self.cooldown.T,
            "since_damage": self.since_damage.T,
            "target": self.target.T,
            "fired_at": torch.full_like(self.target.T, -1),
            # Distances at the start of the tick: those of the last tick's move, before its collision
            # push (exact at the first tick of a step), so every tick computes one pairwise matrix.
            "dist": self._dist,  # [i, j, B]
        }
        tick = {k: v.contiguous() for k, v in tick.items()}
        moving, goal_x, goal_y = self.moving.T, self.move_goal[..., 0].T, self.move_goal[..., 1].T
        active = active.unsqueeze(0)  # [1, B]
        for _ in range(self.scenario.substeps):
            self._tick(tick, active, moving, goal_x, goal_y)
        self.pos = torch.stack([tick["x"].T, tick["y"].T], -1)
        for name in ("hp", "shield", "cooldown", "since_damage", "target", "fired_at"):
            # clone, not contiguous(): at B = 1 the transposed [1, U] view counts as contiguous
            # with strides (1, 1), the allocated state has (U, 1), and a compiled step guards on
            # strides (it compiled once more after the first step).
            setattr(self, name, tick[name].T.clone(memory_format=torch.contiguous_format))

    def _tick(
        self,
        tick: dict[str, torch.Tensor],
        active: torch.Tensor,
        moving: torch.Tensor,
        goal_x: torch.Tensor,
        goal_y: torch.Tensor,
    ) -> None:
        """One tick of the rules (see the module docstring), on the units-first state ``tick``
        (``[U, B]``, ``dist [U, U, B]``), updated in place of its entries."""
        n, dt, col = self.n_allies, self.dt, self._col
        x, y, hp, dist = tick["x"], tick["y"], tick["hp"], tick["dist"]

        # --- 1. attacks on the current targets (this step's orders, the AI's last choice; both
        # only ever name live units of live attackers, see 3.), by units of battles still running
        target = tick["target"]
        tc = target.clamp(min=0)
        reach = col.reach + self._radius[tc]
        in_reach = (target >= 0) & (dist.gather(1, tc.unsqueeze(1)).squeeze(1) <= reach)
        fire = in_reach & (tick["cooldown"] < dt) & active  # the weapon gets ready during this tick
        # On CPU a tick in which nobody fires (most ticks of a small batch) skips the hit
        # resolution (see __init__ for where it always runs).
        if self._skip_idle_ticks and not bool(fire.any()):
            shield, damaged = tick["shield"], torch.zeros_like(fire)
        else:
            hit_damage = torch.where(fire, col.damage + col.bonus * self._armored[tc], 0.0)
            hp, shield, _ = resolve_attacks(
                hp, tick["shield"], col.armor, tc, hit_damage, col.hit_slots, col.earlier
            )
            # Every hit lowers the shield or the hit points (by at least MIN_HIT_DAMAGE). (Not
            # resolve_attacks' last attacker: inside the compiled graph its scatter_reduce "amax"
            # came out wrong, -1 for a unit that had been hit, on torch 2.13 CPU.)
            damaged = (hp < tick["hp"]) | (shield < tick["shield"])
            tick["fired_at"] = torch.where(fire, target, tick["fired_at"])
        # The fire time is the moment the weapon got ready (or the tick start): the remainder of the
        # tick counts toward the next cooldown, so the attack rate is exact at any tick length.
        tick["cooldown"] = (tick["cooldown"] + col.cd_max * fire - dt).clamp(min=0.0)  # (stays >= 0)

        # --- 2. shields: regeneration over the part of this tick after 10 s without damage
        since = tick["since_damage"] * ~damaged + dt
        tick["since_damage"] = since
        regen = (since - SHIELD_REGEN_DELAY).clamp(min=0.0, max=dt) * (SHIELD_REGEN_RATE * active)
        alive = hp > 0
        tick["hp"] = hp
        tick["shield"] = torch.minimum(shield + regen, col.sh_max) * alive
        act = alive & active

        # --- 3. targets, right after the deaths of this tick. Allies: the attack order lapses when
        # its target dies. Enemies (the built-in AI): keep, else acquire, else attack-move.
        alive_a = alive[:n]
        tgt_a = target[:n]
        tgt_a = torch.where(alive.gather(0, tgt_a.clamp(min=0)) & (tgt_a >= 0), tgt_a, -1)
        # ordered[e, a, b]: live ally a's attack order names enemy e
        ordered = (tgt_a.unsqueeze(0) == col.enemy_slots) & alive_a.unsqueeze(0)
        tgt_e = target[n:]
        ti = tgt_e.clamp(min=0)
        d_ea = dist[n:, :n]  # [M, N, B]
        d_cur = d_ea.gather(1, ti.unsqueeze(1)).squeeze(1)
        in_reach = d_cur <= col.reach[n:] + self._radius[ti]
        keep = (
            (tgt_e >= 0) & alive_a.gather(0, ti) & (in_reach | ordered.gather(1, ti.unsqueeze(1)).squeeze(1))
        )
        in_scan = alive_a.unsqueeze(0) & (d_ea < col.scan_a)
        rank = torch.where(in_scan, d_ea, torch.where(ordered, col.ordered_rank, math.inf))
        best_rank, best = rank.min(1)
        tgt_e = torch.where(keep, tgt_e, torch.where(best_rank < math.inf, best, -1))
        target = torch.where(act, torch.cat([tgt_a, tgt_e], 0), -1)
        tick["target"] = target

        # --- 4. movement toward the target (until within reach), the move point or the attack point
        has_t = target >= 0
        tc = target.clamp(min=0)
        reach = col.reach + self._radius[tc]
        chase = has_t & (dist.gather(1, tc.unsqueeze(1)).squeeze(1) > reach)
        walk = act & (chase | torch.where(col.is_enemy, ~has_t, moving))
        # Units attacking in reach hold their ground (as in SC2): in a collision the other unit
        # takes (almost) all of the push, so a melee unit is not shoved out of its reach.
        give = torch.where(has_t & ~chase, _HOLD_GIVE, 1.0) * act
        delta_x = torch.where(chase, x.gather(0, tc), goal_x) - x
        delta_y = torch.where(chase, y.gather(0, tc), goal_y) - y
        d = _norm(delta_x, delta_y)
        stop = torch.where(chase, reach - _REACH_SLACK, col.arrival)
        length = torch.minimum(col.step_len, d - stop).clamp(min=0.0)
        fraction = torch.where(walk, length / d.clamp(min=1e-9), 0.0)
        tick["x"], tick["y"], tick["dist"] = self._separate(
            x + delta_x * fraction, y + delta_y * fraction, give, self._passes
        )

    def _separate(
        self, x: torch.Tensor, y: torch.Tensor, give: torch.Tensor, passes: int = 1
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``passes`` Jacobi passes of circle separation, each followed by the map clamp; units first.

        Args:
            x, y: ``[U, B]`` positions.
            give: ``[U, B]`` how readily each unit yields, > 0 (0: takes no part, e.g. dead). Of
                an overlapping pair ``(i, j)``, unit ``i`` moves back by ``give_i / (give_i +
                give_j)`` of the overlap.
            passes: number of passes.

        Returns:
            The new ``x, y`` and the pairwise distances ``[U, U, B]`` before the first push.
        """
        col = self._col
        gi, gj = give.unsqueeze(1), give.unsqueeze(0)
        share = gi / (gi + gj).clamp(min=1e-9) * (gj > 0)  # [i, j, B]: i's share of the pair's overlap
        first = None
        for _ in range(passes):
            # The tie offset gives two units on the same point a line of centres (the lower slot
            # goes west); a unit's own entry has dx = dy = 0 and so never pushes itself.
            dx = x.unsqueeze(0) - x.unsqueeze(1) + col.tie  # dx[i, j] = x_j - x_i
            dy = y.unsqueeze(0) - y.unsqueeze(1)
            dist = torch.hypot(dx, dy)
            first = dist if first is None else first
            scale = (col.rsum - dist).clamp(min=0.0) * share / dist.clamp(min=1e-9)
            x = (x - (scale * dx).sum(1)).clamp(min=col.lo_x, max=col.hi_x)
            y = (y - (scale * dy).sum(1)).clamp(min=col.lo_y, max=col.hi_y)
        return x, y, first

    # ------------------------------------------------------------------ observations
    def _refresh(self, idx: torch.Tensor | None = None) -> None:
        """Recomputes the observation, mask, state, adjacency and metrics from the battle state: of
        every battle, or only of the battles ``idx`` (int ``[k]``; a reset of a few battles then
        costs a few battles' work, not the whole batch's).

        The rows of ``idx`` are written out of place: tensors handed out before (the front-ends'
        last observations) keep their values."""
        if idx is None:
            out = self._observe(self.pos, self.hp, self.shield, self.cooldown, self.last_action)
            self._dist = out.pop("dist")
            for name, value in out.items():
                setattr(self, name, value)
            return
        sel = (self.pos[idx], self.hp[idx], self.shield[idx], self.cooldown[idx], self.last_action[idx])
        out = self._observe(*sel)
        self._dist = _rows_replaced(self._dist, -1, idx, out.pop("dist"))
        for name, value in out.items():
            setattr(self, name, _rows_replaced(getattr(self, name), 0, idx, value))

    def _observe(
        self,
        pos: torch.Tensor,
        hp: torch.Tensor,
        shield: torch.Tensor,
        cooldown: torch.Tensor,
        last_action: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """The observation, mask, state, adjacency, metrics and pairwise distances of the battles
        whose state is given (batch-first, as the core holds it).

        Computed units first (``[U, B]``, as the ticks), and turned batch-first at the end; the
        distances stay units first (``dist [U, U, B]``, exact for the first tick of the next step)."""
        n, col = self.n_allies, self._col
        x, y = pos[..., 0].T, pos[..., 1].T  # [U, B]
        dx = x.unsqueeze(0) - x.unsqueeze(1)  # dx[i, j] = x_j - x_i
        dy = y.unsqueeze(0) - y.unsqueeze(1)
        dist = torch.hypot(dx, dy)  # [i, j, B]
        alive = (hp > 0).T
        al = alive[:n]
        alf = al.float()
        onehot = col.onehot.expand(-1, -1, x.shape[1])  # [U, T, B]
        hpf, shf = hp.T * col.inv_hp_max, shield.T * col.inv_sh_max
        # Move availability: the point half a move ahead is walkable.
        px = x[:n].unsqueeze(1) + col.probe_x  # [N, 4, B]
        py = y[:n].unsqueeze(1) + col.probe_y
        walk_lo, walk_hi = self._walk_lo, self._walk_hi
        can_move = (px >= walk_lo[0]) & (px < walk_hi[0]) & (py >= walk_lo[1]) & (py < walk_hi[1])
        can_move = can_move & al.unsqueeze(1)
        d_e = dist[:n, n:]  # [N, M, B]
        seen_e = al.unsqueeze(1) & alive[n:].unsqueeze(0) & (d_e < SIGHT_RANGE)
        attackable = seen_e & (d_e <= SHOOT_RANGE)
        mask = torch.cat([~al.unsqueeze(1), al.unsqueeze(1), can_move, attackable], 1)  # [N, A, B]

        last_action = self._last_action_onehot(last_action)  # [B, N, A], for the observation and the state
        # The observation, written block by block into one units-first buffer [N, F, B] and turned
        # batch-first once; every feature of a unit that is not seen (or of a dead observer) is 0.
        # Features are those of SMAC, at the offsets of observation_entities() (see the class doc).
        t, layout = self.n_types, self._obs_layout

        def block(name: str) -> torch.Tensor:  # [N, count, size, B], a view of obs
            slots = layout[name]
            return obs[:, slots.start : slots.start + slots.count * slots.size].unflatten(
                1, (slots.count, slots.size)
            )

        obs = x.new_empty(n, self.obs_size, x.shape[1])
        block("moves")[:, 0] = can_move  # [N, 4, B]
        se = seen_e.float()
        near = se / SIGHT_RANGE
        enemy = block("enemies")  # [N, M, 6 + T, B]
        enemy[:, :, 0] = attackable
        enemy[:, :, 1] = d_e * near
        enemy[:, :, 2] = dx[:n, n:] * near
        enemy[:, :, 3] = dy[:n, n:] * near
        enemy[:, :, 4] = hpf[n:] * se
        enemy[:, :, 5] = shf[n:] * se
        enemy[:, :, 6:] = col.onehot[n:] * se.unsqueeze(2)
        if n > 1:
            others = self._others  # [N, N - 1]: the other allies of each ally, in slot order
            rel_x, rel_y = x[others] - x[:n].unsqueeze(1), y[others] - y[:n].unsqueeze(1)  # [N, N - 1, B]
            d_a = _norm(rel_x, rel_y)
            sa = (al.unsqueeze(1) & alive[others] & (d_a < SIGHT_RANGE)).float()
            near = sa / SIGHT_RANGE
            ally = block("allies")  # [N, N - 1, 6 + T (+ A), B]
            ally[:, :, 0] = sa
            ally[:, :, 1] = d_a * near
            ally[:, :, 2] = rel_x * near
            ally[:, :, 3] = rel_y * near
            ally[:, :, 4] = hpf[others] * sa
            ally[:, :, 5] = shf[others] * sa
            ally[:, :, 6 : 6 + t] = col.onehot[others] * sa.unsqueeze(2)
            if self.scenario.obs_last_action:
                ally[:, :, 6 + t :] = last_action.permute(1, 2, 0)[others] * sa.unsqueeze(2)
        own = block("self")[:, 0]  # [N, 2 + T, B]
        own[:, 0] = hpf[:n] * alf
        own[:, 1] = shf[:n] * alf
        own[:, 2:] = onehot[:n] * alf.unsqueeze(1)
        observation = _batch_first(obs)

        # The state: every unit's features (dead ones zeros), allies then enemies, then last actions.
        sx, sy = (x - self._centre[0]) / self._size[0], (y - self._centre[1]) / self._size[1]
        cd = cooldown.T * col.cd_state
        ally_state = torch.cat([torch.stack([hpf, cd, sx, sy, shf], 1)[:n], onehot[:n]], 1) * alf.unsqueeze(1)
        enemy_state = torch.cat([torch.stack([hpf, sx, sy, shf], 1)[n:], onehot[n:]], 1) * alive[
            n:
        ].float().unsqueeze(1)
        parts = [_batch_first(ally_state).flatten(1), _batch_first(enemy_state).flatten(1)]
        if self.scenario.state_last_action:
            parts.append(last_action.flatten(1))
        adjacency = al.unsqueeze(1) & al.unsqueeze(0) & (dist[:n, :n] < SIGHT_RANGE) & col.offdiag[:n, :n]
        team = hp + shield
        return {
            "dist": dist,
            "action_mask": _batch_first(mask),
            "observation": observation,
            "state": torch.cat(parts, -1),
            "adjacency": _batch_first(adjacency),
            "alive": al.T.contiguous(),
            "ally_hp_loss": 1.0 - team[:, :n].sum(-1) / self._ally_total,
            "enemy_hp_loss": 1.0 - team[:, n:].sum(-1) / self._enemy_total,
        }

    def _last_action_onehot(self, la: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.one_hot(la.clamp(min=0), self.n_actions).float() * (la >= 0).unsqueeze(-1)

    # ------------------------------------------------------------------ helpers
    def ally_types(self) -> torch.Tensor:
        """int64 ``[N]``: unit type index of every allied slot (-1 for absent slots).

        Examples:
            >>> from c3f.envs.skirmish.scenario import SkirmishScenario
            >>> SkirmishCore(SkirmishScenario.from_name("1s4z_vs_2s3z"), max_allies=6).ally_types().tolist()
            [0, 1, 1, 1, 1, -1]
        """
        return self.unit_type[: self.n_allies]

    def observation_entities(self) -> dict[str, EntitySlots]:
        """The observation layout of the class docstring as entity blocks (the tokens of UPDeT):
        ``self`` (own hp, shield, type one-hot), ``moves`` (the 4 move-availability bits), ``enemies``
        (``M`` x ``[attackable, dist, dx, dy, hp, shield, type]``; enemy ``i``'s own action is
        "attack ``i``", action ``6 + i``; no presence flag: an unseen enemy's block is zeros) and
        ``allies`` (``N - 1`` x ``[visible, ...]``, there when visible).

        Examples:
            >>> from c3f.envs.skirmish.scenario import SkirmishScenario
            >>> core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s4z"))
            >>> core.observation_entities()["enemies"]
            EntitySlots(start=4, count=6, size=8, presence=None, first_action=6)
        """
        n, m, t = self.n_allies, self.n_enemies, self.n_types
        enemy = 6 + t
        ally = enemy + (self.n_actions if self.scenario.obs_last_action else 0)
        out = {
            "self": EntitySlots(self.obs_size - (2 + t), 1, 2 + t),
            "moves": EntitySlots(0, 1, 4),
            "enemies": EntitySlots(4, m, enemy, first_action=N_ACTIONS_NO_ATTACK),
        }
        if n > 1:
            out["allies"] = EntitySlots(4 + m * enemy, n - 1, ally, presence=0)
        return out

    def __repr__(self) -> str:
        return (
            f"SkirmishCore({self.scenario.name}, batch_size={self.batch_size}, n_allies={self.n_allies}, "
            f"n_enemies={self.n_enemies}, device={self.device}, compile={self.compiled!r})"
        )
