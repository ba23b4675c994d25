"""C3F vs DCG-transfer on a multi-robot navigation task sequence (paper Table I, lower part; Fig. 4).

For every seed, two methods get the same budgets on one navigation task sequence (three meta-training
sub-tasks, one meta-testing sub-task, ``c3f.envs.task_sequence("navigation", k)``):

* **C3F** (``MetaLearner.run``): one independent DCG run per meta-training sub-task, the meta-update
  (``--mode maml`` by default; ``fomaml``, ``reptile`` or ``multitask``), then fine-tuning of the meta
  policy on the meta-testing sub-task;
* **DCG-transfer** (``MetaLearner.sequential_transfer``): DCG trained on the meta-training sub-tasks in
  turn, each run initialising the next, then the same fine-tuning.

Both fine-tune with the same settings and seed: epsilon restarts at ``--fine-tune-eps-start`` (0.3), not
at 1, so the meta-test returns measure the transferred policy rather than a fresh round of exploration.

Outputs, under ``--outdir``:

* ``table.md`` / ``table.csv``: per method, ACT(s) = mean wall time per meta-training episode (the
  ``time_s`` of every episode's collection + learning), the meta-test training return (epsilon-greedy)
  at three meta-test episodes -- the 50th / 100th / 150th of the paper's 150, or for shorter budgets the
  episodes closest to 1/3, 2/3 and 3/3 of ``--meta-test-episodes`` (the columns carry the actual
  numbers) -- and the greedy return after those episodes (the periodic evaluation closest to them).
  Brackets are 95 % percentile-bootstrap confidence intervals over seeds (10k resamples, numpy
  ``Generator`` with a fixed seed); with one seed every resample is that seed, so the interval collapses
  to the point.
* ``learning_curve.png``: the meta-test training return per episode, mean over seeds with the
  bootstrap band, one line per method.
* ``trajectories.png``: Fig. 4: a greedy rollout on the meta-testing sub-task of the C3F policy of the
  first seed after the first reported meta-test episode (the 50th with ``--paper``).
* ``runs/<config hash>/<method>/seed<k>/``: the MetaLearner's CSV logs (and wandb files with
  ``--wandb``) and checkpoints. A rerun with the same settings resumes (finished runs are loaded, not
  retrained; a killed run continues from its last checkpoint); changed settings get a fresh folder.

The default is a QUICK configuration (3 seeds, 30 meta-train episodes per sub-task, 30 meta-test
episodes, hidden 16, episodes cut to 20 steps, a short epsilon schedule): about a minute on 2 CPU
cores, a smoke test of the whole protocol, not a result. ``--paper`` switches to the paper scale: 200
meta-training episodes per sub-task, 150 meta-test episodes, GRU hidden size 64, the tasks' own
100-step episodes, batches of 32 episodes, 30 seeds (0..29) -- CPU hours; ``--jobs 2`` runs two seeds at
a time. Flags given besides ``--paper`` override its values.

Configuration: the ``Config`` dataclass below; every field is a ``--flag`` (``--paper`` picks the
``PAPER`` values first).

Run:
    python examples/c3f_navigation.py [--sequence 1] [--seeds 0,1] [--mode maml] [--paper]
        [--meta-train-episodes 30] [--meta-test-episodes 30] [--hidden-size 16] [--max-steps 20]
        [--outdir runs/c3f_navigation] [--threads 1] [--jobs 1] [--workers 1] [--wandb]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from c3f.algorithms import DCG  # noqa: E402
from c3f.envs import task_sequence  # noqa: E402
from c3f.envs.navigation.plotting import plot_rollout  # noqa: E402
from c3f.envs.navigation.policies import reference_returns  # noqa: E402
from c3f.evaluation import bootstrap_ci, normalised_score  # noqa: E402
from c3f.meta import MetaLearner, MetaRates, TrainerConfig  # noqa: E402
from c3f.meta.presets import navigation_dcg_config, navigation_trainer_config  # noqa: E402

METHODS = ("C3F", "DCG-transfer")


@dataclass
class Config:
    """Every setting of the recipe; each field is also a ``--flag`` (booleans are switches)."""

    sequence: int = 1  # navigation task sequence, 1..4
    seeds: str = "0,1,2"  # comma-separated run seeds
    mode: str = "maml"  # C3F meta-update: maml, fomaml, reptile or multitask
    meta_train_episodes: int = 30  # episodes per meta-training sub-task (paper: 200)
    meta_test_episodes: int = 30  # fine-tuning episodes on the meta-testing sub-task (paper: 150)
    eval_every: int = 10  # meta-test episodes between greedy evaluations (logged to CSV)
    eval_episodes: int = 1  # greedy episodes per evaluation
    max_steps: int = 20  # episode length override for every task (0: the tasks' own, 100)
    hidden_size: int = 16  # DCG GRU size (paper: 64)
    # The other DCG settings are the ones the learning study chose (c3f.meta.presets, which says
    # why); these flags are the budget-dependent ones.
    batch_episodes: int = 16  # episodes per gradient step
    meta_batch_episodes: int = (
        8  # episodes of each MAML support and query batch (both fit a sub-task's buffer)
    )
    episodes_per_poll: int = 10  # episodes collected at once (one batched env); divides every episode count
    updates_per_episode: int = 4  # gradient steps per collected episode
    eps_anneal_steps: int = 300  # env steps of the linear epsilon schedule, 1 -> 0.05 (every training run)
    fine_tune_eps_start: float = 0.3  # meta-test fine-tuning (both methods) starts from this epsilon
    fine_tune_eps_anneal_steps: int = 150  # ... and anneals it to 0.05 over this many env steps
    # Meta-update rates; MAML gradients are norm-clipped at 10 (MetaLearner's max_grad_norm), so
    # a step of eq. (4) moves theta by at most alpha * 10, one of eq. (5) by beta * 10 per task.
    # Chosen on seed 0 of sequence 1 at paper scale among beta_u in {0.05, 0.01, 0.002}: the greedy
    # return of theta_m on the meta-testing task was 2724 / 3759 / 4044 (the sub-tasks' mean: 3998):
    # the sub-task runs moved theta by a norm of ~3.7 from their common init, and a larger step of
    # eq. (5) leaves that region.
    alpha: float = 0.01  # MAML inner rate, eq. (4)
    beta_utility: float = 0.002  # outer rate of the utility module (and encoder)
    beta_payoff: float = 0.0016  # outer rate of the payoff module ("a little smaller")
    bootstrap_resamples: int = 10_000
    checkpoint_every: int = 10  # episodes between the checkpoints of every training run
    outdir: str = "runs/c3f_navigation"
    threads: int = 1  # torch intra-op threads per process; tiny networks run fastest on one
    jobs: int = 1  # seeds run in this many processes at once (each seed: C3F, then DCG-transfer)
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
    meta_batch_episodes=16,
    # The reference's 50k-step schedule would end after 500 episodes, past the 200 of a sub-task:
    # here epsilon reaches 0.05 after 50 episodes of each meta-training run and after 50 of the
    # meta-test fine-tuning.
    eps_anneal_steps=5_000,
    fine_tune_eps_anneal_steps=5_000,
    checkpoint_every=50,
)


def parse_config(argv: list[str] | None = None) -> Config:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for field in dataclasses.fields(Config):
        flag = f"--{field.name.replace('_', '-')}"
        if isinstance(field.default, bool):
            parser.add_argument(flag, action="store_true", default=argparse.SUPPRESS)
        else:
            parser.add_argument(flag, type=type(field.default), default=argparse.SUPPRESS)
    given = vars(parser.parse_args(argv))  # only the flags on the command line
    base = Config(**PAPER, paper=True) if given.get("paper") else Config()
    cfg = dataclasses.replace(base, **given)
    if cfg.sequence not in (1, 2, 3, 4):
        parser.error(f"--sequence {cfg.sequence}; expected 1..4")
    for name in (
        "jobs",
        "workers",
        "threads",
        "checkpoint_every",
        "bootstrap_resamples",
        "episodes_per_poll",
    ):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(cfg, name)}; expected an int >= 1")
    try:
        seeds = seed_list(cfg)
    except ValueError:
        parser.error(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0, e.g. 0,1,2")
    if not seeds or min(seeds) < 0:
        parser.error(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0, e.g. 0,1,2")
    for name in ("meta_train_episodes", "meta_test_episodes", "eval_every"):
        if getattr(cfg, name) % cfg.episodes_per_poll:
            parser.error(
                f"--{name.replace('_', '-')} {getattr(cfg, name)}; expected a multiple of "
                f"--episodes-per-poll {cfg.episodes_per_poll}"
            )
    if not 0 <= cfg.fine_tune_eps_start <= 1:
        parser.error(f"--fine-tune-eps-start {cfg.fine_tune_eps_start}; expected a float in [0, 1]")
    return cfg


def seed_list(cfg: Config) -> list[int]:
    return [int(s) for s in cfg.seeds.split(",") if s.strip()]


# -- the task sequence and the learners -----------------------------------------------------------
def make_sequence(cfg: Config):
    """The task sequence, every task's frozen config with ``max_steps`` replaced if asked."""
    seq = task_sequence("navigation", cfg.sequence)
    if cfg.max_steps <= 0:
        return seq

    def cut(task):
        return task.replace_config(max_steps=cfg.max_steps)

    return dataclasses.replace(
        seq, train_tasks=tuple(cut(t) for t in seq.train_tasks), test_task=cut(seq.test_task)
    )


def make_algorithm(cfg: Config, fine_tune: bool = False) -> DCG:
    """DCG for the training runs, or (``fine_tune``) for the meta-test fine-tuning of both methods."""
    algorithm = DCG(navigation_dcg_config(hidden_size=cfg.hidden_size, eps_anneal_steps=cfg.eps_anneal_steps))
    if fine_tune:
        algorithm = algorithm.replace(
            eps_start=cfg.fine_tune_eps_start, eps_anneal_steps=cfg.fine_tune_eps_anneal_steps
        )
    return algorithm


def make_trainer_config(cfg: Config) -> TrainerConfig:
    """The training runs' settings (every phase, both methods)."""
    task = make_sequence(cfg).test_task  # all tasks of a sequence share R_0 and N_max
    return navigation_trainer_config(
        task.config,
        batch_episodes=cfg.batch_episodes,
        episodes_per_poll=cfg.episodes_per_poll,
        updates_per_episode=cfg.updates_per_episode,
    )


def run_dir(cfg: Config) -> Path:
    """``outdir/runs/<hash of the training settings>``: reruns resume, changed settings start afresh."""
    keep = {
        k: v
        for k, v in dataclasses.asdict(cfg).items()
        if k not in ("seeds", "outdir", "threads", "jobs", "workers", "wandb", "checkpoint_every")
    }
    digest = hashlib.sha1(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:10]
    return Path(cfg.outdir) / "runs" / digest


def make_learner(cfg: Config, seed: int, method: str) -> MetaLearner:
    return MetaLearner(
        make_sequence(cfg),
        make_algorithm(cfg),
        trainer=make_trainer_config(cfg),
        mode=cfg.mode,
        rates=MetaRates(alpha=cfg.alpha, beta=cfg.beta_utility, groups={"payoff": cfg.beta_payoff}),
        meta_train_episodes=cfg.meta_train_episodes,
        meta_test_episodes=cfg.meta_test_episodes,
        support_batch_episodes=cfg.meta_batch_episodes,
        query_batch_episodes=cfg.meta_batch_episodes,
        eval_every=cfg.eval_every,
        eval_episodes=cfg.eval_episodes,
        fine_tune_algorithm=make_algorithm(cfg, fine_tune=True),
        seed=seed,
        workdir=run_dir(cfg) / method / f"seed{seed}",
        checkpoint_every=cfg.checkpoint_every,
        workers=cfg.workers,
        wandb=cfg.wandb,
    )


def _summary(train_results, test: dict) -> dict:
    times = [m["time_s"] for r in train_results for m in r.episode_metrics]
    return {
        "act": float(np.mean(times)),
        "returns": list(test.episode_returns),
        "eval_at": list(test.eval_at),
        "eval_returns": list(test.eval_returns),
        "eval_params": list(test.eval_params),
    }


def run_seed(cfg: Config, seed: int) -> dict[str, dict]:
    """Both methods for one seed: ``{method: {"act", "returns", "eval_at", "eval_returns",
    "eval_params"}, "references": {"stop", "scripted"}}``; the references are the mean returns of the
    stop and scripted policies on the greedy evaluation's worlds (the same for both methods)."""
    torch.set_num_threads(cfg.threads)
    learner = make_learner(cfg, seed, "C3F")
    result = learner.run()
    transfer = make_learner(cfg, seed, "DCG-transfer").sequential_transfer()
    refs = [reference_returns(learner.test_task, episodes=1, seed=s) for s in learner.eval_seeds]
    return {
        "C3F": _summary(result.train_results, result.meta_test),
        "DCG-transfer": _summary(transfer.train_results, transfer.test),
        "references": {name: float(np.mean([r[name] for r in refs])) for name in ("stop", "scripted")},
        # the untrained network (the meta-training runs' common init) on the same worlds
        "init_return": float(np.mean(learner.evaluate(learner.initial_params()))),
    }


def normalised(result: dict, method: str) -> np.ndarray:
    """The greedy evaluations of ``method`` in one seed's result, normalised (0 stop, 1 scripted)."""
    refs = result["references"]
    return normalised_score(np.array(result[method]["eval_returns"]), refs["stop"], refs["scripted"])


# -- statistics, table and figures ----------------------------------------------------------------
def checkpoints(n_episodes: int) -> list[int]:
    """The reported meta-test episodes: 50/100/150 for the paper's 150, else ~1/3, 2/3, 3/3."""
    return sorted({max(1, round(n_episodes * k / 3)) for k in (1, 2, 3)})


def nearest_eval(eval_at: list[int], episode: int) -> int:
    """The index of the greedy evaluation closest to ``episode`` (the latest of equally close ones)."""
    return min(range(len(eval_at)), key=lambda i: (abs(eval_at[i] - episode), -eval_at[i]))


def make_table(cfg: Config, results: list[dict]) -> tuple[list[str], list[list[str]]]:
    points = checkpoints(cfg.meta_test_episodes)
    eval_at = results[0]["C3F"]["eval_at"]
    greedy_points = sorted({eval_at[nearest_eval(eval_at, p)] for p in points})
    # the normalised score also before fine-tuning (ep 0) and of the untrained network (init)
    score_points = sorted({0, *greedy_points})
    header = [
        "method",
        "ACT(s)",
        *[f"return @ ep {p}" for p in points],
        *[f"greedy @ ep {p}" for p in greedy_points],
        "normalised @ init",
        *[f"normalised @ ep {p}" for p in score_points],
    ]
    rows = []
    for method in METHODS:
        act = np.array([r[method]["act"] for r in results])
        returns = np.array([r[method]["returns"] for r in results])  # [S, episodes]
        greedy = np.array([r[method]["eval_returns"] for r in results])  # [S, evaluations]
        columns = [act, *[returns[:, p - 1] for p in points]]
        columns += [greedy[:, eval_at.index(p)] for p in greedy_points]
        scores = np.stack([normalised(r, method) for r in results])  # [S, evaluations]
        refs = [r["references"] for r in results]
        init = [
            normalised_score(r["init_return"], f["stop"], f["scripted"])
            for r, f in zip(results, refs, strict=True)
        ]
        columns += [np.array(init), *[scores[:, eval_at.index(p)] for p in score_points]]
        cells = [method]
        for values in columns:
            mean, lo, hi = bootstrap_ci(values, n_resamples=cfg.bootstrap_resamples)
            cells.append(f"{mean:.3f} [{lo:.3f}, {hi:.3f}]")
        rows.append(cells)
    return header, rows


def write_table(cfg: Config, header: list[str], rows: list[list[str]], outdir: Path) -> str:
    with open(outdir / "table.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    n = len(seed_list(cfg))
    note = (
        f"Navigation sequence {cfg.sequence}, C3F mode {cfg.mode}, {n} seed(s), "
        f"{cfg.meta_train_episodes} meta-train episodes per sub-task, {cfg.meta_test_episodes} meta-test "
        f"episodes, max_steps {cfg.max_steps or 'task default'}, hidden {cfg.hidden_size}. "
        "Mean [95% percentile-bootstrap CI over seeds]; ACT(s) = mean wall time per meta-training episode "
        "(collection + learning); 'return' = the meta-test training return of that episode (epsilon-greedy, "
        f"epsilon from {cfg.fine_tune_eps_start} to 0.05 over {cfg.fine_tune_eps_anneal_steps} steps); "
        f"'greedy' = the mean return of {cfg.eval_episodes} greedy episode(s) after that many meta-test episodes; "
        "'normalised' = (greedy - stop) / (scripted - stop) with the stop and scripted reference policies "
        "(c3f.envs.navigation.policies) on the same worlds: 0 = the robots stand still, 1 = the heuristic; "
        "'init' = the untrained network (the meta-training runs' common random init), 'ep 0' = the policy "
        "the fine-tuning starts from (C3F: the meta policy; DCG-transfer: the last sub-task's policy)."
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


def plot_learning_curve(cfg: Config, results: list[dict], path: Path) -> None:
    """Left: the meta-test training return per episode; right: the greedy normalised score at every
    evaluation (0 = stop, 1 = scripted); mean over seeds with the bootstrap band, one line per method."""
    fig = Figure(figsize=(11, 4))
    FigureCanvasAgg(fig)
    raw, norm = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    episodes = np.arange(1, cfg.meta_test_episodes + 1)
    eval_at = results[0]["C3F"]["eval_at"]
    for method in METHODS:
        returns = np.array([r[method]["returns"] for r in results])
        mean, lo, hi = bootstrap_ci(returns, n_resamples=cfg.bootstrap_resamples)
        raw.plot(episodes, mean, label=method)
        raw.fill_between(episodes, lo, hi, alpha=0.25)
        scores = np.stack([normalised(r, method) for r in results])
        mean, lo, hi = bootstrap_ci(scores, n_resamples=cfg.bootstrap_resamples)
        norm.plot(eval_at, mean, marker="o", label=method)
        norm.fill_between(eval_at, lo, hi, alpha=0.25)
    raw.set_xlabel("meta-test episode")
    raw.set_ylabel("training return (epsilon-greedy)")
    norm.set_xlabel("meta-test episodes before the evaluation")
    norm.set_ylabel("greedy normalised score (stop 0, scripted 1)")
    for ax in (norm,):
        ax.axhline(0.0, color="grey", linestyle=":", linewidth=1)
        ax.axhline(1.0, color="grey", linestyle="--", linewidth=1)
    fig.suptitle(
        f"Navigation sequence {cfg.sequence}: mean over {len(results)} seed(s), 95% bootstrap CI", fontsize=10
    )
    raw.legend()
    norm.legend()
    fig.tight_layout()
    fig.savefig(path)


def plot_c3f_rollout(cfg: Config, result: dict, seed: int, path: Path) -> None:
    """Fig. 4: a greedy rollout on the meta-testing sub-task of the C3F policy after the meta-test
    episode closest to the first reported point (the 50th of 150)."""
    episode = checkpoints(cfg.meta_test_episodes)[0]
    index = nearest_eval(result["eval_at"], episode)
    episode = result["eval_at"][index]
    task = make_sequence(cfg).test_task
    torch.manual_seed(seed)
    env = task.make_env()
    limit = task.config.max_steps
    parts = make_algorithm(cfg).build(env)
    parts.load_params(result["eval_params"][index], target=False)
    env = parts.acting_env(env, limit)
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(limit, parts.policy, break_when_any_done=True)
    env.close()
    title = (
        f"C3F ({cfg.mode}), task {task.name}, seed {seed}\ngreedy rollout after meta-test episode "
        f"{episode}, return {float(rollout['next', 'reward'].sum()):.2f}"
    )
    plot_rollout(rollout, task.config, title=title, path=path)


def main(argv: list[str] | None = None) -> None:
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    outdir = Path(cfg.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    seeds = seed_list(cfg)
    seq = make_sequence(cfg)
    print(
        f"c3f navigation: sequence {cfg.sequence} ({', '.join(t.name for t in seq.train_tasks)} -> "
        f"{seq.test_task.name}), C3F mode {cfg.mode}, seeds {seeds}, {cfg.jobs} job(s)"
    )
    start = time.perf_counter()
    if cfg.jobs > 1:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=cfg.jobs, mp_context=context) as pool:
            results = list(pool.map(run_seed, [cfg] * len(seeds), seeds))
    else:
        results = [run_seed(cfg, seed) for seed in seeds]
    for seed, result in zip(seeds, results, strict=True):
        final = {m: round(result[m]["returns"][-1], 2) for m in METHODS}
        print(f"seed {seed}: last meta-test training returns {final}")
    print(f"{len(seeds)} seed(s) in {time.perf_counter() - start:.1f} s")
    header, rows = make_table(cfg, results)
    text = write_table(cfg, header, rows, outdir)
    plot_learning_curve(cfg, results, outdir / "learning_curve.png")
    plot_c3f_rollout(cfg, results[0]["C3F"], seeds[0], outdir / "trajectories.png")
    print(f"outputs in {outdir}: table.md, table.csv, learning_curve.png, trajectories.png")
    print(text)


if __name__ == "__main__":
    main()
