"""The meta-learner's phases for a population of seeds: S protocol runs as one batched run.

:class:`PopulationMetaLearner` is :class:`~c3f.meta.MetaLearner` for seeds ``[s_1, ..., s_S]``:
every phase that trains (meta-training, the joint run of the multitask ablation, the transfer
chain, meta-test fine-tuning) is one :class:`~c3f.meta.PopulationTrainer` run of the S members,
each member seeded as the phase seeds it in a :class:`~c3f.meta.MetaLearner` of that seed
(``derive_seed(s, phase, task)``), and every per-member step -- the initial parameters, the C3F
meta-update (MAML eqs. 4-5 on that member's own sub-task runs and replays), the greedy evaluations
-- is the member's own :class:`~c3f.meta.MetaLearner` of seed ``s``.

A member's results depend on its own seed only (not on the other members, nor on S); they are
not those of ``MetaLearner(seed=s)``, whose runs draw exploration and replay batches from the
torch global RNG where a population member draws from its own generator (see
:mod:`c3f.meta.population`): the same learner, another random stream.

Checkpoints: one per phase for the whole population, under ``workdir/checkpoints/`` with the
names :class:`~c3f.meta.MetaLearner` uses, and each member's CSV logs under
``workdir/seed<s>/logs/``; a rerun with the same ``workdir`` and seeds resumes (another seed list
is refused by the checkpoints).

Examples:
    >>> from c3f.algorithms import DCG, DCGConfig
    >>> from c3f.envs import task_sequence
    >>> from c3f.meta import MetaRates, TrainerConfig
    >>> population = PopulationMetaLearner(
    ...     task_sequence("matrix", "climbing"), DCG(DCGConfig(hidden_size=8)), seeds=[0, 1],
    ...     trainer=TrainerConfig(batch_episodes=2, buffer_episodes=8), mode="reptile",
    ...     rates=MetaRates(alpha=0.1, beta=1.0), meta_train_episodes=3, meta_test_episodes=2,
    ...     eval_every=1, eval_episodes=1)
    >>> results = population.run()
    >>> len(results), results[1].meta_test.eval_at
    (2, [0, 1, 2])
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from c3f._checks import check, is_int
from c3f.checkpoint import CheckpointError, save_checkpoint
from c3f.meta.learner import (
    _JOINT,
    _META_TRAIN,
    _TEST,
    _TRANSFER,
    META_TEST,
    TRANSFER_TEST,
    FineTuneResult,
    MetaLearner,
    MetaResult,
    TransferResult,
    _task_name,
    check_evaluated_start,
    checkpoint_file,
    evaluation_stops,
    fine_tune_files,
    phase_progress,
)
from c3f.meta.maml import MetaMode
from c3f.meta.population import PopulationTrainer
from c3f.meta.training import RunResult, derive_seed

__all__ = ["PopulationMetaLearner"]

# MetaLearner settings a population does not take: its own (seeds, workdir) or per process.
_NOT_PER_POPULATION = {
    "seed": "seeds, one per member",
    "workers": "nothing: the members train together in this process",
    "wandb": "nothing: each member logs CSV under workdir/seed<s>/logs",
}


def _stack(params: Sequence[TensorDictBase]) -> TensorDict:
    return torch.stack([p.detach().clone() for p in params]).contiguous()


class PopulationMetaLearner:
    """:class:`~c3f.meta.MetaLearner`'s phases for the seeds ``seeds``, trained as one population.

    Every phase method returns one result per member, in the order of ``seeds``, of the type the
    :class:`~c3f.meta.MetaLearner` method of the same name returns (``meta_train``: each member's
    list of sub-task runs). The protocols run on it with
    :meth:`c3f.protocols.Protocol.run_population`.

    Args:
        sequence, algorithm: as :class:`~c3f.meta.MetaLearner`'s.

    Keyword Args:
        seeds: the members' seeds, distinct ints >= 0 (S = ``len(seeds)``).
        workdir: the population's checkpoints and the members' logs (None: neither; fine-tuning
            then goes through a temporary directory).
        progress: as :class:`~c3f.meta.MetaLearner`'s (one display per phase for the population).
        **settings: every other keyword of :class:`~c3f.meta.MetaLearner` (budgets, rates, the
            trainer config, evaluation, ``fine_tune_algorithm``, ``checkpoint_every``), the same
            for every member; not ``seed``, ``workers`` or ``wandb``.

    Raises:
        ValueError: bad seeds, a setting a population does not take, or what
            :class:`~c3f.meta.MetaLearner` refuses.
    """

    def __init__(
        self,
        sequence: Any,
        algorithm: Any,
        *,
        seeds: Sequence[int],
        workdir: str | os.PathLike | None = None,
        progress: bool | None = None,
        **settings: Any,
    ) -> None:
        seeds_ok = isinstance(seeds, (list, tuple)) and len(seeds) >= 1
        seeds_ok = seeds_ok and all(is_int(s) and s >= 0 for s in seeds) and len(set(seeds)) == len(seeds)
        check("seeds", seeds, seeds_ok, "a non-empty list of distinct ints >= 0, one per member")
        for name, instead in _NOT_PER_POPULATION.items():
            if name in settings:
                raise ValueError(
                    f"{name}={settings[name]!r}: a PopulationMetaLearner does not take it; expected {instead}"
                )
        if progress is not None and not isinstance(progress, bool):
            raise ValueError(f"progress={progress!r}; expected None, True or False")
        if not getattr(algorithm, "supports_population", True):
            raise ValueError(
                f"algorithm={algorithm.name!r} cannot be trained as a population (its acting or learning "
                "keeps per-run state beside the parameters); expected an algorithm with "
                "supports_population, or one MetaLearner per seed"
            )
        self.seeds = [int(s) for s in seeds]
        self.workdir = None if workdir is None else Path(workdir)
        self.progress = progress
        # Member s is the MetaLearner of seed s: its seeds, meta-update, evaluations and CSV logs.
        self.members = [
            MetaLearner(
                sequence,
                algorithm,
                seed=s,
                workdir=None if self.workdir is None else self.workdir / f"seed{s}",
                progress=False,
                **settings,
            )
            for s in self.seeds
        ]
        first = self.members[0]
        self.sequence, self.algorithm, self.mode = first.sequence, first.algorithm, first.mode
        self.train_tasks, self.test_task = first.train_tasks, first.test_task

    # -- helpers ----------------------------------------------------------------------------------
    def _path(self, name: str) -> Path | None:
        return checkpoint_file(self.workdir, name)

    def _bar(self, desc: str, total: int):
        return phase_progress(self, f"seeds{self.seeds}", desc, total)

    def _trainer(
        self,
        tasks: Any,
        episodes: int,
        seeds: list[int],
        path: Path | None,
        init: TensorDictBase | None,
        algorithm: Any = None,
    ) -> PopulationTrainer:
        first = self.members[0]
        return PopulationTrainer(
            tasks,
            first.algorithm if algorithm is None else algorithm,
            first.trainer,
            episodes=episodes,
            seeds=seeds,
            checkpoint_path=path,
            checkpoint_every=first.checkpoint_every,
            init_params=init,
        )

    def _train(self, desc: str, *args: Any, **kwargs: Any) -> list[RunResult]:
        """One :class:`PopulationTrainer` run (or its resumption) under a progress display of
        every member's episodes."""
        trainer = self._trainer(*args, **kwargs)
        with self._bar(desc, trainer.episodes * trainer.members) as bar:
            return self._run_shown(trainer, bar)

    @staticmethod
    def _run_shown(trainer: PopulationTrainer, bar: Any) -> list[RunResult]:
        """``trainer.run()``, moving ``bar`` to the member-episodes done."""
        trainer.on_episode = lambda member, episode, row: bar.update(1)
        results = trainer.run()
        bar.update(trainer.episodes * trainer.members - bar.n)  # a finished run loaded, not trained
        return results

    def _log_runs(self, phase: str, prefix: str, results: Sequence[RunResult]) -> None:
        for member, result in zip(self.members, results, strict=True):
            member._log_run(phase, prefix, result)

    # -- phase 1 ----------------------------------------------------------------------------------
    def initial_params(self, scratch: bool = False) -> list[TensorDict]:
        """Each member's :meth:`~c3f.meta.MetaLearner.initial_params`."""
        return [member.initial_params(scratch) for member in self.members]

    def meta_train(self, joint: bool | None = None) -> list[list[RunResult]]:
        """Each member's sub-task runs (``[member][task]``): one population run per meta-training
        sub-task, every member from its own ``theta_0``; for ``joint`` (default: ``mode ==
        "multitask"``) one joint population run on all sub-tasks (a one-element list per member)."""
        inits = _stack(self.initial_params())
        first = self.members[0]
        if self.mode is MetaMode.MULTITASK if joint is None else joint:
            tasks = list(self.train_tasks)
            results = self._train(
                f"meta-train jointly on {len(tasks)} tasks",
                tasks,
                first.meta_train_episodes * len(tasks),
                [derive_seed(s, _JOINT) for s in self.seeds],
                self._path("meta_train_joint"),
                inits,
            )
            self._log_runs("meta_train", "joint/", results)
            return [[result] for result in results]
        per_task = self._sub_task_runs("meta-train", "meta_train", _META_TRAIN, inits, chain=False)
        return [list(runs) for runs in zip(*per_task, strict=True)]

    def _sub_task_runs(
        self, label: str, phase: str, phase_id: int, init: TensorDictBase | None, *, chain: bool
    ) -> list[list[RunResult]]:
        """One population run per meta-training sub-task, in order (``[task][member]``), checkpoint
        ``<phase>_<i>.pt``: each from ``init``, or (``chain``) from the previous run's parameters."""
        first, per_task = self.members[0], []
        for i, task in enumerate(self.train_tasks):
            results = self._train(
                f"{label} {i + 1}/{len(self.train_tasks)} {_task_name(task)}",
                task,
                first.meta_train_episodes,
                [derive_seed(s, phase_id, i) for s in self.seeds],
                self._path(f"{phase}_{i}"),
                init,
            )
            self._log_runs(phase, f"task{i}/", results)
            per_task.append(results)
            if chain:
                init = _stack([r.params for r in results])
        return per_task

    # -- phase 2 ----------------------------------------------------------------------------------
    def meta_update(
        self, results: Sequence[Sequence[RunResult]], mode: MetaMode | str | None = None
    ) -> list[TensorDict]:
        """Each member's meta policy: its own :meth:`~c3f.meta.MetaLearner.meta_update` of its own
        sub-task runs (``results[member]``, as :meth:`meta_train` returns them)."""
        check(
            "results",
            results,
            len(results) == len(self.members),
            f"one list of runs per member ({len(self.members)})",
        )
        return [member.meta_update(runs, mode) for member, runs in zip(self.members, results, strict=True)]

    def check_meta_batches(self, mode: MetaMode | str | None = None) -> tuple[int, int]:
        """:meth:`~c3f.meta.MetaLearner.check_meta_batches` (the same for every member)."""
        return self.members[0].check_meta_batches(mode)

    # -- phase 3 ----------------------------------------------------------------------------------
    def fine_tune(self, inits: Sequence[TensorDictBase], name: str) -> list[FineTuneResult]:
        """Fine-tunes member ``s`` from ``inits[s]`` on the test task, as
        :meth:`~c3f.meta.MetaLearner.fine_tune` does for one seed: chunks of ``eval_every``
        episodes of one population run, each member's greedy policy evaluated by its own
        :meth:`~c3f.meta.MetaLearner.evaluate` before the first and after every chunk
        (checkpoints ``<name>.pt`` and ``<name>_evals.pt``)."""
        members, first = self.members, self.members[0]
        check("inits", inits, len(inits) == len(members), f"one parameter set per member ({len(members)})")
        seeds = [derive_seed(s, _TEST) for s in self.seeds]
        stops = evaluation_stops(first.eval_every, first.meta_test_episodes)
        init = _stack(inits)
        with contextlib.ExitStack() as stack:
            path, evals_path, evals = fine_tune_files(stack, self._path(name), name)
            if evals is None:
                evals = {
                    "seeds": self.seeds,
                    "eval_at": [],
                    "members": [{"eval_returns_all": [], "eval_params": []} for _ in members],
                }
            if evals.get("seeds") != self.seeds:
                raise CheckpointError(
                    f"{evals_path} holds the evaluations of seeds={evals.get('seeds')}; this population has {self.seeds}"
                )
            if not evals["eval_at"]:
                self._record_evals(evals, 0, list(inits), evals_path)
            for member_evals, member_init in zip(evals["members"], inits, strict=True):
                check_evaluated_start(evals_path, member_evals["eval_params"][0], member_init)
            bar = stack.enter_context(self._bar(name.replace("_", "-"), stops[-1] * len(members)))
            results = None
            for stop in stops:
                if stop in evals["eval_at"]:
                    continue
                trainer = self._trainer(self.test_task, stop, seeds, path, init, first.fine_tune_algorithm)
                results = self._run_shown(trainer, bar)
                self._record_evals(evals, stop, [r.params for r in results], evals_path)
            if results is None:  # every stop was evaluated before: load the finished run
                results = self._trainer(
                    self.test_task, stops[-1], seeds, path, init, first.fine_tune_algorithm
                ).run()
        self._log_runs(name, "", results)
        out = []
        for member, result, member_evals in zip(members, results, evals["members"], strict=True):
            returns_all = [list(r) for r in member_evals["eval_returns_all"]]
            eval_returns = [float(np.mean(r)) for r in returns_all]
            member._log(name, "eval_return", eval_returns, evals["eval_at"])
            out.append(
                FineTuneResult(
                    params=result.params,
                    episode_returns=result.episode_returns,
                    episode_metrics=result.episode_metrics,
                    eval_at=list(evals["eval_at"]),
                    eval_returns=eval_returns,
                    eval_returns_all=returns_all,
                    eval_params=[TensorDict(p) for p in member_evals["eval_params"]],
                )
            )
        return out

    def _record_evals(self, evals: dict, episode: int, params: list[TensorDictBase], path: Path) -> None:
        """Evaluates every member's ``params`` after ``episode`` fine-tuning episodes and saves all
        evaluations so far."""
        evals["eval_at"].append(episode)
        for member, member_params, member_evals in zip(self.members, params, evals["members"], strict=True):
            member_evals["eval_returns_all"].append(member.evaluate(member_params))
            member_evals["eval_params"].append(member_params.detach().clone().to_dict())
        save_checkpoint(evals, path)

    def meta_test(self, meta_params: Sequence[TensorDictBase]) -> list[FineTuneResult]:
        """Fine-tunes each member's meta policy on the test task (:meth:`fine_tune`, ``meta_test``)."""
        return self.fine_tune(meta_params, META_TEST)

    # -- baseline and the whole protocol ----------------------------------------------------------
    def sequential_transfer(self) -> list[TransferResult]:
        """Each member's :meth:`~c3f.meta.MetaLearner.sequential_transfer`: the chain of
        meta-training tasks (the first run from each member's own random init), then fine-tuning."""
        per_task = self._sub_task_runs("transfer", "transfer_train", _TRANSFER, None, chain=True)
        tests = self.fine_tune([r.params for r in per_task[-1]], TRANSFER_TEST)
        return [TransferResult([runs[s] for runs in per_task], test) for s, test in enumerate(tests)]

    def run(self) -> list[MetaResult]:
        """Meta-training, each member's meta-update and meta-testing."""
        self.check_meta_batches()
        results = self.meta_train()
        meta_params = self.meta_update(results)
        tests = self.meta_test(meta_params)
        return [MetaResult(*member) for member in zip(meta_params, results, tests, strict=True)]
