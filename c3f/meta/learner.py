"""The C3F meta-learner: meta-training, meta-update and meta-testing (paper Section III, Fig. 2).

:class:`MetaLearner` orchestrates the phases over a :class:`~c3f.envs.TaskSequence`:

1. :meth:`MetaLearner.meta_train`: one independent :class:`~c3f.meta.SubTaskTrainer` per
   meta-training sub-task (seed derived from ``(seed, task index)``), one after another or in
   ``workers`` worker processes (same results); for ``multitask``, one run on all sub-tasks.
2. :meth:`MetaLearner.meta_update`: integrates the sub-task policies into the meta policy
   ``theta_m`` with :func:`~c3f.meta.meta_step` (MAML, first-order MAML, Reptile; ``multitask`` and
   ``mean`` are the ablations without a meta-update, see :class:`MetaLearner`).
3. :meth:`MetaLearner.meta_test`: fine-tunes ``theta_m`` on the meta-testing sub-task, recording the
   per-episode training returns and a periodic greedy evaluation.

:meth:`MetaLearner.sequential_transfer` is the paper's baseline protocol (DCG-transfer) with the
same budgets; :meth:`MetaLearner.run` runs 1-3 and returns a :class:`MetaResult`.

Examples:
    >>> from c3f.algorithms import DCG, DCGConfig
    >>> from c3f.envs import task_sequence
    >>> from c3f.meta import MetaRates, TrainerConfig
    >>> learner = MetaLearner(task_sequence("matrix", "climbing"), DCG(DCGConfig(hidden_size=8)),
    ...                       trainer=TrainerConfig(batch_episodes=2, buffer_episodes=8), mode="reptile",
    ...                       rates=MetaRates(alpha=0.1, beta=1.0), meta_train_episodes=3,
    ...                       meta_test_episodes=2, eval_every=1, eval_episodes=1, seed=0)
    >>> result = learner.run()
    >>> len(result.train_results), result.meta_test.eval_at
    (1, [0, 1, 2])
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from c3f._checks import is_int, is_real, positive_int
from c3f.algorithms.common import Algorithm
from c3f.checkpoint import CheckpointError, backup_path, load_checkpoint, save_checkpoint
from c3f.console import progress_bar
from c3f.envs.conventions import env_sizes, episode_limit
from c3f.meta.maml import MetaMode, MetaRates, MetaTask, distance_by_group, meta_step, parameter_group_map
from c3f.meta.training import (
    RunResult,
    SubTaskTrainer,
    TrainerConfig,
    derive_seed,
    episode_seed,
)
from c3f.stopping import stop_on_signals

__all__ = ["FineTuneResult", "MetaLearner", "MetaResult", "TransferResult"]

# Phase ids for the derived seeds: distinct streams for every phase and task.
_META_TRAIN, _META_UPDATE, _TEST, _EVAL, _TRANSFER, _JOINT, _INIT, _SCRATCH = range(8)


#: The checkpoint names of the two fine-tunings :class:`MetaLearner` runs itself (C3F's meta-test
#: and the sequential-transfer baseline's); a protocol names its own as its ``test_phase``.
META_TEST, TRANSFER_TEST = "meta_test", "transfer_test"

#: What the MAML losses of the meta-update bootstrap from (``MetaLearner(meta_targets=...)``).
META_TARGETS = ("self", "sub-task")


def _check_meta_targets(name: str, value: Any) -> str:
    if value not in META_TARGETS:
        raise ValueError(f"{name}={value!r}; expected one of {list(META_TARGETS)}")
    return value


def _optional_positive(name: str, value: Any) -> int | None:
    return None if value is None else positive_int(name, value)


def _task_name(task: Any) -> str:
    return str(getattr(task, "name", type(task).__name__))


def _make_env(task: Any):
    """The env of a :class:`~c3f.envs.Task` or of a plain env factory."""
    return getattr(task, "make_env", task)()


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Runs the block from ``torch.manual_seed(seed)`` and restores the caller's global RNG."""
    state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.random.set_rng_state(state)


def _train_in_worker(trainer_kwargs: dict[str, Any], threads: int) -> None:
    """A worker process's job: one :class:`SubTaskTrainer` run to its final checkpoint."""
    torch.set_num_threads(threads)
    with stop_on_signals(forward_to_children=False):
        SubTaskTrainer(**trainer_kwargs).run()


def _progress_callback(bar: Any) -> Callable[[int, dict[str, float]], None]:
    """An ``on_episode`` hook that moves ``bar`` to the episode and shows return, epsilon, loss."""

    def update(episode: int, row: dict[str, float]) -> None:
        # postfix first: a LogProgress prints its line in update(), with this episode's values
        # NaN loss: no gradient step yet (the replay holds fewer episodes than a batch)
        loss = "-" if math.isnan(row["loss"]) else f"{row['loss']:.4g}"
        bar.set_postfix(
            {"return": f"{row['return']:.2f}", "eps": f"{row['epsilon']:.3f}", "loss": loss}, refresh=False
        )
        bar.update(episode + 1 - bar.n)

    return update


def checkpoint_file(workdir: Path | None, name: str) -> Path | None:
    """``workdir/checkpoints/<name>.pt`` (its folder created), None without a ``workdir``."""
    if workdir is None:
        return None
    path = workdir / "checkpoints" / f"{name}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def phase_progress(learner: Any, seeds: str, desc: str, total: int):
    """The progress display of one phase of ``learner`` (a meta-learner of one seed or of a
    population). The run's name leads every line: a log of several runs at once stays readable."""
    key = getattr(learner.sequence, "key", None)
    run = f"{learner.algorithm.name}{'' if key is None else f' seq{key}'} {seeds}"
    return progress_bar(f"{run} {desc}", total, learner.progress)


def evaluation_stops(eval_every: int, episodes: int) -> list[int]:
    """The fine-tuning episode counts after which the greedy policy is evaluated: every
    ``eval_every`` episodes and at the end."""
    return [*range(eval_every, episodes, eval_every), episodes]


def evaluations_file_name(name: str) -> str:
    """The file beside the fine-tuning checkpoint ``<name>.pt`` that holds its evaluations."""
    return f"{name}_evals.pt"


def saved_evaluations(workdir: Path | None, name: str) -> dict | None:
    """The evaluations the fine-tuning ``name`` (``meta_test``, ``transfer_test``, a protocol's
    :attr:`~c3f.protocols.Protocol.test_phase`) saved under ``workdir`` so far (its backup if the
    file cannot be used): a :class:`MetaLearner`'s ``{"eval_at", "eval_returns_all",
    "eval_params"}``, a :class:`~c3f.meta.PopulationMetaLearner`'s ``{"seeds", "eval_at",
    "members"}``. None without a workdir, before the first evaluation, or when the evaluations are
    gone (even if the checkpoint is there: resuming that fine-tuning refuses, see
    :func:`fine_tune_files`).

    Raises:
        CheckpointError: neither the file nor its backup can be read.
    """
    if workdir is None:
        return None
    return load_checkpoint(workdir / "checkpoints" / evaluations_file_name(name))


def fine_tune_files(stack: contextlib.ExitStack, path: Path | None, name: str) -> tuple[Path, Path, Any]:
    """The fine-tuning checkpoint ``path`` (None: one in a temporary directory that ``stack``
    removes), the file of its evaluations (:func:`evaluations_file_name` beside it) and the evaluations saved
    there so far (None: none yet).

    Raises:
        CheckpointError: the checkpoint exists but its evaluations are gone. The run's checkpoint
            holds only its latest parameters, so those of the earlier evaluations cannot be made
            again.
    """
    if path is None:
        path = Path(stack.enter_context(tempfile.TemporaryDirectory())) / f"{name}.pt"
    evals_path = path.with_name(evaluations_file_name(name))
    evals = load_checkpoint(evals_path)
    if evals is None and (path.exists() or backup_path(path).exists()):
        raise CheckpointError(
            f"{evals_path} is missing but the fine-tuning checkpoint {path} exists: the "
            f"evaluations so far are lost; delete {path} (and {backup_path(path)}) to "
            "fine-tune afresh"
        )
    return path, evals_path, evals


def check_evaluated_start(evals_path: Path, evaluated: Mapping, start: TensorDictBase) -> None:
    """Refuses saved evaluations whose first one (episode 0) was of other parameters than this
    fine-tuning's ``start``: they belong to another fine-tuning (e.g. of a changed protocol, whose
    checkpoint was deleted but not its evaluations), and would be reported as this one's. A
    tolerance, not bit equality: a start recomputed with another thread count may differ in the
    last bits."""
    saved = TensorDict(dict(evaluated))
    keys = sorted(start.keys(True, True), key=str)
    same = sorted(saved.keys(True, True), key=str) == keys and all(
        torch.allclose(saved.get(k), start.get(k).detach(), rtol=1e-4, atol=1e-6) for k in keys
    )
    if not same:
        raise CheckpointError(
            f"{evals_path} holds the evaluations of a fine-tuning from other parameters than this "
            f"one's start; delete it with the fine-tuning checkpoint beside it (and its .prev files) "
            "to fine-tune afresh"
        )


def _mean_params(params: Sequence[TensorDictBase]) -> TensorDict:
    keys = list(params[0].keys(True, True))
    return TensorDict(
        {k: torch.stack([p.get(k).detach() for p in params]).mean(0) for k in keys}, batch_size=[]
    )


@dataclass
class FineTuneResult:
    """The outcome of fine-tuning on the meta-testing task (:meth:`MetaLearner.fine_tune`).

    Attributes:
        params: the final parameters.
        episode_returns: the undiscounted return of every fine-tuning episode (epsilon-greedy).
        episode_metrics: per episode, as :attr:`~c3f.meta.RunResult.episode_metrics`.
        eval_at: the episode counts at which the greedy policy was evaluated (0: the start).
        eval_returns: the mean greedy return there.
        eval_returns_all: every greedy return there (one per evaluation episode).
        eval_params: the parameters evaluated there (e.g. to draw the policy after episode 50).
    """

    params: TensorDict
    episode_returns: list[float]
    episode_metrics: list[dict[str, float]]
    eval_at: list[int]
    eval_returns: list[float]
    eval_returns_all: list[list[float]]
    eval_params: list[TensorDict]


@dataclass
class MetaResult:
    """The outcome of :meth:`MetaLearner.run`.

    Attributes:
        meta_params: the meta policy ``theta_m`` after the meta-update.
        train_results: the :class:`~c3f.meta.RunResult` of every meta-training sub-task.
        meta_test: the fine-tuning of ``theta_m`` on the meta-testing task.
    """

    meta_params: TensorDict
    train_results: list[RunResult]
    meta_test: FineTuneResult


@dataclass
class TransferResult:
    """The outcome of :meth:`MetaLearner.sequential_transfer`.

    Attributes:
        train_results: the runs on the meta-training tasks, in turn (each starts from the last).
        test: the fine-tuning of the last run's parameters on the meta-testing task.
    """

    train_results: list[RunResult]
    test: FineTuneResult


class MetaLearner:
    """Meta-training, meta-update and meta-testing of an algorithm (C3F: DCG) over a task sequence.

    **Common initialisation.** Every meta-training run starts from one random ``theta_0`` (built
    by ``algorithm`` under the seed ``(seed, INIT)``), as MAML's tasks all adapt from one ``theta_m``:
    runs from different random inits could not be averaged (their hidden units are arbitrarily
    permuted relative to each other), runs from one init can.

    **Initial meta policy.** The paper integrates the trained sub-task policies into the meta
    policy but an initial ``theta_m`` for eqs. (4)-(5) must be chosen: here it is the element-wise
    mean of the sub-task parameters ``theta_i`` (all sub-tasks of a sequence share the network
    shape). MAML / first-order MAML then take ``meta_updates`` steps of eq. (5) from it. Reptile
    starts where the sub-task runs started, their common init ``theta_0``, and takes
    ``meta_updates`` steps of ``theta_m + beta * mean_i(theta_i - theta_m)`` (the same trained
    ``theta_i`` each time: k steps leave ``(1 - beta)**k`` of the way from ``theta_0`` to the mean;
    beta 1 gives the mean, with one task that task's parameters). Its rates are interpolation
    factors, not MAML's step sizes: at MAML's small rates Reptile stays near the untrained
    ``theta_0``. The ``mean`` ablation is the mean itself.

    **MAML batches.** Per meta-update step and sub-task, ``support_batch_episodes +
    query_batch_episodes`` distinct episodes are drawn from that sub-task's replay buffer (torch
    global RNG, seeded from ``(seed, meta-update)``) and split into a support and a query batch
    (disjoint). The losses are the algorithm's (e.g. :class:`~c3f.objectives.DCGLoss`), built by
    ``algorithm.build`` on the first meta-training task's env. What each loss bootstraps from is
    ``meta_targets``: ``"self"`` (default), the parameters it is evaluated at, without gradient (the
    TD target moves with every step, a semi-gradient); ``"sub-task"``, sub-task ``i``'s trained
    network ``theta_i``, frozen (``MetaTask.target_params``): each sub-task's loss then regresses
    onto values its own run learned (with double Q, as DCG trains, the next greedy action is
    still chosen by the parameters evaluated; only its value comes from ``theta_i``, and no
    gradient reaches either). On the skirmish battles steps of the first kind diverge at rates
    where those of the second lower both kinds of TD loss on the meta-training replays
    (``docs/skirmish/fig6_2s3z_m1000/``).

    **multitask (ablation).** Joint training, no meta-update: one network is trained on all
    meta-training sub-tasks at once (:class:`~c3f.meta.SubTaskTrainer` given the task list:
    episodes alternate between the sub-tasks, one shared replay buffer) for the same total budget,
    ``len(train_tasks) * meta_train_episodes`` episodes; its parameters are the meta policy.

    **Meta-testing** fine-tunes ``theta_m`` with a :class:`~c3f.meta.SubTaskTrainer` of
    ``fine_tune_algorithm`` on the test task in chunks of ``eval_every`` episodes (resuming from the
    same checkpoint, which gives the same parameters as one uninterrupted run) and evaluates the
    greedy policy (``ExplorationType.DETERMINISTIC``) for ``eval_episodes`` episodes on fresh envs
    with fixed seeds before the first episode, after every chunk and at the end. The sequential
    transfer baseline is fine-tuned the same way, with the same seed.

    Args:
        sequence: the task sequence (``train_tasks``, ``test_task``).
        algorithm: the :class:`~c3f.algorithms.Algorithm` (C3F: :class:`~c3f.algorithms.DCG`).

    Keyword Args:
        trainer: the :class:`~c3f.meta.TrainerConfig` of every training run (default ``TrainerConfig()``).
        mode: ``"maml"``, ``"fomaml"``, ``"reptile"``, ``"multitask"`` or ``"mean"``.
        rates: the :class:`~c3f.meta.MetaRates`; groups it does not name get the algorithm's
            :meth:`~c3f.algorithms.Algorithm.default_group_rates` (DCG: payoff ``0.8 * beta``).
        meta_train_episodes: episodes per meta-training sub-task (paper: 200).
        meta_test_episodes: fine-tuning episodes on the test task (paper: 150).
        meta_updates: meta-update steps (default 1).
        support_batch_episodes, query_batch_episodes: MAML batch sizes in episodes (default: the
            trainer's ``batch_episodes``).
        inner_steps: MAML inner steps of eq. (4) (default 1).
        meta_targets: what the MAML losses bootstrap from: ``"self"`` (default) or ``"sub-task"``
            (see "MAML batches" above).
        max_grad_norm: MAML's gradient-norm clip of every inner gradient and every task's query
            gradient (default 10.0, the trainer's ``grad_clip`` default; None: plain, unclipped
            MAML, see :func:`~c3f.meta.maml_meta_gradient`).
        eval_every: episodes between greedy evaluations of the meta-test (default 10).
        eval_episodes: greedy episodes per evaluation (default 5).
        fine_tune_algorithm: the algorithm of the meta-test fine-tuning, for C3F and the baseline
            alike (default: ``algorithm``); e.g. ``algorithm.replace(eps_start=0.3)``, so that
            fine-tuning does not restart exploration from scratch. It must build the same
            parameters (:meth:`~c3f.algorithms.Algorithm.compatible`).
        seed: the run's seed (every phase derives its seed from it).
        workdir: where checkpoints and logs go (None: neither; meta-testing and parallel
            meta-training then go through a temporary directory). A rerun with the same ``workdir``
            resumes the sub-task runs; checkpoints are keyed by phase and task index only
            (``checkpoints/meta_train_<i>.pt``, ``meta_train_joint.pt``, ``meta_test.pt``,
            ``transfer_train_<i>.pt``, ``transfer_test.pt``; the greedy evaluations of the
            fine-tuning runs in ``meta_test_evals.pt`` / ``transfer_test_evals.pt``, with the
            parameters evaluated), so use a fresh ``workdir`` per
            configuration (a finished checkpoint is loaded, not retrained). CSV logs go to
            ``logs/<phase>/scalars/<name>.csv`` (torchrl ``CSVLogger``'s layout), one file per
            series, which a rerun replaces rather than appends to.
        checkpoint_every: episodes between checkpoints of each sub-task run.
        workers: worker processes for the independent meta-training runs (default 1: in this
            process, one after another). The results are the same either way: every run is seeded
            on its own and writes its final checkpoint, from which this process loads it. Each
            worker uses this process's torch thread count.
        progress: the progress of each phase (episodes; return, epsilon and loss of the last
            episode). None (default): a tqdm bar when stderr is a terminal, else about ten plain
            lines per phase (:func:`c3f.console.progress_bar`); True: a tqdm bar; False: nothing.
        wandb: also log every phase's per-episode returns to torchrl's ``WandbLogger`` in offline
            mode (no account, no network; files under ``workdir/wandb`` or ``./wandb``), one wandb
            run for :meth:`run` and one for :meth:`sequential_transfer`.

    Raises:
        ValueError: an unknown mode, bad rates, an empty task sequence, non-positive episode counts,
            batch sizes or workers, tasks whose observation / action / team sizes differ, or a
            ``fine_tune_algorithm`` with other parameters.
    """

    def __init__(
        self,
        sequence: Any,
        algorithm: Algorithm,
        *,
        trainer: TrainerConfig | None = None,
        mode: MetaMode | str = "maml",
        rates: MetaRates,
        meta_train_episodes: int,
        meta_test_episodes: int,
        meta_updates: int = 1,
        support_batch_episodes: int | None = None,
        query_batch_episodes: int | None = None,
        inner_steps: int = 1,
        meta_targets: str = "self",
        max_grad_norm: float | None = 10.0,
        eval_every: int = 10,
        eval_episodes: int = 5,
        fine_tune_algorithm: Algorithm | None = None,
        seed: int = 0,
        workdir: str | os.PathLike | None = None,
        checkpoint_every: int = 10,
        workers: int = 1,
        progress: bool | None = None,
        wandb: bool = False,
    ) -> None:
        self.mode = MetaMode(mode)
        if not isinstance(rates, MetaRates):
            raise ValueError(f"rates={rates!r}; expected a MetaRates")
        train_tasks = tuple(getattr(sequence, "train_tasks", ()) or ())
        if not train_tasks:
            raise ValueError(f"sequence.train_tasks={train_tasks!r}; expected at least one task")
        if getattr(sequence, "test_task", None) is None:
            raise ValueError("sequence.test_task=None; expected a task")
        if not isinstance(algorithm, Algorithm):
            raise ValueError(f"algorithm={algorithm!r}; expected a c3f.algorithms.Algorithm")
        trainer = TrainerConfig() if trainer is None else trainer
        if not isinstance(trainer, TrainerConfig):
            raise ValueError(f"trainer={trainer!r}; expected a TrainerConfig or None")
        fine_tune_algorithm = algorithm if fine_tune_algorithm is None else fine_tune_algorithm
        if not isinstance(fine_tune_algorithm, Algorithm):
            raise ValueError(f"fine_tune_algorithm={fine_tune_algorithm!r}; expected an Algorithm or None")
        if not algorithm.compatible(fine_tune_algorithm):
            raise ValueError(
                f"fine_tune_algorithm={fine_tune_algorithm!r}; expected one with the parameters of "
                f"algorithm={algorithm!r} (the same {algorithm.network_fields}): the fine-tuned "
                "network loads the meta policy"
            )
        if progress is not None and not isinstance(progress, bool):
            raise ValueError(f"progress={progress!r}; expected None, True or False")
        if not isinstance(wandb, bool):
            raise ValueError(f"wandb={wandb!r}; expected a bool")
        self.sequence, self.algorithm, self.trainer, self.rates = sequence, algorithm, trainer, rates
        self.fine_tune_algorithm = fine_tune_algorithm
        self.train_tasks, self.test_task = train_tasks, sequence.test_task
        self.meta_train_episodes = positive_int("meta_train_episodes", meta_train_episodes)
        self.meta_test_episodes = positive_int("meta_test_episodes", meta_test_episodes)
        self.meta_updates = positive_int("meta_updates", meta_updates)
        self.support_batch_episodes = _optional_positive("support_batch_episodes", support_batch_episodes)
        self.query_batch_episodes = _optional_positive("query_batch_episodes", query_batch_episodes)
        self.inner_steps = positive_int("inner_steps", inner_steps)
        self.meta_targets = _check_meta_targets("meta_targets", meta_targets)
        if max_grad_norm is not None and not (is_real(max_grad_norm) and max_grad_norm > 0):
            raise ValueError(f"max_grad_norm={max_grad_norm!r}; expected None or a finite float > 0")
        self.max_grad_norm = max_grad_norm
        self.eval_every = positive_int("eval_every", eval_every)
        self.eval_episodes = positive_int("eval_episodes", eval_episodes)
        if not (is_int(seed) and seed >= 0):
            raise ValueError(f"seed={seed!r}; expected an int >= 0")
        self.seed = int(seed)
        self.checkpoint_every = positive_int("checkpoint_every", checkpoint_every)
        self.workers = positive_int("workers", workers)
        self.progress, self.wandb = progress, wandb
        self.workdir = None if workdir is None else Path(workdir)
        self._check_sizes()
        self._wandb_logger: Any = None

    # -- helpers ----------------------------------------------------------------------------------
    def _check_sizes(self) -> None:
        sizes = {}
        for i, task in enumerate((*self.train_tasks, self.test_task)):
            env = _make_env(task)
            sizes[i] = env_sizes(env)[:3]
            env.close()
        first = sizes[0]
        for i, s in sizes.items():
            if s != first:
                what = "the meta-testing task" if i == len(self.train_tasks) else f"train_tasks[{i}]"
                raise ValueError(
                    f"{what} has (observation size, actions, team size)={s}; train_tasks[0] has {first}: "
                    "every task of a sequence needs the same network shape"
                )

    def _path(self, name: str) -> Path | None:
        return checkpoint_file(self.workdir, name)

    def _bar(self, desc: str, total: int):
        return phase_progress(self, f"seed{self.seed}", desc, total)

    def _start_wandb(self, protocol: str) -> None:
        if not self.wandb:
            return
        os.environ.setdefault("WANDB_SILENT", "true")
        from torchrl.record.loggers.wandb import WandbLogger

        family, key = getattr(self.sequence, "family", "tasks"), getattr(self.sequence, "key", "")
        self._wandb_logger = WandbLogger(
            exp_name=f"{protocol}-{family}-{key}-seed{self.seed}",
            offline=True,
            save_dir=str(self.workdir if self.workdir is not None else Path.cwd()),
            project="c3f",
        )

    def _finish_wandb(self) -> None:
        if self._wandb_logger is not None:
            self._wandb_logger.experiment.finish()
            self._wandb_logger = None

    def _log(
        self, phase: str, name: str, values: Sequence[float], steps: Sequence[int] | None = None
    ) -> None:
        steps = range(len(values)) if steps is None else steps
        if self._wandb_logger is not None:
            for step, value in zip(steps, values, strict=True):
                self._wandb_logger.log_scalar(f"{phase}/{name}", float(value), step=int(step))
        if self.workdir is None:
            return
        # Every call logs a whole series (a run's episodes, a fine-tuning's evaluations, a
        # meta-update's distances), and a rerun or resume logs it again: the series replaces its
        # file (written whole, then renamed), so the logs hold one copy. The layout and lines are
        # those of torchrl's CSVLogger: logs/<phase>/scalars/<name>.csv, "step,value".
        path = self.workdir / "logs" / phase / "scalars" / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(
            "".join(f"{int(step)},{float(value)}\n" for step, value in zip(steps, values, strict=True))
        )
        os.replace(tmp, path)

    def _log_run(self, phase: str, prefix: str, result: RunResult) -> None:
        """Per episode: return, epsilon and the learning metrics (loss, TD error, Q-value, gradient
        norm; NaN before learning starts)."""
        for key in ("return", "epsilon", "loss", "td_error_abs", "q_value", "grad_norm"):
            self._log(phase, prefix + key, [m[key] for m in result.episode_metrics])

    def _trainer_kwargs(
        self, task: Any, episodes: int, seed: int, path: Path | None, init=None, algorithm=None
    ) -> dict[str, Any]:
        return {
            "task_or_env_factory": task,
            "algorithm": self.algorithm if algorithm is None else algorithm,
            "config": self.trainer,
            "episodes": episodes,
            "seed": seed,
            "checkpoint_path": path,
            "checkpoint_every": self.checkpoint_every,
            "init_params": init,
        }

    def _train(self, desc: str, **kwargs: Any) -> RunResult:
        """One :class:`SubTaskTrainer` run (or its resumption) under a progress bar."""
        with self._bar(desc, kwargs["episodes"]) as bar:
            result = SubTaskTrainer(**kwargs, on_episode=_progress_callback(bar)).run()
            bar.update(len(result.episode_metrics) - bar.n)  # a finished run loaded, not trained
            return result

    # -- phase 1 ----------------------------------------------------------------------------------
    def initial_params(self, scratch: bool = False) -> TensorDict:
        """``theta_0``, the random init every meta-training run starts from (fixed by the seed);
        with ``scratch``, another random init of the same seed (a from-scratch run's start)."""
        with _seeded(derive_seed(self.seed, _SCRATCH if scratch else _INIT)):
            env = _make_env(self.train_tasks[0])
            params = self.algorithm.build(env).get_params()
            env.close()
        return params

    def transfer_initial_params(self) -> TensorDict:
        """The random init the sequential-transfer baseline's first run starts from (its own,
        seeded ``(seed, TRANSFER, 0)``; not :meth:`initial_params`), e.g. to measure how far
        :meth:`sequential_transfer` moved its network."""
        return SubTaskTrainer(**self._transfer_kwargs(0, init=None, checkpoint=False)).initial_params()

    def _transfer_kwargs(
        self, i: int, init: TensorDictBase | None, checkpoint: bool = True
    ) -> dict[str, Any]:
        """The :class:`SubTaskTrainer` arguments of sequential transfer's run on training task ``i``
        (without ``checkpoint``: no checkpoint file, and no folder made for one)."""
        return self._trainer_kwargs(
            self.train_tasks[i],
            self.meta_train_episodes,
            derive_seed(self.seed, _TRANSFER, i),
            self._path(f"transfer_train_{i}") if checkpoint else None,
            init=init,
        )

    def meta_train(self, joint: bool | None = None) -> list[RunResult]:
        """The sub-task policies: one independent run of ``meta_train_episodes`` per
        meta-training sub-task from :meth:`initial_params` (in ``workers`` processes if more than
        one); for ``joint`` (default: ``mode == "multitask"``) one joint run on all of them (a
        one-element list). Reruns with the same ``workdir`` load the finished runs."""
        init = self.initial_params()
        if self.mode is MetaMode.MULTITASK if joint is None else joint:
            tasks = list(self.train_tasks)
            kwargs = self._trainer_kwargs(
                tasks,
                self.meta_train_episodes * len(tasks),
                derive_seed(self.seed, _JOINT),
                self._path("meta_train_joint"),
                init,
            )
            result = self._train(f"meta-train jointly on {len(tasks)} tasks", **kwargs)
            self._log_run("meta_train", "joint/", result)
            return [result]
        with contextlib.ExitStack() as stack:
            jobs = []
            for i, task in enumerate(self.train_tasks):
                path = self._path(f"meta_train_{i}")
                if path is None and self.workers > 1:
                    path = Path(stack.enter_context(tempfile.TemporaryDirectory())) / f"meta_train_{i}.pt"
                seed = derive_seed(self.seed, _META_TRAIN, i)
                jobs.append(self._trainer_kwargs(task, self.meta_train_episodes, seed, path, init))
            if self.workers > 1 and len(jobs) > 1:
                self._train_in_workers(jobs)
            results = []
            for i, kwargs in enumerate(jobs):
                # After the workers, each run resumes from its final checkpoint: loaded, not retrained.
                result = self._train(
                    f"meta-train {i + 1}/{len(jobs)} {_task_name(kwargs['task_or_env_factory'])}", **kwargs
                )
                self._log_run("meta_train", f"task{i}/", result)
                results.append(result)
        return results

    def _train_in_workers(self, jobs: list[dict[str, Any]]) -> None:
        context = multiprocessing.get_context("spawn")  # no fork of a process with torch threads
        threads = torch.get_num_threads()
        workers = min(self.workers, len(jobs))
        with (
            self._bar(f"meta-train {len(jobs)} tasks in {workers} workers", len(jobs)) as bar,
            ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool,
        ):
            futures = [pool.submit(_train_in_worker, kwargs, threads) for kwargs in jobs]
            for future in as_completed(futures):
                future.result()  # a worker's exception surfaces here, as soon as it happens
                bar.update(1)

    # -- phase 2 ----------------------------------------------------------------------------------
    def meta_update(
        self,
        results: Sequence[RunResult],
        mode: MetaMode | str | None = None,
        rates: MetaRates | None = None,
        targets: str | None = None,
    ) -> TensorDict:
        """The meta policy ``theta_m``: the sub-tasks' mean, then ``meta_updates`` meta steps of
        ``mode`` (default: the learner's; Reptile's steps start from the runs' common init
        ``theta_0`` instead, see below) with ``rates`` and MAML losses bootstrapped from
        ``targets`` (``"self"`` or ``"sub-task"``; defaults: the learner's ``rates`` and
        ``meta_targets``). How far the steps moved ``theta_m`` from the mean (L2, per parameter
        group and ``all``) is shown on the progress line and, when ``mode``, ``rates`` and
        ``targets`` are all left to the learner (None, or the learner's mode), logged under
        ``meta_update/moved_from_mean/<group>``: other settings, even equal ones passed
        explicitly, are a question asked of the runs (e.g. which rates to choose, or an ablation's
        mode), not part of the run's record.

        Reptile's outer step moves the point the sub-tasks were trained from towards them:
        ``theta_0 + beta * mean_i(theta_i - theta_0)``, so beta 1 gives their mean and a small beta
        stays near the untrained ``theta_0``. (Taken from the mean, the step would be zero whatever
        beta: Reptile would be the ``"mean"`` ablation under another name.) For Reptile the logged
        ``moved_from_mean`` is its result's distance from the mean, which shrinks as beta grows."""
        mode = self.mode if mode is None else MetaMode(mode)
        if len(results) == 0:
            raise ValueError("results is empty; expected the RunResult of at least one sub-task")
        own_settings = mode is self.mode and rates is None and targets is None
        rates = self.rates if rates is None else rates
        if not isinstance(rates, MetaRates):
            raise ValueError(f"rates is a {type(rates).__name__}; expected a MetaRates or None")
        targets = self.meta_targets if targets is None else _check_meta_targets("targets", targets)
        task_params = [r.params for r in results]
        theta = mean = _mean_params(task_params)
        if mode is MetaMode.REPTILE:
            theta = self.initial_params()
        with _seeded(derive_seed(self.seed, _META_UPDATE)):
            loss = self.algorithm.build(_make_env(self.train_tasks[0])).loss
        groups = parameter_group_map(loss, theta)
        rates = rates.with_defaults(self.algorithm.default_group_rates(rates.beta))
        n_support, n_query = self.check_meta_batches(mode)
        with (
            _seeded(derive_seed(self.seed, _META_UPDATE, 1)),
            self._bar(f"meta-update ({mode.value})", self.meta_updates) as bar,
        ):
            for _ in range(self.meta_updates):
                tasks = None
                if mode.uses_meta_gradient:
                    tasks = [
                        self._support_query(
                            r, i, n_support, n_query, r.params if targets == "sub-task" else None
                        )
                        for i, r in enumerate(results)
                    ]
                theta = meta_step(
                    mode,
                    theta,
                    rates,
                    groups,
                    loss=loss,
                    tasks=tasks,
                    task_params=task_params,
                    inner_steps=self.inner_steps,
                    max_grad_norm=self.max_grad_norm,
                )
                moved = distance_by_group(theta, mean, groups)
                bar.set_postfix({"moved_from_mean": f"{moved['all']:.3g}"}, refresh=False)
                bar.update(1)
        if own_settings:
            for group, value in moved.items():
                self._log("meta_update", f"moved_from_mean/{group}", [value])
        return theta

    def check_meta_batches(self, mode: MetaMode | str | None = None) -> tuple[int, int]:
        """The support and query batch sizes of the meta-update of ``mode`` (default: the
        learner's), after checking that a meta-training run's replay holds that many distinct
        episodes. Protocols call it before meta-training, so that a bad size fails at once."""
        mode = self.mode if mode is None else MetaMode(mode)
        n_support = self.support_batch_episodes or self.trainer.batch_episodes
        n_query = self.query_batch_episodes or self.trainer.batch_episodes
        held = min(self.meta_train_episodes, self.trainer.buffer_episodes)
        if mode.uses_meta_gradient and n_support + n_query > held:
            raise ValueError(
                f"support_batch_episodes + query_batch_episodes={n_support + n_query} (None: "
                f"trainer.batch_episodes={self.trainer.batch_episodes}); expected at most the "
                f"{held} episodes a meta-training run's replay holds, min(meta_train_episodes="
                f"{self.meta_train_episodes}, trainer.buffer_episodes={self.trainer.buffer_episodes}), "
                f"for mode={mode.value!r}"
            )
        return n_support, n_query

    @staticmethod
    def _support_query(
        result: RunResult, i: int, n_support: int, n_query: int, target_params: TensorDictBase | None
    ) -> MetaTask:
        buffer = result.replay_buffer
        if n_support + n_query > len(buffer):
            raise ValueError(
                f"support_batch_episodes + query_batch_episodes={n_support + n_query}; sub-task {i}'s "
                f"replay buffer holds {len(buffer)} episodes"
            )
        # Distinct episodes, [S + Q, T], drawn as the buffer's sampler draws (torch global RNG).
        batch = buffer[torch.randperm(len(buffer))[: n_support + n_query]]
        return MetaTask(batch[:n_support], batch[n_support:], target_params)

    # -- phase 3 ----------------------------------------------------------------------------------
    @property
    def eval_seeds(self) -> list[int]:
        """The env seeds of the greedy evaluation episodes (:meth:`evaluate`), e.g. to roll reference
        policies out on the same worlds."""
        return [episode_seed(derive_seed(self.seed, _EVAL), j) for j in range(self.eval_episodes)]

    def evaluate(self, params: TensorDictBase, task: Any | None = None) -> list[float]:
        """Greedy returns of ``params`` on ``eval_episodes`` fresh envs of ``task`` (default: the test task).

        The env of episode ``j`` is seeded ``episode_seed(derive_seed(seed, EVAL), j)``: every call
        sees the same episodes. The caller's torch global RNG is left unchanged.
        """
        task = self.test_task if task is None else task
        returns = []
        seeds = self.eval_seeds
        with _seeded(derive_seed(self.seed, _EVAL)):
            env = _make_env(task)
            limit = episode_limit(env, task)
            parts = self.algorithm.build(env)
            parts.load_params(params, target=False)
            env = parts.acting_env(env, limit)
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                for env_seed in seeds:
                    env.set_seed(env_seed, static_seed=True)
                    rollout = env.rollout(limit, parts.policy, break_when_any_done=True)
                    returns.append(float(rollout["next", "reward"].sum()))
            env.close()
        return returns

    def fine_tune(self, init: TensorDictBase, name: str) -> FineTuneResult:
        """Fine-tunes ``init`` on the test task with ``fine_tune_algorithm`` (checkpoints
        ``<name>.pt`` and ``<name>_evals.pt``; the same seed for every protocol), evaluating the
        greedy policy before the first episode and every ``eval_every`` episodes."""
        seed = derive_seed(self.seed, _TEST)  # the same for C3F and the transfer baseline
        stops = evaluation_stops(self.eval_every, self.meta_test_episodes)
        with contextlib.ExitStack() as stack:
            # The evaluations so far, saved after each one: a rerun or a resumed run skips them.
            path, evals_path, evals = fine_tune_files(stack, self._path(name), name)
            if evals is None:
                evals = {"eval_at": [], "eval_returns_all": [], "eval_params": []}
            if not evals["eval_at"]:
                self._record_eval(evals, 0, init, evals_path)
            check_evaluated_start(evals_path, evals["eval_params"][0], init)
            desc = f"{name.replace('_', '-')} {_task_name(self.test_task)}"
            bar = stack.enter_context(self._bar(desc, stops[-1]))
            result = None
            for stop in stops:
                if stop in evals["eval_at"]:
                    continue
                kwargs = self._trainer_kwargs(
                    self.test_task, stop, seed, path, init, self.fine_tune_algorithm
                )
                result = SubTaskTrainer(**kwargs, on_episode=_progress_callback(bar)).run()
                self._record_eval(evals, stop, result.params, evals_path)
                bar.set_postfix_str(
                    f"greedy return {np.mean(evals['eval_returns_all'][-1]):.2f}", refresh=False
                )
            if result is None:  # every stop was evaluated before: load the finished run
                kwargs = self._trainer_kwargs(
                    self.test_task, stops[-1], seed, path, init, self.fine_tune_algorithm
                )
                result = SubTaskTrainer(**kwargs).run()
        eval_at, eval_returns = list(evals["eval_at"]), [list(r) for r in evals["eval_returns_all"]]
        self._log_run(name, "", result)
        self._log(name, "eval_return", [float(np.mean(r)) for r in eval_returns], eval_at)
        return FineTuneResult(
            params=result.params,
            episode_returns=result.episode_returns,
            episode_metrics=result.episode_metrics,
            eval_at=eval_at,
            eval_returns=[float(np.mean(r)) for r in eval_returns],
            eval_returns_all=eval_returns,
            eval_params=[TensorDict(p) for p in evals["eval_params"]],
        )

    def _record_eval(self, evals: dict, episode: int, params: TensorDictBase, path: Path) -> None:
        """Evaluates ``params`` after ``episode`` fine-tuning episodes and saves all evaluations."""
        evals["eval_at"].append(episode)
        evals["eval_returns_all"].append(self.evaluate(params))
        evals["eval_params"].append(params.detach().clone().to_dict())
        save_checkpoint(evals, path)

    def meta_test(self, meta_params: TensorDictBase) -> FineTuneResult:
        """Fine-tunes ``meta_params`` on the test task for ``meta_test_episodes``.

        Returns:
            The :class:`FineTuneResult` (``eval_at[0] == 0``: ``meta_params`` before fine-tuning).
        """
        return self.fine_tune(meta_params, META_TEST)

    # -- baseline and the whole protocol ----------------------------------------------------------
    def sequential_transfer(self) -> TransferResult:
        """The baseline: the algorithm trained on the meta-training tasks in turn (each run's final
        parameters initialise the next), then fine-tuned on the test task like :meth:`meta_test`.

        The first run starts from its own random init (seeded by ``(seed, TRANSFER, 0)``), as a
        plain DCG run does; the fine-tuning uses the same seed and ``fine_tune_algorithm`` as C3F's.

        Returns:
            The :class:`TransferResult`.
        """
        self._start_wandb("transfer")
        try:
            results, init = [], None
            for i, task in enumerate(self.train_tasks):
                kwargs = self._transfer_kwargs(i, init)
                result = self._train(f"transfer {i + 1}/{len(self.train_tasks)} {_task_name(task)}", **kwargs)
                self._log_run("transfer_train", f"task{i}/", result)
                results.append(result)
                init = result.params
            return TransferResult(results, self.fine_tune(init, TRANSFER_TEST))
        finally:
            self._finish_wandb()

    def run(self) -> MetaResult:
        """Meta-training, meta-update and meta-testing."""
        self.check_meta_batches()
        self._start_wandb(f"c3f-{self.mode.value}")
        try:
            results = self.meta_train()
            meta_params = self.meta_update(results)
            return MetaResult(meta_params, results, self.meta_test(meta_params))
        finally:
            self._finish_wandb()
