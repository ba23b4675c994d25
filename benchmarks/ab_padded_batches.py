"""A/B of DCG updates on padded battles between an earlier revision's loss and this tree's, as the
trainer runs them, in one process with interleaved rounds.

Battles are stored padded to the episode limit (120 steps) but mostly end well before it. Arm A is
the earlier revision's ``DCGLoss.functional_loss`` (read from git) on the stored batch, as its
trainer fed it; arm B is this tree's: the batch cut after its longest battle
(``c3f.meta.training.trim_padding``) and the bootstrap's max-plus at the real steps alone. The
same network, optimiser and batches serve both arms, so a drift in the machine's load hits both.

The battles' lengths are drawn from those of a real replay: ``--lengths meta-train`` /
``meta-test`` are the 20 quantiles (2.5 % ... 97.5 %) of the lengths in the replays of the Fig. 6
run ``docs/skirmish/fig6_2s3z_4x8`` (seed 0, DCG: the first meta-training setting's 400 battles,
the 1600 fine-tuning battles), or ``--replay`` reads them from a checkpoint of a run.

Usage::

    python benchmarks/ab_padded_batches.py --baseline 32cc7bc
    python benchmarks/ab_padded_batches.py --baseline 32cc7bc --lengths meta-test --compile-max-plus
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types
from pathlib import Path

import torch
from common import machine_description, print_ms_per_update
from torchrl.objectives import SoftUpdate

from c3f.checkpoint import read_checkpoint
from c3f.meta.training import trim_padding
from c3f.modules import CoordinationGraph, DCGValueNetwork
from c3f.objectives import DCGLoss
from c3f.testing import padded_episodes

ROOT = Path(__file__).resolve().parents[1]

#: Quantiles of the battle lengths of docs/skirmish/fig6_2s3z_4x8, seed 0 (see the docstring).
LENGTHS = {
    "meta-train": [40, 41, 43, 43, 44, 45, 46, 47, 47, 49, 50, 52, 53, 57, 60, 64, 68, 80, 120, 120],
    "meta-test": [46, 50, 53, 55, 58, 60, 63, 65, 67, 69, 71, 74, 77, 80, 85, 91, 120, 120, 120, 120],
}


def baseline_functional_loss(revision: str):
    """``DCGLoss.functional_loss`` of ``c3f/objectives/dcg.py`` at ``revision``."""
    show = subprocess.run(
        ["git", "show", f"{revision}:c3f/objectives/dcg.py"], capture_output=True, text=True, cwd=ROOT
    )
    if show.returncode:
        raise SystemExit(f"--baseline {revision!r}: {show.stderr.strip()}; expected a revision of this repo")
    module = types.ModuleType(f"dcg_at_{revision}")
    sys.modules[module.__name__] = module  # its dataclasses look their module up
    exec(compile(show.stdout, f"dcg.py@{revision}", "exec"), module.__dict__)
    return module.DCGLoss.functional_loss


def replay_lengths(path: str) -> list[int]:
    """The stored episodes' lengths in a run's checkpoint."""
    storage = read_checkpoint(path)["replay_buffer"]["_storage"]["_storage"]
    lengths = storage["collector.mask"].sum(-1)
    return [int(x) for x in lengths[lengths > 0]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", required=True, help="git revision whose DCGLoss is arm A")
    parser.add_argument("--lengths", choices=sorted(LENGTHS), default="meta-train")
    parser.add_argument("--replay", help="a run's checkpoint to draw the lengths from instead")
    parser.add_argument("--stored", type=int, default=120, help="steps stored per battle (the limit)")
    parser.add_argument("--batch", type=int, default=8, help="battles per update (skirmish: 8)")
    parser.add_argument("--agents", type=int, default=5)
    parser.add_argument("--obs", type=int, default=80, help="observation size (2s3z: 80)")
    parser.add_argument("--actions", type=int, default=11, help="actions (2s3z: 11)")
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--updates", type=int, default=8, help="updates per arm and round")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--compile-max-plus", action="store_true", help="both arms: DCGLoss(compile=True)")
    args = parser.parse_args()
    for name in ("stored", "batch", "agents", "obs", "actions", "hidden", "rounds", "updates", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} {getattr(args, name)}; expected an int >= 1")
    lengths = replay_lengths(args.replay) if args.replay else LENGTHS[args.lengths]
    if max(lengths) > args.stored:
        parser.error(f"--stored {args.stored}; expected at least the longest battle, {max(lengths)}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = DCGValueNetwork(
        args.obs, args.actions, CoordinationGraph.full(args.agents), hidden_size=args.hidden
    )
    loss = DCGLoss(net, compile=args.compile_max_plus)
    optimizer = torch.optim.Adam(loss.parameters(), 5e-4)
    target_updater = SoftUpdate(loss, tau=0.01)  # the skirmish trainer's Polyak targets
    arms = {
        args.baseline: (baseline_functional_loss(args.baseline), lambda td: td),
        "this tree": (DCGLoss.functional_loss, trim_padding),
    }
    g = torch.Generator().manual_seed(1)
    batches = [
        padded_episodes(
            [lengths[i] for i in torch.randint(len(lengths), (args.batch,), generator=g)],
            args.stored,
            n_agents=args.agents,
            n_actions=args.actions,
            observation_size=args.obs,
            seed=k,
        )
        for k in range(args.updates)
    ]

    def update(td) -> None:
        out = loss(td)
        optimizer.zero_grad()
        out["loss"].backward()
        optimizer.step()
        target_updater.step()

    times: dict[str, list[float]] = {name: [] for name in arms}
    for functional_loss, prepare in arms.values():  # warm-up (and compilation)
        DCGLoss.functional_loss = functional_loss
        for td in batches:
            update(prepare(td))
    for _ in range(args.rounds):
        for name, (functional_loss, prepare) in arms.items():
            DCGLoss.functional_loss = functional_loss
            start = time.perf_counter()
            for td in batches:
                update(prepare(td))
            times[name].append((time.perf_counter() - start) / args.updates)
    real = sum(int(td["collector", "mask"].sum()) for td in batches) / (
        args.updates * args.batch * args.stored
    )
    kept = sum(trim_padding(td).shape[-1] for td in batches) / (args.updates * args.stored)
    print(machine_description())
    print(
        f"DCG update on [{args.batch}, {args.stored}] padded battles ({args.replay or args.lengths} lengths: "
        f"{real:.0%} of the stored steps real, {kept:.0%} kept by the cut), {args.agents} agents, "
        f"{args.actions} actions, width {args.hidden}, max-plus {'compiled' if args.compile_max_plus else 'eager'}; "
        f"ms per update over {args.rounds} rounds of {args.updates}"
    )
    print_ms_per_update(times)


if __name__ == "__main__":
    main()
