"""Where the coordination-graph arms of Fig. 6 start fine-tuning, read from a run of
``examples/c3f_skirmish.py`` (it trains nothing).

C3F fine-tunes its meta policy (the mean of its meta-training runs, then the MAML steps), DCG
by sequential transfer fine-tunes the network trained on the meta-training settings in turn.
Whether C3F can help depends on those starts: how far training moved each network from the
random init it started from, how far the meta-update moved the mean, and what each network
does on every setting before any fine-tuning. For each sequence and seed of the flags given
(the same flags as the ``c3f_skirmish.py`` run, so that it finds that run's directory), this
prints and writes ``<outdir>/starts.md``, a row per network:

* ``theta_0`` (the common init of C3F's runs), C3F's meta-training run on each setting, their
  mean, the meta policy (when the fine-tuning has started), DCG-transfer's own init and its
  network after each meta-training setting;
* the L2 distance from the network's own init (``theta_0`` for C3F's, DCG-transfer's init for
  DCG-transfer's) and, for the meta policy, from the mean;
* the greedy win rate and allied health lost on the ``--eval-battles`` fixed battles of each
  meta-training setting and of the held-out one.

A network whose run has not finished is left out, with a line saying so. Once C3F's
meta-training runs have finished, more is there:

* a column per meta-training setting with each network's TD loss on 64 battles of C3F's run on
  that setting (drawn from its replay with a fixed generator; the loss each run trains on, its
  target the network itself, as in the meta-update of ``--meta-targets self``);
* the same TD losses with each setting's own C3F run, frozen, as the target network (what the
  meta-update of ``--meta-targets sub-task`` lowers);
* with ``--outer-rates 0.1,1`` (a flag of this script), a row per outer rate ``beta_u``: the
  meta policy the same runs give with that rate (``beta_p`` in the run's ratio to ``beta_u``,
  the run's ``alpha``), ``--outer-steps`` steps of ``--outer-targets`` targets (defaults: the
  run's ``--meta-updates`` and ``--meta-targets``), for choosing the meta-update on the
  meta-training settings rather than on the held-out one.

    python examples/c3f_skirmish_starts.py --seeds 0,1,2 --meta-train-episodes 400 \\
        --meta-test-episodes 1600 --eval-every 200 --eval-battles 32 --hidden-size 64 \\
        --batch-episodes 8 --updates-per-episode 4 --meta-batch-episodes 16 \\
        --eps-anneal-steps 20000 --no-anchor --outdir runs/fig6_4x8
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
import c3f_skirmish as recipe  # noqa: E402  (the sibling recipe whose runs this reads)

from c3f._checks import positive_int  # noqa: E402
from c3f.checkpoint import read_checkpoint  # noqa: E402
from c3f.console import quiet_third_party_logs  # noqa: E402
from c3f.meta import MetaRates, distance_by_group, parameter_group_map  # noqa: E402
from c3f.meta.learner import META_TARGETS, MetaLearner  # noqa: E402

ALGORITHM = "dcg"  # C3F and DCG-transfer share a learner (and its run folder)
TD_BATTLES = 64  # replay battles per meta-training setting for the TD-loss columns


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
    path = learner.workdir / "checkpoints" / f"{name}_evals.pt"
    evals = read_checkpoint(path) if path.exists() else None
    return None if not evals else TensorDict(evals["eval_params"][0], [])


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


def starts(
    cfg: recipe.Config,
    sequence: str,
    seed: int,
    outer_rates: list[float] = (),
    outer_targets: str | None = None,
    outer_steps: int | None = None,
) -> tuple[list[dict], list[str]]:
    """The rows of one sequence and seed, and the networks missing from them (``outer_targets``
    and ``outer_steps`` of the ``outer_rates`` rows: None, the run's)."""
    learner = recipe.make_learner(cfg, sequence, seed, ALGORITHM)
    if not (learner.workdir / "checkpoints").is_dir():
        return [], [f"every network (no run in {learner.workdir})"]
    algorithm = recipe.make_method_algorithm(cfg, ALGORITHM)
    n, missing = len(learner.train_tasks), []
    theta_0, transfer_0 = learner.initial_params(), learner.transfer_initial_params()
    with torch.random.fork_rng():  # a loss for the parameter groups and the TD losses; no RNG drawn
        loss = algorithm.build(learner.train_tasks[0].make_env()).loss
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
    meta = fine_tune_start(learner, "meta_test")
    networks.append(
        (
            "C3F meta policy",
            meta,
            theta_0,
            "" if meta is None or mean is None else f"{distance(meta, mean):.4g}",
        )
    )
    td_batches = []
    if None not in c3f_runs:  # finished: meta_train() loads them (with their replays), trains nothing
        learner.progress = False
        results = learner.meta_train(joint=False)
        draw = torch.Generator().manual_seed(0)
        td_batches = [
            r.replay_buffer[torch.randperm(len(r.replay_buffer), generator=draw)[:TD_BATTLES]]
            for r in results
        ]
        ratio = cfg.beta_payoff / cfg.beta_utility if cfg.beta_utility else 0.0
        targets = cfg.meta_targets if outer_targets is None else outer_targets
        steps = cfg.meta_updates if outer_steps is None else positive_int("outer_steps", outer_steps)
        learner.meta_updates = steps  # this script's own learner: its meta-updates ask, train nothing
        suffix = "" if targets == cfg.meta_targets else f", {targets} targets"
        suffix += "" if steps == cfg.meta_updates else f", {steps} steps"
        for beta in outer_rates:
            rates = MetaRates(alpha=cfg.alpha, beta=beta, groups={"payoff": beta * ratio})
            theta = learner.meta_update(results, rates=rates, targets=targets)
            networks.append(
                (f"C3F meta policy, beta_u {beta:g}{suffix}", theta, theta_0, f"{distance(theta, mean):.4g}")
            )
    elif outer_rates:
        missing.append("the meta policies of --outer-rates (C3F's meta-training runs)")
    networks.append(("DCG-transfer init", transfer_0, transfer_0, ""))
    networks += [
        (f"DCG-transfer after {t.name}", finished_params(learner, f"transfer_train_{i}"), transfer_0, "")
        for i, t in enumerate(learner.train_tasks)
    ]
    tasks = [*learner.train_tasks, learner.test_task]
    rows = []
    for name, params, own_init, from_mean in networks:
        if params is None:
            missing.append(name)
            continue
        row = {
            "network": name,
            "from its init": f"{distance(params, own_init):.3g}",
            "from the mean": from_mean,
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
        for task in tasks:
            m = recipe.evaluate_params(cfg, algorithm, params, task)
            row[task.name] = f"{m['win']:.2f} / {m['ally_hp_loss']:.2f}"
        rows.append(row)
    return rows, missing


def main(argv: list[str] | None = None) -> None:
    quiet_third_party_logs()
    own = argparse.ArgumentParser(
        add_help=False,
        usage="%(prog)s [--outer-rates RATES] [--outer-targets T] [--outer-steps N] [c3f_skirmish.py flags]",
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
    torch.set_num_threads(cfg.threads)
    lines = [
        "Greedy win rate / allied health lost on the fixed battles of each setting; distances are L2 "
        f"over all parameters ({cfg.eval_battles} battles per cell; run folder {recipe.run_dir(cfg)}).",
        "",
    ]
    for sequence in recipe.sequence_list(cfg):
        for seed in recipe.seed_list(cfg):
            rows, missing = starts(cfg, sequence, seed, outer_rates, known.outer_targets, known.outer_steps)
            lines.append(f"## {sequence}, seed {seed}")
            lines.append("")
            if rows:
                header = list(rows[0])
                lines.append("| " + " | ".join(header) + " |")
                lines.append("|" + "---|" * len(header))
                lines += ["| " + " | ".join(r[h] for h in header) + " |" for r in rows]
            if missing:
                lines.append("")
                lines.append(f"Not there yet (run not finished or not started): {', '.join(missing)}.")
            lines.append("")
    text = "\n".join(lines)
    outdir = Path(cfg.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "starts.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main(sys.argv[1:])
