"""The skirmish step at one battle, built ahead of time (``compile="aot"``) against ``torch.compile``.

At B = 1 the compiled core (``SkirmishCore(compile=True)``, one ``torch.compile`` graph per step)
spends about half its step in the Python around its generated code (dynamo's frame entry and
guards, AOTAutograd's runtime wrapper, the write-back of the state). ``compile="aot"``
(:mod:`c3f.envs.skirmish.aot`) exports the same step, builds it with AOTInductor and calls the
library's flat entry. Arms, on the same scenario, in interleaved rounds (each arm first in turn):

- ``core, torch.compile`` / ``core, aot``: ``SkirmishCore.step`` (the action check included);
- ``env, torch.compile`` / ``env, aot``: the TorchRL env, ``SkirmishEnv.step_and_maybe_reset``
  (what a collector calls), on those cores;
- ``aot generated code``: the built library on a fixed state, no Python around it (a lower bound
  of any wrapper of this build);
- ``TorchRL floor``: ``step_and_maybe_reset`` of an env with ``SkirmishEnv``'s specs whose
  ``_step`` only hands back a copy of one fixed output (no battle, never done): what TorchRL's
  own step path and the policy cost: a lower bound of an ``EnvBase`` env with these specs stepped
  through ``step_and_maybe_reset`` (a collector's own work excluded).

Every step arm includes a cheap valid policy (each unit's highest available action: attack an
enemy in range, else move west; no-op when dead: the graph has no data-dependent branch, so its
cost does not depend on the actions) and the resets of finished battles (the floor has none).
After the rounds, a cProfile of the ``core, torch.compile`` arm gives the time of that core's own
generated call (``inductor_entry_cpp``), the counterpart of the ``aot generated code`` arm.
First, the two cores are checked equal over ``--check-steps`` steps (every tensor, bit for bit),
or the benchmark stops.

The build takes minutes once per setting and batch size (kept in ``c3f.envs.skirmish.aot.cache_dir()``;
``--build-only`` builds and exits, so the build can run beside other work and the timing on a
quiet machine).

Usage::

    python benchmarks/ab_skirmish_aoti.py --build-only   # minutes, once
    python benchmarks/ab_skirmish_aoti.py --rounds 16
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

import torch
from common import machine_description

from c3f.envs.skirmish import SkirmishEnv, SkirmishScenario
from c3f.envs.skirmish.core import SkirmishCore


def highest_available(mask: torch.Tensor) -> torch.Tensor:
    return (mask * torch.arange(mask.shape[-1])).argmax(-1)


def core_round(core: SkirmishCore, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        if core.done.all():
            core.reset()
        core.step(highest_available(core.action_mask))
    return (time.perf_counter() - start) / n


def env_round(env: SkirmishEnv, state: dict, n: int) -> float:
    td = state["td"]
    start = time.perf_counter()
    for _ in range(n):
        td.set(("agents", "action"), highest_available(td.get(("agents", "action_mask"))))
        _, td = env.step_and_maybe_reset(td)
    state["td"] = td
    return (time.perf_counter() - start) / n


class TorchRLFloor(SkirmishEnv):
    """``SkirmishEnv``'s specs and output layout, no battle: ``_step`` copies one fixed output."""

    def _step(self, tensordict):
        out = self._fixed.copy()  # shallow, as cheap as handing back tensors gets
        out.set("reward", self._reward.clone())
        return out


def torchrl_floor(scenario: SkirmishScenario) -> TorchRLFloor:
    env = TorchRLFloor(scenario, seed=0)
    env._fixed, env._reward = env.reset(), torch.zeros(1)
    return env


def generated_code_round(core: SkirmishCore, n: int) -> float:
    step = core._advance  # the AOTStep: its library's flat entry on copies of one state
    fixed = [highest_available(core.action_mask), *(getattr(core, k) for k in step.names)]
    inputs = [[t.clone() for t in fixed] for _ in range(n)]  # the clones outside the clock
    start = time.perf_counter()
    for flat in inputs:
        step._run(flat)
    return (time.perf_counter() - start) / n


def generated_call_us(run_arm, steps: int) -> float:
    """us per step in the compiled graph's own C++ entry, from a cProfile of ``run_arm(steps)``."""
    profile = cProfile.Profile()
    profile.enable()
    run_arm(steps)
    profile.disable()
    # a built-in's key is ("~", 0, "<built-in method ...inductor_entry_cpp>"); its stats' [2] is its own time
    entry = [v[2] for k, v in pstats.Stats(profile).stats.items() if "inductor_entry_cpp" in k[2]]
    return sum(entry) / steps * 1e6 if entry else float("nan")


def check_equal(scenario: SkirmishScenario, steps: int) -> None:
    ahead = SkirmishCore(scenario, seed=7, compile="aot")
    compiled = SkirmishCore(scenario, seed=7, compile=True)
    draw = torch.Generator().manual_seed(0)
    for _ in range(steps):
        actions = torch.multinomial(compiled.action_mask[0].float(), 1, generator=draw).T
        a, c = ahead.step(actions), compiled.step(actions)
        same = all(torch.equal(a[k], c[k]) for k in c) and all(
            torch.equal(getattr(ahead, k), v)
            for k, v in vars(compiled).items()
            if isinstance(v, torch.Tensor)
        )
        if not same:
            raise SystemExit("the aot core's step differs from the compiled core's: not the same step")
        if compiled.done.all():
            ahead.reset()
            compiled.reset()
    print(f"aot against torch.compile over {steps} steps of random valid actions: every tensor equal")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenario", default="2s3z_vs_2s3z")
    parser.add_argument("--build-only", action="store_true", help="build the step (if not kept) and exit")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300, help="steps per arm and round")
    parser.add_argument("--check-steps", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(machine_description())
    scenario = SkirmishScenario.from_name(args.scenario)
    ahead = SkirmishCore(scenario, seed=0, compile="aot")
    print(f"aot step: {ahead._advance.path}")
    if args.build_only:
        return
    check_equal(scenario, args.check_steps)
    compiled = SkirmishCore(scenario, seed=0, compile=True)
    envs = {kind: SkirmishEnv(scenario, seed=0, compile_core=kind) for kind in (True, "aot")}
    envs["floor"] = torchrl_floor(scenario)
    states = {kind: {"td": env.reset()} for kind, env in envs.items()}
    arms = {
        "core, torch.compile": lambda n: core_round(compiled, n),
        "core, aot": lambda n: core_round(ahead, n),
        "env, torch.compile": lambda n: env_round(envs[True], states[True], n),
        "env, aot": lambda n: env_round(envs["aot"], states["aot"], n),
        "aot generated code": lambda n: generated_code_round(ahead, n),
        "TorchRL floor": lambda n: env_round(envs["floor"], states["floor"], n),
    }
    for arm in arms.values():
        arm(30)  # warm-up: the first calls of each graph
    times: dict[str, list[float]] = {k: [] for k in arms}
    order = list(arms)
    for r in range(args.rounds):
        for name in order[r % len(order) :] + order[: r % len(order)]:
            times[name].append(arms[name](args.steps))
    print(f"B = 1, {args.scenario}, {args.rounds} rounds x {args.steps} steps; us per step (env-steps/s):")
    for name, t in times.items():
        med = statistics.median(t)
        print(
            f"{name:>20}  median {med * 1e6:7.0f} ({1 / med:5.0f})  min {min(t) * 1e6:7.0f}  max {max(t) * 1e6:7.0f}"
        )
    own = generated_call_us(arms["core, torch.compile"], args.steps * 2)
    print(
        f"the torch.compile core's own generated call (cProfile of {args.steps * 2} steps): {own:.0f} us per step"
    )


if __name__ == "__main__":
    main()
