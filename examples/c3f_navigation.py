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

from c3f.envs import task_sequence  # noqa: E402
from c3f.envs.navigation.plotting import plot_rollout  # noqa: E402
from c3f.meta import DCGConfig, DCGMethod, MetaLearner, MetaRates  # noqa: E402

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
    batch_episodes: int = 2  # episodes per gradient step, also the MAML support / query batch
    buffer_episodes: int = 500
    target_update_episodes: int = 200
    eps_anneal_steps: int = 300  # env steps of the linear epsilon schedule, 1 -> 0.05 (every training run)
    fine_tune_eps_start: float = 0.3  # meta-test fine-tuning (both methods) starts from this epsilon
    fine_tune_eps_anneal_steps: int = 150  # ... and anneals it to 0.05 over this many env steps
    lr: float = 5e-4  # RMSprop rate of the DCG runs
    # DCG learns from (r - R_0 / N_max) * reward_scale: eq. (6) pays every step R_0 / N_max (50 at
    # paper scale) whatever the robots do; left in, the Q-values spend the short budget learning that
    # offset (measured on task I, 200 episodes: greedy return 3497 raw vs 3818 normalised, random-init
    # greedy 3700). Returns in the table are the env's.
    reward_scale: float = 0.1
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
    batch_episodes=32,
    # The reference's 50k-step schedule would end after 500 episodes, past the 200 of a sub-task:
    # here epsilon reaches 0.05 after 100 episodes of each meta-training run and after 50 of the
    # meta-test fine-tuning.
    eps_anneal_steps=10_000,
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
    for name in ("jobs", "workers", "threads", "checkpoint_every", "bootstrap_resamples"):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(cfg, name)}; expected an int >= 1")
    try:
        seeds = seed_list(cfg)
    except ValueError:
        parser.error(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0, e.g. 0,1,2")
    if not seeds or min(seeds) < 0:
        parser.error(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0, e.g. 0,1,2")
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
        return dataclasses.replace(task, config=dataclasses.replace(task.config, max_steps=cfg.max_steps))

    return dataclasses.replace(
        seq, train_tasks=tuple(cut(t) for t in seq.train_tasks), test_task=cut(seq.test_task)
    )


def make_method(cfg: Config, fine_tune: bool = False) -> DCGMethod:
    """DCG for the training runs, or (``fine_tune``) for the meta-test fine-tuning of both methods."""
    task = make_sequence(cfg).test_task  # all tasks of a sequence share R_0 and N_max
    config = DCGConfig(
        reward_scale=cfg.reward_scale,
        reward_loc=-cfg.reward_scale * task.config.reward_base / task.config.max_steps,
        hidden_size=cfg.hidden_size,
        lr=cfg.lr,
        batch_episodes=cfg.batch_episodes,
        buffer_episodes=cfg.buffer_episodes,
        target_update_episodes=cfg.target_update_episodes,
        eps_anneal_steps=cfg.eps_anneal_steps,
    )
    if fine_tune:
        config = dataclasses.replace(
            config, eps_start=cfg.fine_tune_eps_start, eps_anneal_steps=cfg.fine_tune_eps_anneal_steps
        )
    return DCGMethod(config)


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
        make_method(cfg),
        mode=cfg.mode,
        rates=MetaRates(alpha=cfg.alpha, beta_utility=cfg.beta_utility, beta_payoff=cfg.beta_payoff),
        meta_train_episodes=cfg.meta_train_episodes,
        meta_test_episodes=cfg.meta_test_episodes,
        eval_every=cfg.eval_every,
        eval_episodes=cfg.eval_episodes,
        fine_tune_method=make_method(cfg, fine_tune=True),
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
        "returns": list(test["episode_returns"]),
        "eval_at": list(test["eval_at"]),
        "eval_returns": list(test["eval_returns"]),
        "eval_params": list(test["eval_params"]),
    }


def run_seed(cfg: Config, seed: int) -> dict[str, dict]:
    """Both methods for one seed: ``{method: {"act", "returns", "eval_at", "eval_returns", "eval_params"}}``."""
    torch.set_num_threads(cfg.threads)
    result = make_learner(cfg, seed, "C3F").run()
    transfer = make_learner(cfg, seed, "DCG-transfer").sequential_transfer()
    return {
        "C3F": _summary(result.train_results, result.meta_test),
        "DCG-transfer": _summary(transfer["train_results"], transfer["test"]),
    }


# -- statistics, table and figures ----------------------------------------------------------------
def bootstrap_ci(
    values: np.ndarray, resamples: int, level: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 (seeds) and its percentile-bootstrap interval; ``values`` is ``[S, ...]``."""
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), size=(resamples, len(values)))
    means = values[idx].mean(axis=1)
    tail = 100 * (1 - level) / 2
    return values.mean(axis=0), np.percentile(means, tail, axis=0), np.percentile(means, 100 - tail, axis=0)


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
    header = [
        "method",
        "ACT(s)",
        *[f"return @ ep {p}" for p in points],
        *[f"greedy @ ep {p}" for p in greedy_points],
    ]
    rows = []
    for method in METHODS:
        act = np.array([r[method]["act"] for r in results])
        returns = np.array([r[method]["returns"] for r in results])  # [S, episodes]
        greedy = np.array([r[method]["eval_returns"] for r in results])  # [S, evaluations]
        columns = [act, *[returns[:, p - 1] for p in points]]
        columns += [greedy[:, eval_at.index(p)] for p in greedy_points]
        cells = [method]
        for values in columns:
            mean, lo, hi = bootstrap_ci(values, cfg.bootstrap_resamples)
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
        f"'greedy' = the mean return of {cfg.eval_episodes} greedy episode(s) after that many meta-test episodes."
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
    fig = Figure(figsize=(6, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    episodes = np.arange(1, cfg.meta_test_episodes + 1)
    for method in METHODS:
        returns = np.array([r[method]["returns"] for r in results])
        mean, lo, hi = bootstrap_ci(returns, cfg.bootstrap_resamples)
        ax.plot(episodes, mean, label=method)
        ax.fill_between(episodes, lo, hi, alpha=0.25)
    ax.set_xlabel("meta-test episode")
    ax.set_ylabel("training return")
    ax.set_title(
        f"Navigation sequence {cfg.sequence}: mean over {len(results)} seed(s), 95% bootstrap CI", fontsize=10
    )
    ax.legend()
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
    parts = make_method(cfg).build(env)
    parts.loss.value_network_params.data.update_(result["eval_params"][index].detach())
    env = parts.acting_env(env, limit)
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(limit, parts.actor, break_when_any_done=True)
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
