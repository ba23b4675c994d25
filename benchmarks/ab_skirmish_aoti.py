"""Where a compiled skirmish step at one battle spends its time: the generated code, or the call around it.

The question this answers: at B = 1 the compiled core (``SkirmishCore(compile=True)``, one
``torch.compile`` graph per step) stays below the 2,000 env-steps/s goal of issue 12. If the time
were dynamo's frame entry, its guards and AOTAutograd's runtime wrapper, an ahead-of-time build of
the same step (``torch.export`` + AOTInductor: a C++ library called with a flat list of tensors)
would remove it. Three arms, on the same battles, in interleaved rounds:

- ``torch.compile``: the core's own compiled ``_advance`` (what ``SkirmishCore(compile=True)`` runs);
- ``AOTI``: the same step exported and built by AOTInductor, its state passed in and written back;
- ``AOTI loader``: that library's own entry (``loader.run``, a flat list of tensors in and out;
  internal to torch), the state written back;
- ``AOTI kernel``: ``loader.run`` on a fixed state: the generated code alone, no Python around it
  (a lower bound of any wrapper).

Each step arm includes a cheap valid policy and the resets of finished battles.

Before timing, the AOTI step is checked against the compiled core over ``--check-steps`` steps of
random valid actions (every state tensor, reward and done flag). The AOTI build takes minutes
(``--package`` reuses one built from the same ``core.py``).

Usage::

    python benchmarks/ab_skirmish_aoti.py --package /tmp/skirmish_step_b1.pt2
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from pathlib import Path

import torch
from common import machine_description

from c3f.envs.skirmish import SkirmishScenario
from c3f.envs.skirmish.core import SkirmishCore

OUTPUTS = ("reward", "terminated", "truncated", "won")


def state_names(core: SkirmishCore) -> list[str]:
    """Every tensor the core holds (its battle state, the layouts it writes, its constants)."""
    return [k for k, v in vars(core).items() if isinstance(v, torch.Tensor)]


class FunctionalStep(torch.nn.Module):
    """``SkirmishCore._advance`` as a function of the actions and the core's tensors, for export."""

    def __init__(self, core: SkirmishCore) -> None:
        super().__init__()
        self.shell = copy.copy(core)
        self.shell._skip_idle_ticks = False  # the eager shortcut branches on data; the compiled step does not
        self.names = state_names(core)

    def forward(self, actions: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        for k, v in zip(self.names, state, strict=True):
            setattr(self.shell, k, v)
        out = SkirmishCore._advance(self.shell, actions)
        return tuple(out[k] for k in OUTPUTS) + tuple(getattr(self.shell, k) for k in self.names)


def build(core: SkirmishCore, package: Path):
    if not package.exists():
        actions = torch.ones(core.batch_size, core.n_allies, dtype=torch.long)
        state = tuple(getattr(core, k) for k in state_names(core))
        start = time.perf_counter()
        program = torch.export.export(FunctionalStep(core), (actions, *state), strict=False)
        torch._inductor.aoti_compile_and_package(program, package_path=str(package))
        print(f"AOTI build: {time.perf_counter() - start:.0f} s -> {package}")
    return torch._inductor.aoti_load_package(str(package))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenario", default="2s3z_vs_2s3z")
    parser.add_argument("--package", type=Path, default=Path("/tmp/skirmish_step_b1.pt2"))
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300, help="steps per arm and round")
    parser.add_argument("--check-steps", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(machine_description())
    scenario = SkirmishScenario.from_name(args.scenario)
    compiled = SkirmishCore(scenario, batch_size=1, compile=True, seed=0)
    ahead = SkirmishCore(scenario, batch_size=1, compile=False, seed=0)
    step_library = build(ahead, args.package)
    names = state_names(ahead)

    def aoti_step(core: SkirmishCore, actions: torch.Tensor) -> dict:
        out = step_library(actions, *[getattr(core, k) for k in names])
        for k, v in zip(names, out[len(OUTPUTS) :], strict=True):
            setattr(core, k, v)
        return dict(zip(OUTPUTS, out[: len(OUTPUTS)], strict=True))

    def loader_step(core: SkirmishCore, actions: torch.Tensor) -> dict:
        # the library's own entry, a flat list in and out: what a c3f AOT path would call
        out = step_library.loader.run([actions, *(getattr(core, k) for k in names)])
        for k, v in zip(names, out[len(OUTPUTS) :], strict=True):
            setattr(core, k, v)
        return dict(zip(OUTPUTS, out[: len(OUTPUTS)], strict=True))

    draw = torch.Generator().manual_seed(0)

    def random_valid(core: SkirmishCore) -> torch.Tensor:
        return torch.multinomial(core.action_mask[0].float(), 1, generator=draw).reshape(1, -1)

    worst = 0.0
    for _ in range(args.check_steps):
        actions = random_valid(compiled)
        a, b = compiled._advance(actions), aoti_step(ahead, actions)
        for k in names:
            if not torch.equal(getattr(compiled, k), getattr(ahead, k)):
                worst = max(
                    worst, (getattr(compiled, k).double() - getattr(ahead, k).double()).abs().max().item()
                )
        if not all(torch.equal(a[k], b[k]) for k in OUTPUTS[1:]):
            raise SystemExit("the AOTI step's done flags differ from the compiled core's")
        worst = max(worst, (a["reward"] - b["reward"]).abs().max().item())
        if compiled.done.all():
            compiled.reset()
            ahead.reset()
    print(f"AOTI against torch.compile over {args.check_steps} steps: largest difference {worst:.3g}")

    fixed = [getattr(ahead, k).clone() for k in names]
    ones = torch.ones(1, ahead.n_allies, dtype=torch.long)

    def kernel_round(n: int) -> float:
        inputs = [[ones, *(t.clone() for t in fixed)] for _ in range(n)]  # clones outside the clock
        start = time.perf_counter()
        for x in inputs:
            step_library.loader.run(x)
        return (time.perf_counter() - start) / n

    def step_round(core: SkirmishCore, step, n: int) -> float:
        # The step's graph has no data-dependent branch, so its cost does not depend on the actions:
        # a cheap valid policy (each unit's highest available action: attack an enemy in range, else
        # move west; no-op when dead) keeps the clock on the step.
        index = torch.arange(core.n_actions)
        start = time.perf_counter()
        for _ in range(n):
            if core.done.all():
                core.reset()
            step(core, (core.action_mask * index).argmax(-1))
        return (time.perf_counter() - start) / n

    arms = {
        "torch.compile": lambda n: step_round(compiled, lambda c, a: c._advance(a), n),
        "AOTI": lambda n: step_round(ahead, aoti_step, n),
        "AOTI loader": lambda n: step_round(ahead, loader_step, n),
        "AOTI kernel": kernel_round,
    }
    times: dict[str, list[float]] = {k: [] for k in arms}
    for arm in arms.values():
        arm(20)  # warm-up
    order = list(arms)
    for r in range(args.rounds):
        for name in order[r % len(order) :] + order[: r % len(order)]:  # each arm first in turn
            times[name].append(arms[name](args.steps))
    print(f"B = 1, {args.scenario}, {args.rounds} rounds x {args.steps} steps; us per step (env-steps/s):")
    for name, t in times.items():
        med = statistics.median(t)
        print(
            f"{name:>14}  median {med * 1e6:7.0f} ({1 / med:5.0f})  min {min(t) * 1e6:7.0f}  max {max(t) * 1e6:7.0f}"
        )


if __name__ == "__main__":
    main()
