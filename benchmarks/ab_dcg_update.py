"""A/B of one DCG update (``DCGLoss`` forward + backward + Adam step) between the payoff head of an
earlier revision and this one, in one process with interleaved rounds.

The same network, batch and optimiser serve both arms; only ``PayoffHead.forward`` is swapped
(the earlier one read from git), so a drift in the machine's load hits both alike. The batch is
random episodes of the given shapes; the cost of an update does not depend on the values.

Usage::

    python benchmarks/ab_dcg_update.py --baseline c6d5b1c                    # skirmish shapes
    python benchmarks/ab_dcg_update.py --baseline c6d5b1c --batch 16 --steps 101 --obs 24 --actions 5
"""

from __future__ import annotations

import argparse
import subprocess
import time
from pathlib import Path

import torch
from common import machine_description, print_ms_per_update
from tensordict import TensorDict

from c3f.modules import CoordinationGraph, DCGValueNetwork
from c3f.modules.heads import PayoffHead
from c3f.objectives import DCGLoss

ROOT = Path(__file__).resolve().parents[1]


def baseline_payoff_forward(revision: str):
    """``PayoffHead.forward`` of ``c3f/modules/heads.py`` at ``revision``."""
    show = subprocess.run(
        ["git", "show", f"{revision}:c3f/modules/heads.py"], capture_output=True, text=True, cwd=ROOT
    )
    if show.returncode:
        raise SystemExit(f"--baseline {revision!r}: {show.stderr.strip()}; expected a revision of this repo")
    namespace: dict = {}
    exec(compile(show.stdout, f"heads.py@{revision}", "exec"), namespace)
    return namespace["PayoffHead"].forward


def episodes(batch: int, steps: int, agents: int, obs: int, actions: int) -> TensorDict:
    """Random whole episodes as a collector writes them: each step's ``("next", observation)`` is
    the following step's observation and only step 0 starts an episode, so the loss takes its
    one-pass path over the ``T + 1`` observations (``EpisodeTDLoss._extended_sequence``), as it
    does on collected episodes. (Independent next observations would take the two-pass path.)"""
    observations = torch.randn(batch, steps + 1, agents, obs)

    def group(observation: torch.Tensor) -> TensorDict:
        return TensorDict(
            {
                "observation": observation,
                "action_mask": torch.ones(batch, steps, agents, actions, dtype=torch.bool),
            },
            [batch, steps, agents],
        )

    flags = {k: torch.zeros(batch, steps, 1, dtype=torch.bool) for k in ("done", "terminated")}
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    td = TensorDict(
        {
            "agents": group(observations[:, :-1].clone()),
            "is_init": is_init,
            "next": TensorDict(
                {
                    "agents": group(observations[:, 1:].clone()),
                    "reward": torch.randn(batch, steps, 1),
                    **flags,
                },
                [batch, steps],
            ),
        },
        [batch, steps],
    )
    td["agents", "action"] = torch.randint(actions, (batch, steps, agents))
    return td


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline", required=True, help="git revision whose PayoffHead is arm A")
    parser.add_argument("--batch", type=int, default=8, help="episodes per update (skirmish: 8)")
    parser.add_argument("--steps", type=int, default=121, help="steps per episode (skirmish: 121)")
    parser.add_argument("--agents", type=int, default=5)
    parser.add_argument("--obs", type=int, default=80, help="observation size (2s3z: 80)")
    parser.add_argument("--actions", type=int, default=11, help="actions (2s3z: 11)")
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--updates", type=int, default=5, help="updates per arm and round")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    for name in ("batch", "steps", "agents", "obs", "actions", "hidden", "rounds", "updates", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} {getattr(args, name)}; expected an int >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    arms = {args.baseline: baseline_payoff_forward(args.baseline), "this tree": PayoffHead.forward}
    net = DCGValueNetwork(
        args.obs, args.actions, CoordinationGraph.full(args.agents), hidden_size=args.hidden
    )
    loss = DCGLoss(net)
    optimizer = torch.optim.Adam(loss.parameters(), 5e-4)
    td = episodes(args.batch, args.steps, args.agents, args.obs, args.actions)
    # the loss's own (private) test of whether a batch is one stream per episode, so that the
    # benchmark times the path training takes
    network_input = td.select(*loss._network_in_keys, strict=False)
    next_input = td.get("next").select(*loss._network_in_keys, strict=False)
    if loss._extended_sequence(td, network_input, next_input) is None:
        raise SystemExit(
            "the benchmark's episodes take the loss's two-pass path; expected collected episodes"
        )

    def update() -> None:
        out = loss(td.clone())
        optimizer.zero_grad()
        out["loss"].backward()
        optimizer.step()

    times: dict[str, list[float]] = {name: [] for name in arms}
    for forward in arms.values():  # warm-up
        PayoffHead.forward = forward
        update()
    for _ in range(args.rounds):
        for name, forward in arms.items():
            PayoffHead.forward = forward
            start = time.perf_counter()
            for _ in range(args.updates):
                update()
            times[name].append((time.perf_counter() - start) / args.updates)
    print(machine_description())
    print(
        f"DCG update on [{args.batch}, {args.steps}], {args.agents} agents, {args.actions} actions, "
        f"width {args.hidden}; ms per update over {args.rounds} rounds of {args.updates}"
    )
    print_ms_per_update(times)


if __name__ == "__main__":
    main()
