"""Table I (lower part) and Fig. 4 of the paper: C3F against the baselines on the navigation task sequences.

For every sequence (``--sequences``), every seed and every method (``--methods``), one arm of the
comparison on ``c3f.envs.task_sequence("navigation", k)`` (three meta-training sub-tasks, one
meta-testing sub-task). A method is an algorithm of ``c3f.algorithms`` trained by a protocol of
``c3f.protocols`` (:data:`METHODS`):

* ``C3F`` (DCG, meta-learning: one run per meta-training sub-task, the MAML meta-update, fine-tuning of
  the meta policy on the meta-testing sub-task) and its ablations ``C3F-FOMAML``, ``C3F-Reptile``
  (its outer rates are interpolation factors from the runs' common init towards their mean: at the
  MAML rates of ``--beta-utility`` / ``--beta-payoff`` it stays near the untrained network; run it
  with rates near 1),
  ``C3F-mean`` (the mean of the sub-task policies, no meta-update), ``DCG-multitask`` (one network on
  all sub-tasks, no meta-update) and ``DCG-scratch`` (the meta-testing sub-task alone, from a random
  init); ``C3F-QMIX`` is C3F's protocol over QMIX's parameter groups;
* the paper's baselines by sequential transfer (each meta-training sub-task in turn, each run
  initialising the next, then the same fine-tuning): ``DCG-transfer``, ``QMIX-transfer``,
  ``QTRAN-transfer``, ``UPDeT-transfer`` (its transformer's token width is ``--updet-width``),
  ``DICG-transfer`` (the Fig. 6 baseline, value-based), and ``VDN-transfer``, ``IQL-transfer``.

The methods of one algorithm share its runs (one ``MetaLearner`` per sequence, algorithm and seed):
C3F and its FOMAML / Reptile / mean ablations meta-update the same meta-training runs. Every method
fine-tunes with the same settings and seed: epsilon restarts at ``--fine-tune-eps-start`` (0.3), not
at 1, so the meta-test returns measure the start each protocol gives rather than a fresh round of
exploration.

Outputs, under ``--outdir``:

* ``table.md`` / ``table.csv``: one row per sequence and method: ACT(s) = mean wall time per
  training episode before the meta-test (the ``time_s`` of every episode's collection + learning;
  ``n/a`` from scratch), the meta-test training return (epsilon-greedy) at three meta-test episodes
  -- the 50th / 100th / 150th of the paper's 150, or for shorter budgets the episodes closest to 1/3,
  2/3 and 3/3 of ``--meta-test-episodes`` (the columns carry the actual numbers) --, the greedy return
  after those episodes (the periodic evaluation closest to them) and its normalised score (0 = the
  robots stand still, 1 = the scripted heuristic, on the same worlds), with the interquartile mean
  (IQM) over seeds of the normalised scores. Brackets are 95 % percentile-bootstrap confidence
  intervals over seeds (numpy ``Generator`` with a fixed seed); with one seed the interval collapses
  to the point.
* ``learning_curve_seq<k>.png``: the meta-test training return per episode and the greedy normalised
  score per evaluation, mean over seeds with the bootstrap band, one line per method.
* ``trajectories_seq<k>.png``: Fig. 4, one panel per method: a greedy rollout on the meta-testing
  sub-task of the first seed's policy after the first reported meta-test episode (the 50th with
  ``--paper``), on the same world.
* ``runs/<config hash>/seq<k>/<algorithm>/seed<s>/``: the MetaLearner's CSV logs (and wandb files with
  ``--wandb``) and checkpoints (``population<s>-<t>-.../`` for a population of seeds: the
  population's checkpoints, each member's CSV logs in ``seed<s>/``). A rerun with the same settings resumes (finished runs are loaded, not
  retrained; a killed run continues from its last checkpoint); changed settings get a fresh folder,
  while adding methods, sequences or seeds reuses what is there.

The default is a QUICK configuration (sequence 1, C3F and DCG-transfer, 3 seeds, 30 meta-train
episodes per sub-task, 30 meta-test episodes, hidden 16, episodes cut to 20 steps, a short epsilon
schedule): about a minute on 2 CPU cores, a smoke test of the whole protocol, not a result.
``--paper`` switches to the paper scale: 200 meta-training episodes per sub-task, 150 meta-test
episodes, GRU hidden size 64, the tasks' own 100-step episodes, 30 seeds (0..29) -- CPU hours per
method and sequence; ``--jobs 2`` runs two grid jobs -- one per (sequence, algorithm, seed), or per
(sequence, algorithm, population of seeds) with ``--population S`` -- at a time,
``--backend ray`` runs them as Ray tasks (on a local Ray of ``--jobs`` CPUs, or on the cluster at
``--address``; a task whose worker dies is retried and resumes from its checkpoints). Flags given besides
``--paper`` override its values; ``--methods all`` runs every method of :data:`METHODS`,
``--methods table1`` the paper's Table I arms that exist here.

Configuration: the ``Config`` dataclass below; every field is a ``--flag`` (``--paper`` picks the
``PAPER`` values first).

Run:
    python examples/c3f_navigation.py [--sequences 1,2,3,4] [--methods C3F,DCG-transfer] [--seeds 0,1]
        [--paper] [--meta-train-episodes 30] [--meta-test-episodes 30] [--hidden-size 16]
        [--max-steps 20] [--outdir runs/c3f_navigation] [--threads 1] [--jobs 1] [--workers 1] [--wandb]
        [--backend local|ray] [--address host:port]
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from c3f.algorithms import Algorithm, make_algorithm  # noqa: E402
from c3f.console import quiet_third_party_logs  # noqa: E402
from c3f.envs import task_sequence  # noqa: E402
from c3f.envs.navigation.plotting import plot_rollout  # noqa: E402
from c3f.envs.navigation.policies import reference_returns  # noqa: E402
from c3f.evaluation import bootstrap_ci, iqm, normalised_score  # noqa: E402
from c3f.grid import exit_cleanly_on_stop, run_grid  # noqa: E402
from c3f.meta import MetaLearner, MetaRates, PopulationMetaLearner, TrainerConfig  # noqa: E402
from c3f.meta.learner import META_TARGETS  # noqa: E402
from c3f.meta.presets import navigation_q_learning_settings, navigation_trainer_config  # noqa: E402
from c3f.protocols import Method, ProtocolResult  # noqa: E402
from c3f.recipes import (  # noqa: E402
    parse_recipe_config,
    require,
    require_grid_flags,
    require_multiples,
    settings_digest,
)

#: Every method by its label (the table's rows, the figures' legends).
METHODS: dict[str, Method] = {
    "C3F": Method("dcg", "c3f", "maml"),
    "C3F-FOMAML": Method("dcg", "c3f", "fomaml"),
    "C3F-Reptile": Method("dcg", "c3f", "reptile"),
    "C3F-mean": Method("dcg", "c3f", "mean"),
    "DCG-multitask": Method("dcg", "multitask"),
    "DCG-scratch": Method("dcg", "scratch"),
    "DCG-transfer": Method("dcg", "transfer"),
    "QMIX-transfer": Method("qmix", "transfer"),
    "QTRAN-transfer": Method("qtran", "transfer"),
    "UPDeT-transfer": Method("updet", "transfer"),
    "DICG-transfer": Method("dicg", "transfer"),
    "VDN-transfer": Method("vdn", "transfer"),
    "IQL-transfer": Method("iql", "transfer"),
    "C3F-QMIX": Method("qmix", "c3f", "maml"),
}
#: ``--methods table1``: the paper's Table I arms.
TABLE1 = ("C3F", "QMIX-transfer", "QTRAN-transfer", "DCG-transfer", "UPDeT-transfer")


@dataclass
class Config:
    """Every setting of the recipe; each field is also a ``--flag`` (booleans are switches)."""

    sequences: str = "1"  # comma-separated navigation task sequences, each 1..4
    methods: str = "C3F,DCG-transfer"  # comma-separated labels of METHODS, or "all" / "table1"
    seeds: str = "0,1,2"  # comma-separated run seeds
    meta_train_episodes: int = 30  # episodes per meta-training sub-task (paper: 200)
    meta_test_episodes: int = 30  # fine-tuning episodes on the meta-testing sub-task (paper: 150)
    eval_every: int = 10  # meta-test episodes between greedy evaluations (logged to CSV)
    eval_episodes: int = 1  # greedy episodes per evaluation
    max_steps: int = 20  # episode length override for every task (0: the tasks' own, 100)
    hidden_size: int = 16  # GRU size of every algorithm's agents (paper: 64)
    # UPDeT's token width (pymarl's UPDeT: 32): its cost grows with the square of it, times the
    # number of tokens (17 per robot on task I), so it keeps the reference's width at paper scale.
    updet_width: int = 16
    # The other settings are the ones the learning study chose (c3f.meta.presets, which says why),
    # the same for every algorithm; these flags are the budget-dependent ones.
    batch_episodes: int = 16  # episodes per gradient step
    meta_batch_episodes: int = (
        8  # episodes of each MAML support and query batch (both fit a sub-task's buffer)
    )
    episodes_per_poll: int = 10  # episodes collected at once (one batched env); divides every episode count
    updates_per_episode: int = 4  # gradient steps per collected episode
    eps_anneal_steps: int = 300  # env steps of the linear epsilon schedule, 1 -> 0.05 (every training run)
    fine_tune_eps_start: float = 0.3  # meta-test fine-tuning (every method) starts from this epsilon
    fine_tune_eps_anneal_steps: int = 150  # ... and anneals it to 0.05 over this many env steps
    # Meta-update rates; MAML gradients are norm-clipped at 10 (MetaLearner's max_grad_norm), so
    # a step of eq. (4) moves theta by at most alpha * 10, one of eq. (5) by beta * 10 per task.
    # Chosen on seed 0 of sequence 1 at paper scale among beta_u in {0.05, 0.01, 0.002}: the greedy
    # return of theta_m on the meta-testing task was 2724 / 3759 / 4044 (the sub-tasks' mean: 3998):
    # the sub-task runs moved theta by a norm of ~3.7 from their common init, and a larger step of
    # eq. (5) leaves that region.
    alpha: float = 0.01  # MAML inner rate, eq. (4)
    beta_utility: float = 0.002  # outer rate of every module group (DCG: the utility module and encoder)
    beta_payoff: float = 0.0016  # outer rate of DCG's payoff module ("a little smaller")
    meta_updates: int = 1  # steps of eq. (5), each on fresh support and query batches
    # what the meta-update's TD losses bootstrap from: "self" (the parameters they are evaluated
    # at) or "sub-task" (each meta-training run's own trained network, frozen; see MetaLearner)
    meta_targets: str = "self"
    # DCG's TD target: its max-plus through torch.compile, 12-15 % less time per update on a 2-core
    # CPU after ~12 s of compilation per batch shape (docs/throughput.md); not bit-for-bit eager
    compile_max_plus: bool = False
    bootstrap_resamples: int = 10_000
    checkpoint_every: int = 10  # episodes between the checkpoints of every training run
    outdir: str = "runs/c3f_navigation"
    threads: int = 1  # torch intra-op threads per process; tiny networks run fastest on one
    jobs: int = 1  # grid jobs (sequence, algorithm, seeds) run in this many processes at once
    # Seeds per grid job: more than 1 trains that many seeds as one population (one batched run
    # per phase, c3f.meta.PopulationMetaLearner); 1: one MetaLearner per seed. A seed's results
    # depend on which of the two trains it (their random streams differ), not on its population.
    population: int = 1
    backend: str = "local"  # "local": processes on this machine; "ray": Ray tasks (pip install 'c3f[ray]')
    address: str = (
        ""  # --backend ray: the cluster to join ("host:port", "auto"); empty: a local Ray of --jobs CPUs
    )
    workers: int = 1  # MetaLearner worker processes for the independent meta-training sub-tasks
    wandb: bool = False  # also log every phase to torchrl's WandbLogger, offline (files in each run dir)
    paper: bool = False  # the paper-scale configuration (PAPER below)


#: ``--paper``: the paper's budgets and network (Section IV); not run by the tests.
PAPER = dict(
    seeds=",".join(str(s) for s in range(30)),
    meta_train_episodes=200,
    meta_test_episodes=150,
    eval_every=10,
    eval_episodes=5,
    max_steps=100,
    hidden_size=64,
    updet_width=32,
    meta_batch_episodes=16,
    # The reference's 50k-step schedule would end after 500 episodes, past the 200 of a sub-task:
    # here epsilon reaches 0.05 after 50 episodes of each meta-training run and after 50 of the
    # meta-test fine-tuning.
    eps_anneal_steps=5_000,
    fine_tune_eps_anneal_steps=5_000,
    checkpoint_every=50,
)


def parse_config(argv: list[str] | None = None) -> Config:
    parser, cfg = parse_recipe_config(Config, PAPER, argv, description=__doc__.split("\n")[0])
    try:
        sequences = sequence_list(cfg)
    except ValueError:
        sequences = []
    if not sequences or not set(sequences) <= {1, 2, 3, 4}:
        parser.error(f"--sequences {cfg.sequences!r}; expected comma-separated sequences in 1..4, e.g. 1,2")
    unknown = [m for m in method_list(cfg) if m not in METHODS]
    if unknown or not method_list(cfg):
        parser.error(
            f"--methods {cfg.methods!r}; expected 'all', 'table1' or comma-separated labels of {list(METHODS)}"
        )
    require(
        parser,
        cfg,
        "positive_int",
        "population",
        "workers",
        "threads",
        "checkpoint_every",
        "bootstrap_resamples",
        "episodes_per_poll",
        "meta_train_episodes",
        "meta_test_episodes",
        "eval_every",
        "eval_episodes",
        "hidden_size",
        "updet_width",
        "batch_episodes",
        "meta_batch_episodes",
        "updates_per_episode",
        "eps_anneal_steps",
        "fine_tune_eps_anneal_steps",
    )
    if cfg.max_steps < 0:
        parser.error(f"--max-steps {cfg.max_steps}; expected an int >= 0 (0: the tasks' own episode length)")
    require(parser, cfg, "nonnegative_real", "alpha", "beta_utility", "beta_payoff")
    require(parser, cfg, "positive_int", "meta_updates")
    if cfg.meta_targets not in META_TARGETS:
        parser.error(f"--meta-targets {cfg.meta_targets!r}; expected one of {list(META_TARGETS)}")
    try:
        seeds = seed_list(cfg)
    except ValueError:
        parser.error(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0, e.g. 0,1,2")
    if not seeds or min(seeds) < 0:
        parser.error(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0, e.g. 0,1,2")
    require_multiples(
        parser, cfg, "episodes_per_poll", "meta_train_episodes", "meta_test_episodes", "eval_every"
    )
    if cfg.population > 1 and (cfg.workers > 1 or cfg.wandb):
        flag = "--workers" if cfg.workers > 1 else "--wandb"
        parser.error(
            f"{flag} is for one MetaLearner per seed; expected --population 1 with it (a population "
            "trains its members together in one process and logs CSV per member)"
        )
    require_grid_flags(parser, cfg)
    require(parser, cfg, "unit_interval", "fine_tune_eps_start")
    # MAML and FOMAML draw support + query batches of distinct episodes from each run's replay
    gradient_modes = [m for m in method_list(cfg) if m in METHODS and METHODS[m].mode in ("maml", "fomaml")]
    if gradient_modes and 2 * cfg.meta_batch_episodes > cfg.meta_train_episodes:
        parser.error(
            f"--meta-batch-episodes {cfg.meta_batch_episodes}; expected at most half of "
            f"--meta-train-episodes {cfg.meta_train_episodes} for {', '.join(gradient_modes)} "
            "(support + query batches of distinct episodes)"
        )
    return cfg


def seed_list(cfg: Config) -> list[int]:
    return [int(s) for s in cfg.seeds.split(",") if s.strip()]


def sequence_list(cfg: Config) -> list[int]:
    return list(dict.fromkeys(int(s) for s in cfg.sequences.split(",") if s.strip()))


def method_list(cfg: Config) -> list[str]:
    if cfg.methods == "all":
        return list(METHODS)
    if cfg.methods == "table1":
        return list(TABLE1)
    return list(dict.fromkeys(m.strip() for m in cfg.methods.split(",") if m.strip()))


# -- the task sequences and the learners ----------------------------------------------------------
def make_sequence(cfg: Config, sequence: int):
    """The task sequence, every task's frozen config with ``max_steps`` replaced if asked."""
    seq = task_sequence("navigation", sequence)
    return seq if cfg.max_steps <= 0 else seq.replace_config(max_steps=cfg.max_steps)


def make_method_algorithm(cfg: Config, name: str, fine_tune: bool = False) -> Algorithm:
    """The algorithm ``name`` for the training runs, or (``fine_tune``) for the meta-test fine-tuning."""
    width = cfg.updet_width if name == "updet" else cfg.hidden_size
    algorithm = make_algorithm(
        name,
        **{
            **navigation_q_learning_settings(),
            "hidden_size": width,
            "eps_anneal_steps": cfg.eps_anneal_steps,
            **({"compile_max_plus": True} if name == "dcg" and cfg.compile_max_plus else {}),
        },
    )
    if fine_tune:
        algorithm = algorithm.replace(
            eps_start=cfg.fine_tune_eps_start, eps_anneal_steps=cfg.fine_tune_eps_anneal_steps
        )
    return algorithm


def make_trainer_config(cfg: Config, sequence: int) -> TrainerConfig:
    """The training runs' settings (every phase, every method)."""
    task = make_sequence(cfg, sequence).test_task  # all tasks of a sequence share R_0 and N_max
    return navigation_trainer_config(
        task.config,
        batch_episodes=cfg.batch_episodes,
        episodes_per_poll=cfg.episodes_per_poll,
        updates_per_episode=cfg.updates_per_episode,
    )


def run_dir(cfg: Config) -> Path:
    """``outdir/runs/<hash of the training settings>``: reruns resume, changed settings start afresh
    (the methods, sequences and seeds run are not training settings: adding some reuses the rest)."""
    keep = {
        k: v
        for k, v in dataclasses.asdict(cfg).items()
        if k
        not in (
            "sequences",
            "methods",
            "seeds",
            "outdir",
            "threads",
            "jobs",
            "backend",
            "address",
            "workers",
            "wandb",
            "checkpoint_every",
            "population",  # in the run folders' names instead (seed<s> / population<s>-<t>-...)
        )
    }
    return Path(cfg.outdir) / "runs" / settings_digest(keep)


def _learner_settings(cfg: Config, sequence: int, algorithm: str) -> dict:
    """What every meta-learner of a sequence and algorithm shares, one seed or a population."""
    return dict(
        trainer=make_trainer_config(cfg, sequence),
        # beta_payoff names DCG's payoff group; the other algorithms have none and take beta throughout
        rates=MetaRates(alpha=cfg.alpha, beta=cfg.beta_utility, groups={"payoff": cfg.beta_payoff}),
        meta_train_episodes=cfg.meta_train_episodes,
        meta_test_episodes=cfg.meta_test_episodes,
        meta_updates=cfg.meta_updates,
        meta_targets=cfg.meta_targets,
        support_batch_episodes=cfg.meta_batch_episodes,
        query_batch_episodes=cfg.meta_batch_episodes,
        eval_every=cfg.eval_every,
        eval_episodes=cfg.eval_episodes,
        fine_tune_algorithm=make_method_algorithm(cfg, algorithm, fine_tune=True),
        checkpoint_every=cfg.checkpoint_every,
    )


def make_learner(cfg: Config, sequence: int, seed: int, algorithm: str) -> MetaLearner:
    """The meta-learner of one sequence, algorithm and seed, shared by every method of the algorithm."""
    return MetaLearner(
        make_sequence(cfg, sequence),
        make_method_algorithm(cfg, algorithm),
        seed=seed,
        workdir=run_dir(cfg) / f"seq{sequence}" / algorithm / f"seed{seed}",
        workers=cfg.workers,
        wandb=cfg.wandb,
        **_learner_settings(cfg, sequence, algorithm),
    )


def make_population(
    cfg: Config, sequence: int, seeds: tuple[int, ...], algorithm: str
) -> PopulationMetaLearner:
    """The meta-learner of one sequence and algorithm for a population of seeds."""
    return PopulationMetaLearner(
        make_sequence(cfg, sequence),
        make_method_algorithm(cfg, algorithm),
        seeds=list(seeds),
        workdir=run_dir(cfg) / f"seq{sequence}" / algorithm / f"population{'-'.join(map(str, seeds))}",
        **_learner_settings(cfg, sequence, algorithm),
    )


def _summary(result: ProtocolResult, init_return: float) -> dict:
    times = [m["time_s"] for r in result.train_results for m in r.episode_metrics]
    test = result.test
    return {
        "act": float(np.mean(times)) if times else math.nan,  # nan: no training before the meta-test
        "returns": list(test.episode_returns),
        "eval_at": list(test.eval_at),
        "eval_returns": list(test.eval_returns),
        "eval_params": list(test.eval_params),
        # the untrained network (the meta-training runs' common init) on the same worlds
        "init_return": init_return,
    }


def grid(cfg: Config) -> list[tuple[int, str, tuple[int, ...]]]:
    """The recipe's jobs: one per (sequence, algorithm, population of ``--population`` seeds). The
    methods of one algorithm share its runs (one meta-learner), so they are one job."""
    algorithms = dict.fromkeys(METHODS[m].algorithm for m in method_list(cfg))
    seeds = seed_list(cfg)
    populations = [tuple(seeds[i : i + cfg.population]) for i in range(0, len(seeds), cfg.population)]
    return [(k, a, p) for k in sequence_list(cfg) for p in populations for a in algorithms]


def run_job(cfg: Config, sequence: int, algorithm: str, seeds: tuple[int, ...]) -> list[dict]:
    """Every method of ``cfg`` that trains ``algorithm``, for one sequence and population of seeds
    (a population of one: a MetaLearner): per seed, ``{"sequence", "seed", "algorithm",
    "references": {"stop", "scripted"}, "methods": {label: {"act", "returns", "eval_at",
    "eval_returns", "eval_params", "init_return"}}}``. The references are the mean returns of the
    stop and scripted policies on the greedy evaluation's worlds (they depend on the seed only).
    Resumes from the job's checkpoints under :func:`run_dir`."""
    torch.set_num_threads(cfg.threads)
    labels = [label for label in method_list(cfg) if METHODS[label].algorithm == algorithm]
    if len(seeds) == 1:
        learner = make_learner(cfg, sequence, seeds[0], algorithm)
        members = [learner]
        runs = {label: [METHODS[label].make_protocol().run(learner)] for label in labels}
    else:
        population = make_population(cfg, sequence, seeds, algorithm)
        members = population.members
        runs = {label: METHODS[label].make_protocol().run_population(population) for label in labels}
    out = []
    for s, member in enumerate(members):
        init_return = float(np.mean(member.evaluate(member.initial_params())))
        refs = [reference_returns(member.test_task, episodes=1, seed=e) for e in member.eval_seeds]
        out.append(
            {
                "sequence": sequence,
                "seed": member.seed,
                "algorithm": algorithm,
                "methods": {label: _summary(runs[label][s], init_return) for label in labels},
                "references": {
                    name: float(np.mean([r[name] for r in refs])) for name in ("stop", "scripted")
                },
            }
        )
    return out


def merge_jobs(jobs: list[list[dict]]) -> list[dict]:
    """One result per (sequence, seed), its methods from every algorithm's job, in the grid's order."""
    merged: dict[tuple[int, int], dict] = {}
    for job in (member for population in jobs for member in population):
        out = merged.setdefault(
            (job["sequence"], job["seed"]),
            {
                "sequence": job["sequence"],
                "seed": job["seed"],
                "methods": {},
                "references": job["references"],
            },
        )
        out["methods"].update(job["methods"])
    return list(merged.values())


def normalised(result: dict, method: str) -> np.ndarray:
    """The greedy evaluations of ``method`` in one (sequence, seed) result, normalised (0 stop, 1 scripted)."""
    refs = result["references"]
    return normalised_score(
        np.array(result["methods"][method]["eval_returns"]), refs["stop"], refs["scripted"]
    )


# -- statistics, table and figures ----------------------------------------------------------------
def checkpoints(n_episodes: int) -> list[int]:
    """The reported meta-test episodes: 50/100/150 for the paper's 150, else ~1/3, 2/3, 3/3."""
    return sorted({max(1, round(n_episodes * k / 3)) for k in (1, 2, 3)})


def nearest_eval(eval_at: list[int], episode: int) -> int:
    """The index of the greedy evaluation closest to ``episode`` (the latest of equally close ones)."""
    return min(range(len(eval_at)), key=lambda i: (abs(eval_at[i] - episode), -eval_at[i]))


def _cell(cfg: Config, values: np.ndarray) -> str:
    if not np.isfinite(values).all():
        return "n/a"
    mean, lo, hi = bootstrap_ci(values, n_resamples=cfg.bootstrap_resamples)
    return f"{mean:.3f} [{lo:.3f}, {hi:.3f}]"


def make_table(cfg: Config, results: list[dict]) -> tuple[list[str], list[list[str]]]:
    """One row per sequence and method (``results``: :func:`merge_jobs`'s, every sequence and seed)."""
    points = checkpoints(cfg.meta_test_episodes)
    eval_at = results[0]["methods"][method_list(cfg)[0]]["eval_at"]
    greedy_points = sorted({eval_at[nearest_eval(eval_at, p)] for p in points})
    # the normalised score also before fine-tuning (ep 0) and of the untrained network (init)
    score_points = sorted({0, *greedy_points})
    header = [
        "sequence",
        "method",
        "ACT(s)",
        *[f"return @ ep {p}" for p in points],
        *[f"greedy @ ep {p}" for p in greedy_points],
        "normalised @ init",
        *[f"normalised @ ep {p}" for p in score_points],
        *[f"IQM normalised @ ep {p}" for p in greedy_points],
    ]
    rows = []
    for sequence in sequence_list(cfg):
        runs = [r for r in results if r["sequence"] == sequence]
        for method in method_list(cfg):
            arm = [r["methods"][method] for r in runs]
            returns = np.array([a["returns"] for a in arm])  # [S, episodes]
            greedy = np.array([a["eval_returns"] for a in arm])  # [S, evaluations]
            scores = np.stack([normalised(r, method) for r in runs])  # [S, evaluations]
            init = np.array(
                [
                    normalised_score(a["init_return"], r["references"]["stop"], r["references"]["scripted"])
                    for a, r in zip(arm, runs, strict=True)
                ]
            )
            columns = [np.array([a["act"] for a in arm]), *[returns[:, p - 1] for p in points]]
            columns += [greedy[:, eval_at.index(p)] for p in greedy_points]
            columns += [init, *[scores[:, eval_at.index(p)] for p in score_points]]
            cells = [str(sequence), method, *[_cell(cfg, values) for values in columns]]
            cells += [f"{iqm(scores[:, eval_at.index(p)]):.3f}" for p in greedy_points]
            rows.append(cells)
    return header, rows


def write_table(cfg: Config, header: list[str], rows: list[list[str]], outdir: Path) -> str:
    with open(outdir / "table.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    n = len(seed_list(cfg))
    note = (
        f"Navigation sequence(s) {cfg.sequences}, {n} seed(s), "
        f"{cfg.meta_train_episodes} meta-train episodes per sub-task, {cfg.meta_test_episodes} meta-test "
        f"episodes, max_steps {cfg.max_steps or 'task default'}, hidden {cfg.hidden_size}. "
        "Mean [95% percentile-bootstrap CI over seeds]; ACT(s) = mean wall time per training episode before "
        "the meta-test (collection + learning; n/a from scratch); 'return' = the meta-test training return of "
        f"that episode (epsilon-greedy, epsilon from {cfg.fine_tune_eps_start} to 0.05 over "
        f"{cfg.fine_tune_eps_anneal_steps} steps); 'greedy' = the mean return of {cfg.eval_episodes} greedy "
        "episode(s) after that many meta-test episodes; 'normalised' = (greedy - stop) / (scripted - stop) "
        "with the stop and scripted reference policies (c3f.envs.navigation.policies) on the same worlds: "
        "0 = the robots stand still, 1 = the heuristic; 'IQM' = the interquartile mean over seeds of the "
        "normalised score; 'init' = the untrained network of the method's algorithm (the meta-training "
        "runs' common random init), 'ep 0' = the policy the fine-tuning starts from (C3F: the meta policy; "
        "transfer: the last sub-task's policy; multitask: the joint policy; scratch: a random init)."
    )
    if n == 1:
        note += " With one seed the CI collapses to the point."
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *["| " + " | ".join(r) + " |" for r in rows],
        "",
        note,
    ]
    text = "\n".join(lines) + "\n"
    (outdir / "table.md").write_text(text)
    return text


def plot_learning_curve(cfg: Config, results: list[dict], sequence: int, path: Path) -> None:
    """Left: the meta-test training return per episode; right: the greedy normalised score at every
    evaluation (0 = stop, 1 = scripted); mean over seeds with the bootstrap band, one line per method."""
    runs = [r for r in results if r["sequence"] == sequence]
    fig = Figure(figsize=(11, 4))
    FigureCanvasAgg(fig)
    raw, norm = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    episodes = np.arange(1, cfg.meta_test_episodes + 1)
    for method in method_list(cfg):
        returns = np.array([r["methods"][method]["returns"] for r in runs])
        mean, lo, hi = bootstrap_ci(returns, n_resamples=cfg.bootstrap_resamples)
        raw.plot(episodes, mean, label=method)
        raw.fill_between(episodes, lo, hi, alpha=0.25)
        scores = np.stack([normalised(r, method) for r in runs])
        mean, lo, hi = bootstrap_ci(scores, n_resamples=cfg.bootstrap_resamples)
        eval_at = runs[0]["methods"][method]["eval_at"]
        norm.plot(eval_at, mean, marker="o", label=method)
        norm.fill_between(eval_at, lo, hi, alpha=0.25)
    raw.set_xlabel("meta-test episode")
    raw.set_ylabel("training return (epsilon-greedy)")
    norm.set_xlabel("meta-test episodes before the evaluation")
    norm.set_ylabel("greedy normalised score (stop 0, scripted 1)")
    norm.axhline(0.0, color="grey", linestyle=":", linewidth=1)
    norm.axhline(1.0, color="grey", linestyle="--", linewidth=1)
    fig.suptitle(
        f"Navigation sequence {sequence}: mean over {len(runs)} seed(s), 95% bootstrap CI", fontsize=10
    )
    raw.legend(fontsize=8)
    norm.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def plot_fig4(cfg: Config, result: dict, path: Path) -> None:
    """Fig. 4: one panel per method, a greedy rollout on the meta-testing sub-task of the policy of
    ``result``'s seed after the meta-test episode closest to the first reported point (the 50th of
    150), every panel on the same world."""
    sequence, seed, labels = result["sequence"], result["seed"], method_list(cfg)
    task = make_sequence(cfg, sequence).test_task
    limit = task.config.max_steps
    columns = min(4, len(labels))
    rows = math.ceil(len(labels) / columns)
    fig = Figure(figsize=(4.5 * columns, 4.8 * rows), dpi=100)
    FigureCanvasAgg(fig)
    for panel, label in enumerate(labels):
        arm = result["methods"][label]
        index = nearest_eval(arm["eval_at"], checkpoints(cfg.meta_test_episodes)[0])
        torch.manual_seed(seed)
        env = task.make_env()
        parts = make_method_algorithm(cfg, METHODS[label].algorithm).build(env)
        parts.load_params(arm["eval_params"][index], target=False)
        env = parts.acting_env(env, limit)
        env.set_seed(seed)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(limit, parts.policy, break_when_any_done=True)
        env.close()
        title = (
            f"{label}, after meta-test episode {arm['eval_at'][index]}\n"
            f"return {float(rollout['next', 'reward'].sum()):.1f}"
        )
        plot_rollout(rollout, task.config, title=title, ax=fig.add_subplot(rows, columns, panel + 1))
    fig.suptitle(
        f"Navigation sequence {sequence}, task {task.name}, seed {seed}: greedy rollouts", fontsize=11
    )
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / fig.get_figheight()))  # room for the suptitle
    fig.savefig(path)


def main(argv: list[str] | None = None) -> None:
    quiet_third_party_logs()
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    outdir = Path(cfg.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    seeds, sequences, labels = seed_list(cfg), sequence_list(cfg), method_list(cfg)
    for k in sequences:
        seq = make_sequence(cfg, k)
        print(
            f"c3f navigation: sequence {k} ({', '.join(t.name for t in seq.train_tasks)} -> {seq.test_task.name})"
        )
    jobs = grid(cfg)
    print(
        f"methods {labels}, seeds {seeds}: {len(jobs)} job(s), {cfg.jobs} at a time ({cfg.backend} backend)"
    )
    start = time.perf_counter()
    # SIGTERM / SIGINT stop every run at its next checkpoint; the same command resumes.
    with exit_cleanly_on_stop():
        args = [(cfg, *job) for job in jobs]
        results = merge_jobs(
            run_grid(run_job, args, processes=cfg.jobs, backend=cfg.backend, address=cfg.address)
        )
        write_outputs(cfg, results, len(jobs), time.perf_counter() - start)


def write_outputs(cfg: Config, results: list[dict], n_jobs: int, seconds: float) -> None:
    """The table (printed too) and the figures of the finished grid, under ``cfg.outdir``."""
    outdir, sequences = Path(cfg.outdir), sequence_list(cfg)
    for result in results:
        final = {m: round(a["returns"][-1], 2) for m, a in result["methods"].items()}
        print(f"sequence {result['sequence']} seed {result['seed']}: last meta-test training returns {final}")
    print(f"{n_jobs} job(s) in {seconds:.1f} s")
    header, rows = make_table(cfg, results)
    text = write_table(cfg, header, rows, outdir)
    for k in sequences:
        plot_learning_curve(cfg, results, k, outdir / f"learning_curve_seq{k}.png")
        first = next(r for r in results if r["sequence"] == k)
        plot_fig4(cfg, first, outdir / f"trajectories_seq{k}.png")
    print(f"outputs in {outdir}: table.md, table.csv, learning_curve_seq<k>.png, trajectories_seq<k>.png")
    print(text)


if __name__ == "__main__":
    main()
