"""Does DCG learn the navigation tasks within the paper's budget? The learning study.

For every task (default: the diagnostic ``1x1`` -- one TurtleBot3, one target --, Table I's task I and
task V), every method and every seed, the greedy policy is evaluated on the same fixed evaluation
worlds (``--eval-worlds`` worlds of one batched env seeded ``--eval-seed``) after 0, ``--eval-every``,
2 ``--eval-every``, ... training episodes, up to ``--episodes``. Scores are normalised per task by the
reference policies on the same worlds (``c3f.envs.navigation.policies.reference_returns``)::

    normalised = (return - stop) / (scripted - stop)     # 0: all robots stand still, 1: the heuristic

Methods (``--methods``, comma-separated):

* ``dcg``: DCG with the chosen settings (``c3f.meta.presets.navigation_dcg_config``: shaped signal,
  10 episodes per poll, 4 gradient steps per episode, Polyak targets, Adam);
* ``dcg-no-shaping``: the same without the potential-based shaping;
* ``vdn-graph``: the same settings on the empty coordination graph (utilities only: VDN with a GRU);
* ``dcg-gru128``: the chosen settings with a history encoder (GRU) of width 128 instead of ``--hidden-size``;
* ``dcg-reference``: the settings the recipe used before this study (the reference's: one gradient step
  on 32 episodes per episode, hard target copy every 200 episodes, RMSprop, no shaping);
* ``anchor-vdn``: the anchor built from TorchRL's own components only (``c3f.anchors``: shared
  ``MultiAgentMLP``, ``VDNMixer``, ``QMixerLoss``, transition replay, 100 gradient steps per 400 frames),
  run on the same budget in one-world episodes (frames / episode length);
* ``anchor-iql``: the same anchor without a mixer: independent Q-learning, every agent's Q trained by
  TorchRL's ``DQNLoss`` on the team reward;
* ``iql``, ``vdn``, ``qmix``, ``qtran``, ``updet``: the baselines of ``c3f.algorithms`` (GRU agents;
  UPDeT's transformer agents with tokens of width ``--hidden-size``; episode replay) with
  the same trainer settings as ``dcg`` and the same optimiser and exploration.

Outputs, under ``--outdir`` (basename ``--report``, default ``study``): ``study.md`` (references, then
the normalised greedy score per method and episode with 95 % percentile-bootstrap CIs over seeds, the raw
returns at the last episode and the goals of issue 9 checked), ``study.csv`` (every run, task, method,
seed, episode, raw return and score), ``study.png`` (one panel per task: normalised score vs episodes,
mean over seeds with the CI band) and ``study_trajectories.png`` (a greedy rollout of the first seed's
``dcg`` policy at its last checkpoint on the last task, world 0 of the evaluation worlds). ``runs/<task>/<method>/seed<k>/`` keeps each run's checkpoint and curve: a
rerun resumes and reuses what finished (a changed setting needs a fresh ``--outdir``).

Run:
    python examples/learning_study.py [--tasks 1x1,I,V] [--methods dcg,dcg-no-shaping,vdn-graph,anchor-vdn]
        [--seeds 0,1,2] [--episodes 1000] [--eval-every 50] [--eval-worlds 16] [--jobs 2]
"""

from __future__ import annotations

import csv
import dataclasses
import json
import multiprocessing
import os
import sys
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

from c3f.algorithms import DCG, Algorithm, DCGConfig, make_algorithm  # noqa: E402
from c3f.anchors import VDNAnchorConfig, greedy_return, train_anchor  # noqa: E402
from c3f.checkpoint import read_checkpoint  # noqa: E402
from c3f.console import quiet_third_party_logs  # noqa: E402
from c3f.envs import make_task  # noqa: E402
from c3f.envs.navigation.plotting import plot_rollout  # noqa: E402
from c3f.envs.navigation.policies import reference_returns  # noqa: E402
from c3f.evaluation import bootstrap_ci, normalised_score  # noqa: E402
from c3f.meta import SubTaskTrainer, TrainerConfig, greedy_returns  # noqa: E402
from c3f.meta.presets import (  # noqa: E402
    navigation_dcg_config,
    navigation_q_learning_settings,
    navigation_trainer_config,
)
from c3f.recipes import parse_recipe_config  # noqa: E402

#: The anchors' methods and their mixer (c3f.anchors); every other method runs c3f's trainer.
ANCHORS = {"anchor-vdn": "vdn", "anchor-iql": "iql"}
#: The baselines of c3f.algorithms, with DCG's chosen trainer, optimiser and exploration settings.
BASELINES = ("iql", "vdn", "qmix", "qtran", "updet")
METHODS = ("dcg", "dcg-no-shaping", "vdn-graph", "dcg-gru128", "dcg-reference", *BASELINES, *ANCHORS)


@dataclass
class Config:
    """Every setting of the study; each field is also a ``--flag``."""

    tasks: str = "1x1,I,V"  # comma-separated navigation task names
    methods: str = "dcg,dcg-no-shaping,vdn-graph,anchor-vdn"  # comma-separated, from METHODS
    seeds: str = "0,1,2"
    episodes: int = 1000  # training episodes per run
    eval_every: int = 40  # episodes between greedy evaluations
    eval_worlds: int = 16  # fixed evaluation worlds (one episode each)
    eval_seed: int = 12345  # world k of the evaluation env is seeded eval_seed + k
    max_steps: int = 0  # episode length override (0: the tasks' own, 100)
    hidden_size: int = 64  # DCG GRU size
    bootstrap_resamples: int = 10_000
    outdir: str = "runs/learning_study"
    report: str = "study"  # basename of the report files (<report>.md, .csv, .png)
    threads: int = 1  # torch threads per process
    jobs: int = 1  # runs at once (processes)


def parse_config(argv: list[str] | None = None) -> Config:
    parser, cfg = parse_recipe_config(Config, {}, argv, description=__doc__.split("\n")[0])
    for name in ("episodes", "eval_every", "eval_worlds", "threads", "jobs", "bootstrap_resamples"):
        if getattr(cfg, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(cfg, name)}; expected an int >= 1")
    if cfg.episodes % cfg.eval_every:
        parser.error(f"--episodes {cfg.episodes}; expected a multiple of --eval-every {cfg.eval_every}")
    methods = split(cfg.methods)
    if not methods or any(m not in METHODS for m in methods):
        parser.error(f"--methods {cfg.methods!r}; expected comma-separated names from {METHODS}")
    try:
        tasks = [make_study_task(cfg, t) for t in split(cfg.tasks)]
    except ValueError as err:
        parser.error(f"--tasks {cfg.tasks!r}: {err}")
    try:
        seeds = [int(s) for s in split(cfg.seeds)]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        parser.error(f"--seeds {cfg.seeds!r}; expected comma-separated ints >= 0")
    # Evaluations fall between polls: DCG collects episodes_per_poll episodes per poll, the anchor
    # frames_per_batch frames per batch.
    k = navigation_trainer_config(tasks[0].config).episodes_per_poll
    if any(m not in ANCHORS for m in methods) and cfg.eval_every % k:
        parser.error(f"--eval-every {cfg.eval_every}; expected a multiple of DCG's episodes per poll ({k})")
    if any(m in ANCHORS for m in methods):
        for task in tasks:
            frames, batch = cfg.eval_every * task.config.max_steps, anchor_config(task).frames_per_batch
            if frames % batch:
                parser.error(
                    f"--eval-every {cfg.eval_every}: {frames} frames on task {task.name}; expected a multiple "
                    f"of the anchor's {batch} frames per batch"
                )
    return cfg


def split(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


# -- tasks and methods -----------------------------------------------------------------------------
def make_study_task(cfg: Config, name: str):
    task = make_task("navigation", name)
    if cfg.max_steps > 0:
        task = task.replace_config(max_steps=cfg.max_steps)
    return task


def method_setup(cfg: Config, method: str, task) -> tuple[Algorithm, TrainerConfig]:
    """The algorithm and trainer settings of a method trained by c3f's trainer on ``task``."""
    trainer = navigation_trainer_config(task.config)
    if method in BASELINES:
        return make_algorithm(
            method, hidden_size=cfg.hidden_size, **navigation_q_learning_settings()
        ), trainer
    chosen = navigation_dcg_config(hidden_size=cfg.hidden_size)
    if method == "dcg":
        return DCG(chosen), trainer
    if method == "dcg-no-shaping":
        return DCG(chosen), dataclasses.replace(trainer, potential_shaping=0.0)
    if method == "vdn-graph":
        return DCG(dataclasses.replace(chosen, graph="empty")), trainer
    if method == "dcg-gru128":
        return DCG(dataclasses.replace(chosen, hidden_size=128)), trainer
    if method == "dcg-reference":  # the recipe's settings before this study (eq. (6) offset removed)
        reference = TrainerConfig(reward_scale=trainer.reward_scale, reward_loc=trainer.reward_loc)
        return DCG(DCGConfig(hidden_size=cfg.hidden_size, eps_anneal_steps=10_000)), reference
    raise ValueError(f"method={method!r}; expected a method of {METHODS} other than the anchors")


def anchor_config(task, mixer: str = "vdn") -> VDNAnchorConfig:
    """The anchor of issue 9 (16 worlds x 25 steps per batch, 100 gradient steps per batch)."""
    return VDNAnchorConfig(mixer=mixer, steps_per_batch=min(25, task.config.max_steps))


def _atomic_json(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


def run_trainer(cfg: Config, task_name: str, method: str, seed: int) -> dict:
    """One run of c3f's trainer, trained in chunks of ``eval_every`` episodes (each resumes from the run's checkpoint:
    the same parameters as one uninterrupted run), the greedy policy evaluated after every chunk."""
    torch.set_num_threads(cfg.threads)
    task = make_study_task(cfg, task_name)
    algorithm, trainer_config = method_setup(cfg, method, task)
    workdir = Path(cfg.outdir) / "runs" / task_name / method / f"seed{seed}"
    workdir.mkdir(parents=True, exist_ok=True)
    curve_path = workdir / "curve.json"
    curve = json.loads(curve_path.read_text()) if curve_path.exists() else {"episodes": [], "returns": []}
    if not curve["episodes"]:
        torch.manual_seed(seed)  # the trainer's init: its components are built right after this
        params = algorithm.build(task.make_env()).get_params()
        curve["episodes"].append(0)
        curve["returns"].append(
            greedy_returns(algorithm, params, task, worlds=cfg.eval_worlds, seed=cfg.eval_seed)
        )
        curve["train"], curve["time_s"] = [], 0.0
        _atomic_json(curve, curve_path)
    for stop in range(curve["episodes"][-1] + cfg.eval_every, cfg.episodes + 1, cfg.eval_every):
        tic = time.perf_counter()
        trainer = SubTaskTrainer(
            task,
            algorithm,
            trainer_config,
            episodes=stop,
            seed=seed,
            checkpoint_path=workdir / "checkpoint.pt",
            checkpoint_every=stop,
        )
        result = trainer.run()
        curve["episodes"].append(stop)
        curve["returns"].append(
            greedy_returns(algorithm, result.params, task, worlds=cfg.eval_worlds, seed=cfg.eval_seed)
        )
        curve["train"] = result.episode_metrics
        curve["time_s"] += time.perf_counter() - tic
        _atomic_json(curve, curve_path)
        # one line per evaluation chunk: a log of a long study shows how far each run got
        print(
            f"{task_name} {method} seed{seed}: {stop}/{cfg.episodes} episodes, greedy return "
            f"{float(np.mean(curve['returns'][-1])):.1f}, {curve['time_s']:.0f} s",
            file=sys.stderr,
            flush=True,
        )
    return _up_to(curve, cfg.episodes)


def _up_to(curve: dict, episodes: int) -> dict:
    """The evaluations of ``curve`` up to ``episodes`` (a longer run in the same outdir has more)."""
    keep = sum(e <= episodes for e in curve["episodes"])
    train = curve.get("train", [])[:episodes]
    # time_s stays the wall time of the whole run so far (it is not recorded per evaluation)
    return {**curve, "episodes": curve["episodes"][:keep], "returns": curve["returns"][:keep], "train": train}


def run_anchor(cfg: Config, task_name: str, method: str, seed: int) -> dict:
    """A TorchRL-components anchor (VDN or IQL) on the same budget (one-world episodes of the task's length)."""
    torch.set_num_threads(cfg.threads)
    task = make_study_task(cfg, task_name)
    workdir = Path(cfg.outdir) / "runs" / task_name / method / f"seed{seed}"
    workdir.mkdir(parents=True, exist_ok=True)
    curve_path = workdir / "curve.json"
    if curve_path.exists():  # a finished run (not resumable mid-way): reuse it if it is long enough
        curve = json.loads(curve_path.read_text())
        if curve["episodes"][-1] >= cfg.episodes:
            return _up_to(curve, cfg.episodes)
    limit = task.config.max_steps
    anchor = anchor_config(task, ANCHORS[method])
    every = cfg.eval_every * limit  # frames between evaluations (parse_config checked the multiple)
    returns = []

    def evaluate(policy) -> float:
        value = greedy_return(policy, task, worlds=cfg.eval_worlds, seed=cfg.eval_seed)
        returns.append([value])  # the mean over the worlds
        return value

    tic = time.perf_counter()
    result = train_anchor(
        task, anchor, total_frames=cfg.episodes * limit, seed=seed, eval_every_frames=every, evaluate=evaluate
    )
    curve = {
        "episodes": [frames // limit for frames, _, _ in result.evaluations],
        "returns": returns,
        "train": [],
        "time_s": time.perf_counter() - tic,
    }
    _atomic_json(curve, curve_path)
    return curve


def run_one(cfg: Config, task_name: str, method: str, seed: int) -> dict:
    if method in ANCHORS:
        return run_anchor(cfg, task_name, method, seed)
    return run_trainer(cfg, task_name, method, seed)


# -- statistics, table and figures ---------------------------------------------------------------
def scores(curve: dict, refs) -> np.ndarray:
    """``[evaluations]`` normalised greedy scores (mean over the evaluation worlds)."""
    raw = np.array(curve["returns"]).mean(axis=1)
    return normalised_score(raw, refs["stop"], refs["scripted"])


def summarise(cfg: Config, results: dict, refs: dict) -> dict:
    """``{(task, method): (episodes, scores [S, E], raw [S, E])}``."""
    out = {}
    for (task, method), curves in results.items():
        episodes = curves[0]["episodes"]
        out[task, method] = (
            episodes,
            np.stack([scores(c, refs[task]) for c in curves]),
            np.stack([np.array(c["returns"]).mean(axis=1) for c in curves]),
        )
    return out


def _cell(values: np.ndarray, cfg: Config, digits: int = 2) -> str:
    mean, lo, hi = bootstrap_ci(values, n_resamples=cfg.bootstrap_resamples, seed=0)
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


#: Issue 9's goals: the normalised score after 200 episodes (the other tasks are diagnostic steps).
GOALS_AT_200 = {"1x1": 0.9, "I": 0.7, "V": 0.7}


def goal_lines(cfg: Config, summary: dict) -> list[str]:
    """The goals of issue 9, checked on the mean over seeds."""
    lines = []
    for task in split(cfg.tasks):
        if (task, "dcg") not in summary or task not in GOALS_AT_200:
            continue
        episodes, s, _ = summary[task, "dcg"]
        mean = s.mean(axis=0)
        at = {e: m for e, m in zip(episodes, mean, strict=True)}
        if 200 in at:
            target = GOALS_AT_200[task]
            verdict = "met" if at[200] >= target else "NOT met"
            lines.append(f"- {task}: dcg @ 200 episodes = {at[200]:.2f} (goal >= {target}): {verdict}")
            if (task, "anchor-vdn") in summary and task != "1x1":
                a_episodes, a_scores, _ = summary[task, "anchor-vdn"]
                if 200 in a_episodes:
                    anchor = a_scores.mean(axis=0)[a_episodes.index(200)]
                    verdict = "met" if at[200] > anchor else "NOT met"
                    lines.append(f"- {task}: dcg @ 200 ahead of anchor-vdn @ 200 ({anchor:.2f}): {verdict}")
        last = episodes[-1]
        if last >= 1000 and task != "1x1":
            verdict = "met" if at[last] >= 0.9 else "NOT met"
            lines.append(f"- {task}: dcg @ {last} = {at[last]:.2f} (goal >= 0.9): {verdict}")
        best = max(mean[:-1]) if len(mean) > 1 else mean[-1]
        verdict = "met" if mean[-1] >= best - 0.05 else "NOT met"
        lines.append(
            f"- {task}: no decline: dcg @ {last} = {mean[-1]:.2f} vs best earlier {best:.2f}: {verdict}"
        )
    return lines


def write_report(cfg: Config, summary: dict, refs: dict, results: dict, outdir: Path) -> str:
    seeds = split(cfg.seeds)
    shown = sorted(
        {0, 40, 120, 200, 400, 600, 800, cfg.episodes} & set(range(0, cfg.episodes + 1, cfg.eval_every))
    )
    lines = [
        f"# Learning study: greedy normalised score (0 = stop, 1 = scripted) on {cfg.eval_worlds} fixed worlds "
        f"(seed {cfg.eval_seed}), mean [95% bootstrap CI] over {len(seeds)} seed(s)",
        "",
        "| task | stop | random | scripted | scripted: targets covered | nearest-target (no coordination) "
        "| nearest-target normalised |",
        "|---|---|---|---|---|---|---|",
    ]
    for task in split(cfg.tasks):
        r = refs[task]
        lines.append(
            f"| {task} | {r['stop']:.1f} | {r['random']:.1f} | {r['scripted']:.1f} | "
            f"{100 * r.covered['scripted'].mean():.0f} % | {r['nearest']:.1f} | "
            f"{normalised_score(r['nearest'], r['stop'], r['scripted']):.2f} |"
        )
    header = ["task", "method", *[f"@ {e}" for e in shown], f"raw @ {cfg.episodes}", "run time (s)"]
    lines += ["", "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for (task, method), (episodes, s, raw) in summary.items():
        cells = [
            task,
            method,
            *[_cell(s[:, episodes.index(e)], cfg) for e in shown],
            _cell(raw[:, -1], cfg, 0),
        ]
        cells.append(f"{np.mean([c['time_s'] for c in results[task, method]]):.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Goals (issue 9, dcg, mean over seeds):", *goal_lines(cfg, summary), ""]
    text = "\n".join(lines)
    (outdir / f"{cfg.report}.md").write_text(text)
    with open(outdir / f"{cfg.report}.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "method", "seed", "episode", "greedy_return", "normalised"])
        for (task, method), curves in results.items():
            for seed, curve in zip(seeds, curves, strict=True):
                s = scores(curve, refs[task])
                for e, raw, score in zip(
                    curve["episodes"], np.mean(curve["returns"], axis=1), s, strict=True
                ):
                    writer.writerow([task, method, seed, e, f"{raw:.3f}", f"{score:.4f}"])
    return text


def plot_study(cfg: Config, summary: dict, path: Path) -> None:
    tasks = split(cfg.tasks)
    fig = Figure(figsize=(5 * len(tasks), 4))
    FigureCanvasAgg(fig)
    for i, task in enumerate(tasks):
        ax = fig.add_subplot(1, len(tasks), i + 1)
        for (t, method), (episodes, s, _) in summary.items():
            if t != task:
                continue
            mean, lo, hi = bootstrap_ci(s, n_resamples=cfg.bootstrap_resamples, seed=0)
            ax.plot(episodes, mean, label=method)
            ax.fill_between(episodes, lo, hi, alpha=0.2)
        ax.axhline(0.0, color="grey", linestyle=":", linewidth=1)
        ax.axhline(1.0, color="grey", linestyle="--", linewidth=1)
        ax.set_title(f"task {task}: greedy, {len(split(cfg.seeds))} seed(s), 95% CI", fontsize=10)
        ax.set_xlabel("training episodes")
        ax.set_ylabel("normalised score (stop 0, scripted 1)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def plot_trajectories(cfg: Config, task_name: str, seed: int, path: Path) -> None:
    """A greedy rollout of the ``dcg`` policy of ``seed`` after the last episode, on world 0 of the
    evaluation worlds."""
    task = make_study_task(cfg, task_name)
    algorithm, _ = method_setup(cfg, "dcg", task)
    state = read_checkpoint(Path(cfg.outdir) / "runs" / task_name / "dcg" / f"seed{seed}" / "checkpoint.pt")
    parts = algorithm.build(task.make_env())
    parts.load_params(state["params"], target=False)
    env = parts.acting_env(task.make_env(), task.config.max_steps)
    env.set_seed(cfg.eval_seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(task.config.max_steps, parts.policy, break_when_any_done=True)
    covered = int(rollout["next", "targets_covered"][-1])
    title = (
        f"DCG (chosen settings), task {task_name}, seed {seed}, after {state['episode']} episodes\n"
        f"greedy return {float(rollout['next', 'reward'].sum()):.1f}, {covered}/{task.config.n_targets} targets covered"
    )
    plot_rollout(rollout, task.config, title=title, path=path)


def main(argv: list[str] | None = None) -> None:
    quiet_third_party_logs()
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    outdir = Path(cfg.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    tasks, methods, seeds = split(cfg.tasks), split(cfg.methods), [int(s) for s in split(cfg.seeds)]
    refs = {
        t: reference_returns(make_study_task(cfg, t), episodes=cfg.eval_worlds, seed=cfg.eval_seed)
        for t in tasks
    }
    jobs = [(t, m, s) for t in tasks for m in methods for s in seeds]
    print(
        f"learning study: tasks {tasks}, methods {methods}, seeds {seeds}, {cfg.episodes} episodes, {len(jobs)} runs"
    )
    start = time.perf_counter()
    if cfg.jobs > 1:
        with ProcessPoolExecutor(
            max_workers=cfg.jobs, mp_context=multiprocessing.get_context("spawn")
        ) as pool:
            curves = list(pool.map(run_one, *zip(*[(cfg, *job) for job in jobs], strict=True)))
    else:
        curves = [run_one(cfg, *job) for job in jobs]
    results: dict = {}
    for (task, method, _), curve in zip(jobs, curves, strict=True):
        results.setdefault((task, method), []).append(curve)
    print(f"{len(jobs)} runs in {time.perf_counter() - start:.1f} s")
    summary = summarise(cfg, results, refs)
    text = write_report(cfg, summary, refs, results, outdir)
    plot_study(cfg, summary, outdir / f"{cfg.report}.png")
    written = [f"{cfg.report}.md", f"{cfg.report}.csv", f"{cfg.report}.png"]
    if "dcg" in methods:
        written.append(f"{cfg.report}_trajectories.png")
        plot_trajectories(cfg, tasks[-1], seeds[0], outdir / written[-1])
    print(f"outputs in {outdir}: {', '.join(written)}")
    print(text)


if __name__ == "__main__":
    main()
