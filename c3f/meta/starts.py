"""Where the coordination-graph arms of a protocol start fine-tuning, read from a finished run's
checkpoints (it trains nothing): the table of ``examples/c3f_skirmish_starts.py`` and
``examples/c3f_navigation_starts.py``.

C3F fine-tunes its meta policy (the mean of its meta-training runs, then the meta-update's steps),
DCG by sequential transfer the network trained on the meta-training tasks in turn. Whether C3F
can help depends on those starts: how far training moved each network from the random init it
started from, how far the meta-update moved the mean, and what each network does on every task
before any fine-tuning. :func:`start_table` gives a row per network:

* ``theta_0`` (the common init of C3F's runs), C3F's meta-training run on each task, their mean,
  the meta policy (once the fine-tuning has started), DCG-transfer's own init and its network
  after each meta-training task;
* the L2 distance from the network's own init (``theta_0`` for C3F's, DCG-transfer's init for
  DCG-transfer's) and, for the meta policy, from the mean;
* a cell per task from the caller's ``evaluate`` (the recipe's greedy evaluation).

Once C3F's meta-training runs have finished, more is there:

* a column per meta-training task with each network's TD loss on :data:`TD_EPISODES` episodes of
  C3F's run on that task (drawn from its replay with a fixed generator; its target the network
  itself, as in the meta-update of ``meta_targets="self"``);
* the same TD losses with each task's own C3F run, frozen, as the target network (what the
  meta-update of ``meta_targets="sub-task"`` lowers);
* a row per outer rate ``beta`` of ``outer_rates``: the meta policy the same runs give with it
  (every other group's rate in the learner's ratio to its ``beta``, the learner's ``alpha``),
  ``outer_steps`` steps of ``outer_targets`` targets (defaults: the learner's), for choosing the
  meta-update on the meta-training tasks rather than on the held-out one.

A network whose run has not finished is left out and named in the list of missing ones.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from tensordict import TensorDict

from c3f._checks import positive_int
from c3f.checkpoint import read_checkpoint
from c3f.meta.learner import META_TARGETS, META_TEST, MetaLearner, saved_evaluations
from c3f.meta.maml import MetaRates, distance_by_group, parameter_group_map

ALGORITHM = "dcg"  # C3F and DCG-transfer share a learner (and its run folder)
TD_EPISODES = 64  # replay episodes per meta-training task for the TD-loss columns

#: ``evaluate(params, task) -> cell``: what a network does on a task, as the table shows it.
Evaluate = Callable[[TensorDict, Any], str]


def finished_params(learner: MetaLearner, name: str) -> TensorDict | None:
    """The final parameters of the learner's training run ``name`` (``meta_train_0``,
    ``transfer_train_1``, ...), None while it has not finished."""
    path = learner.workdir / "checkpoints" / f"{name}.pt"
    state = read_checkpoint(path) if path.exists() else None
    if state is None or state["episode"] < learner.meta_train_episodes:
        return None
    return TensorDict(state["params"], [])


def fine_tune_start(learner: MetaLearner, name: str) -> TensorDict | None:
    """The parameters the fine-tuning ``name`` (``meta_test``, ``transfer_test``) started from,
    None before its first evaluation."""
    evals = saved_evaluations(learner.workdir, name)
    return None if not evals else TensorDict(evals["eval_params"][0], [])


def scaled_rates(rates: MetaRates, beta: float) -> MetaRates:
    """``rates`` with outer rate ``beta``, every group's own rate kept in its ratio to ``rates.beta``
    (0 where ``rates.beta`` is 0), the same ``alpha``.

    Examples:
        >>> scaled_rates(MetaRates(alpha=0.01, beta=0.002, groups={"payoff": 0.001}), 0.1).groups
        {'payoff': 0.05}
    """
    ratio = {g: (r / rates.beta if rates.beta else 0.0) for g, r in rates.groups.items()}
    return MetaRates(alpha=rates.alpha, beta=beta, groups={g: beta * k for g, k in ratio.items()})


def start_table(
    learner: MetaLearner,
    evaluate: Evaluate,
    outer_rates: Sequence[float] = (),
    outer_targets: str | None = None,
    outer_steps: int | None = None,
) -> tuple[list[dict[str, str]], list[str]]:
    """The rows of one learner (a sequence and seed of a recipe), and the networks missing from
    them. ``outer_targets`` / ``outer_steps`` of the ``outer_rates`` rows: None, the learner's."""
    if not (learner.workdir / "checkpoints").is_dir():
        return [], [f"every network (no run in {learner.workdir})"]
    n, missing = len(learner.train_tasks), []
    theta_0, transfer_0 = learner.initial_params(), learner.transfer_initial_params()
    with torch.random.fork_rng():  # a loss for the parameter groups and the TD losses; no RNG drawn
        loss = learner.algorithm.build(learner.train_tasks[0].make_env()).loss
    groups = parameter_group_map(loss, theta_0)

    def distance(a: TensorDict, b: TensorDict) -> float:
        return distance_by_group(a, b, groups)["all"]

    networks: list[tuple[str, TensorDict | None, TensorDict, str]] = [("theta_0", theta_0, theta_0, "")]
    c3f_runs = [finished_params(learner, f"meta_train_{i}") for i in range(n)]
    networks += [
        (f"C3F run on {t.name}", p, theta_0, "") for t, p in zip(learner.train_tasks, c3f_runs, strict=True)
    ]
    mean = None
    if None not in c3f_runs:
        keys = theta_0.keys(True, True)
        mean = TensorDict({k: torch.stack([p.get(k) for p in c3f_runs]).mean(0) for k in keys}, [])
    networks.append(("their mean", mean, theta_0, ""))
    meta = fine_tune_start(learner, META_TEST)
    from_mean = "" if meta is None or mean is None else f"{distance(meta, mean):.4g}"
    networks.append(("C3F meta policy", meta, theta_0, from_mean))
    td_batches = []
    if None not in c3f_runs:  # finished: meta_train() loads them (with their replays), trains nothing
        learner.progress = False
        results = learner.meta_train(joint=False)
        draw = torch.Generator().manual_seed(0)
        td_batches = [
            r.replay_buffer[torch.randperm(len(r.replay_buffer), generator=draw)[:TD_EPISODES]]
            for r in results
        ]
        targets = learner.meta_targets if outer_targets is None else outer_targets
        steps = learner.meta_updates if outer_steps is None else positive_int("outer_steps", outer_steps)
        suffix = "" if targets == learner.meta_targets else f", {targets} targets"
        suffix += "" if steps == learner.meta_updates else f", {steps} steps"
        run_steps, learner.meta_updates = learner.meta_updates, steps
        try:
            for beta in outer_rates:
                theta = learner.meta_update(results, rates=scaled_rates(learner.rates, beta), targets=targets)
                name = f"C3F meta policy, beta_u {beta:g}{suffix}"
                networks.append((name, theta, theta_0, f"{distance(theta, mean):.4g}"))
        finally:
            learner.meta_updates = run_steps
    elif outer_rates:
        missing.append("the meta policies of --outer-rates (C3F's meta-training runs)")
    networks.append(("DCG-transfer init", transfer_0, transfer_0, ""))
    networks += [
        (f"DCG-transfer after {t.name}", finished_params(learner, f"transfer_train_{i}"), transfer_0, "")
        for i, t in enumerate(learner.train_tasks)
    ]
    rows = []
    for name, params, own_init, from_own_mean in networks:
        if params is None:
            missing.append(name)
            continue
        row = {
            "network": name,
            "from its init": f"{distance(params, own_init):.3g}",
            "from the mean": from_own_mean,
        }
        with torch.no_grad():
            for task, batch in zip(learner.train_tasks, td_batches, strict=False):
                row[f"TD loss {task.name}"] = (
                    f"{float(loss.functional_loss(batch, params, None)['loss']):.4g}"
                )
            for task, batch, run in zip(learner.train_tasks, td_batches, c3f_runs, strict=False):
                row[f"TD loss {task.name}, its run's targets"] = (
                    f"{float(loss.functional_loss(batch, params, run)['loss']):.4g}"
                )
        for task in [*learner.train_tasks, learner.test_task]:
            row[task.name] = evaluate(params, task)
        rows.append(row)
    return rows, missing


def outer_rate_list(parser: argparse.ArgumentParser, text: str) -> list[float]:
    """``--outer-rates``: comma-separated finite floats >= 0 (empty: none)."""
    rates = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            value = float(part)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value >= 0):
            parser.error(f"--outer-rates {text}: {part!r} is not a float >= 0; expected e.g. 0.1,1")
        rates.append(value)
    return rates


def starts_main(
    recipe: ModuleType,
    make_evaluate: Callable[[Any, MetaLearner], Evaluate],
    caption: Callable[[Any], str],
    argv: Sequence[str] | None,
) -> str:
    """The command line of a recipe's starts script: its own flags (``--outer-rates``,
    ``--outer-targets``, ``--outer-steps``), then the recipe's (``recipe.parse_config``), so that it
    finds the recipe's run folder. Prints the tables of every sequence and seed and writes them to
    ``<outdir>/starts.md``; returns the text. ``make_evaluate(cfg, learner)`` gives a learner's
    cells, ``caption(cfg)`` the line above the tables."""
    own = argparse.ArgumentParser(
        add_help=False,
        usage="%(prog)s [--outer-rates RATES] [--outer-targets T] [--outer-steps N] [recipe flags]",
    )
    own.add_argument(
        "--outer-rates",
        default="",
        metavar="RATES",
        help="comma-separated outer rates beta_u: a row each with the meta policy that C3F's finished "
        "meta-training runs give under it (beta_p in the run's ratio to beta_u)",
    )
    own.add_argument(
        "--outer-targets",
        choices=META_TARGETS,
        default=None,
        help="what the meta-updates of the --outer-rates rows bootstrap from (default: the run's --meta-targets)",
    )
    own.add_argument(
        "--outer-steps",
        type=int,
        default=None,
        metavar="N",
        help="meta-update steps of the --outer-rates rows (default: the run's --meta-updates)",
    )
    known, rest = own.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        own.print_help()  # this script's flags, then the recipe's
    outer_rates = outer_rate_list(own, known.outer_rates)
    if known.outer_steps is not None and known.outer_steps < 1:
        own.error(f"--outer-steps {known.outer_steps}; expected an int >= 1")
    cfg = recipe.parse_config(rest)
    if getattr(cfg, "population", 1) != 1:  # a population's runs live under population<seeds>/
        own.error(
            f"--population {cfg.population}: this script reads one run per seed; expected --population 1"
        )
    torch.set_num_threads(cfg.threads)
    lines = [caption(cfg), ""]
    for sequence in recipe.sequence_list(cfg):
        for seed in recipe.seed_list(cfg):
            learner = recipe.make_learner(cfg, sequence, seed, ALGORITHM)
            rows, missing = start_table(
                learner, make_evaluate(cfg, learner), outer_rates, known.outer_targets, known.outer_steps
            )
            lines += [f"## {sequence}, seed {seed}", ""]
            if rows:
                header = list(rows[0])
                lines.append("| " + " | ".join(header) + " |")
                lines.append("|" + "---|" * len(header))
                lines += ["| " + " | ".join(r[h] for h in header) + " |" for r in rows]
            if missing:
                lines += ["", f"Not there yet (run not finished or not started): {', '.join(missing)}."]
            lines.append("")
    text = "\n".join(lines)
    outdir = Path(cfg.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "starts.md").write_text(text)
    print(text)
    return text
