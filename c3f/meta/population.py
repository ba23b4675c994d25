"""Population training: S independent runs of one algorithm on one sub-task, in one process.

Each member is the learner a :class:`~c3f.meta.SubTaskTrainer` run is -- its own parameters,
optimiser state, target network, replay, epsilon schedule and random stream -- and the population
shares only the machinery:

* acting: one batched env of ``S * k`` worlds (member ``s`` owns worlds ``s * k ... s * k + k - 1``,
  seeded ``episode_seed(seeds[s], e) + i`` as that member's own run would seed them) and one
  :class:`~c3f.modules.PopulationPolicy` call per step, the members' value networks vmapped over
  their stacked parameters;
* learning: the members' parameters and optimiser state stacked ``[S, ...]`` in one optimiser (the
  optimisers are elementwise, so one step over the stack is S separate steps), one backward pass
  through the sum of the members' losses (member ``s``'s loss depends on slice ``s`` only, so
  slice ``s`` of the gradient is its own run's gradient), per-member gradient clipping and target
  updates.

Why not ``vmap(grad(loss))``: on this 2-core CPU it measured 0.24 s per member-update against
0.12 s for the summed loss (S = 10, DCG at width 64, [16, 100] batches of navigation task I):
``torch.func.grad`` alone costs more than autograd here, and under vmap the GRU steps through the
sequence instead of one fused ``torch.gru`` call. The losses are vmap-safe
(``c3f._checks.values_checkable``); the tests check that vmap gives the same gradients.

A member's results depend only on its own seed, not on the other members or on S: parameter init
(``torch.manual_seed(derive_seed(seed, 0))`` then ``algorithm.build``), exploration and replay
sampling (one ``torch.Generator`` seeded ``derive_seed(seed, 1)``) and env seeds all come from it.
The streams are not those of a :class:`~c3f.meta.SubTaskTrainer` run of the same seed (that one
draws from the torch global RNG), so a member is the same *learner* as a separate run, checked
update by update (``tests/meta/test_population.py``), not the same trajectory. "Depends only on
its own seed" holds to float rounding: a population of another S computes the same values with
other batch shapes (vmapped or not, stacked optimiser steps), whose last bits may differ, which
changes an action only where the greedy choice is an exact tie -- e.g. the matrix games, where
both agents see the same observation and max-plus meets symmetric joint maxima.

Examples:
    >>> from c3f.algorithms import DCG, DCGConfig
    >>> from c3f.envs import make_task
    >>> trainer = PopulationTrainer(make_task("matrix", "climbing"), DCG(DCGConfig(hidden_size=8)),
    ...                             TrainerConfig(batch_episodes=2), episodes=4, seeds=[0, 1, 2])
    >>> results = trainer.run()
    >>> len(results), len(results[0].episode_returns), len(results[2].replay_buffer)
    (3, 4, 4)
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from c3f._checks import check, is_int
from c3f.algorithms.common import Algorithm, Components
from c3f.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from c3f.envs.conventions import env_sizes, seed_worlds
from c3f.meta.training import (
    RunResult,
    TrainerConfig,
    check_run_arguments,
    derive_seed,
    episode_collector,
    episode_seed,
    load_replay_state,
    make_target_updater,
    make_task_envs,
    replay_buffer,
    replay_item,
    replay_state,
    run_fingerprint,
    task_list,
    trim_padding,
)
from c3f.modules.population import PopulationPolicy
from c3f.stopping import StopRequested, requested_signal, stop_requested

__all__ = ["PopulationTrainer"]

POPULATION_CHECKPOINT_VERSION = 1
_INIT_STREAM, _RUN_STREAM = 0, 1  # derive_seed(seed, stream): a member's parameter init / its run
_LOSS_KEYS = ("loss", "td_error_abs", "q_value")


def _stack(tds: Sequence[TensorDictBase]) -> TensorDict:
    return torch.stack([td.detach().clone() for td in tds]).contiguous()


class PopulationTrainer:
    """S training runs of ``algorithm`` on one task, one per seed, as one batched run.

    Per poll of ``k = episodes_per_poll`` episodes per member starting at episode ``e``: every
    member's ``k`` worlds are seeded as its own :class:`~c3f.meta.SubTaskTrainer` run's would be,
    one TorchRL ``Collector`` yields the ``S * k`` whole episodes, member ``s`` stores its own ``k``
    in its replay and anneals its epsilon by its own steps; once each replay holds
    ``batch_episodes``, ``k * updates_per_episode`` gradient steps, each on one batch per member
    from that member's replay. Targets, clipping and metrics are per member, as in a separate run.

    Args:
        task_or_env_factory: a :class:`c3f.envs.Task` or a picklable env factory following c3f's
            env conventions, called as ``factory(batch_size=[S * k])``; its env must seed its worlds
            one by one (:func:`c3f.envs.conventions.seed_worlds`). Or a list of them: joint training
            as :class:`~c3f.meta.SubTaskTrainer` does it (poll ``p`` on task ``p % len(tasks)``, one
            replay per member, padded to the longest task's limit).
        algorithm: any value-based :class:`~c3f.algorithms.Algorithm` of :mod:`c3f.algorithms`.
        config: the :class:`~c3f.meta.TrainerConfig` of every member.

    Keyword Args:
        episodes: training episodes of every member (a multiple of ``episodes_per_poll``).
        seeds: the members' seeds, distinct ints >= 0; S = ``len(seeds)``.
        checkpoint_path: one checkpoint of the whole population (None: none); resumed if present.
        checkpoint_every: episodes (per member) between checkpoints.
        init_params: None (each member's own random init), one parameter TensorDict for every
            member, or a TensorDict stacked ``[S]`` (member ``s`` starts from ``init_params[s]``, e.g.
            its meta policy).
        episode_limit: the episode bound ``T`` (default: the task's).
        on_episode: called as ``on_episode(member, episode, metrics)`` after every episode.

    Raises:
        ValueError: naming the offending argument (S < 1, repeated or negative seeds, init
            parameters of another shape, ...).
    """

    def __init__(
        self,
        task_or_env_factory: Callable[..., EnvBase],
        algorithm: Algorithm,
        config: TrainerConfig | None = None,
        *,
        episodes: int,
        seeds: Sequence[int],
        checkpoint_path: str | os.PathLike | None = None,
        checkpoint_every: int = 10,
        init_params: TensorDictBase | Mapping | None = None,
        episode_limit: int | None = None,
        on_episode: Callable[[int, int, dict[str, float]], None] | None = None,
    ) -> None:
        tasks, factories = task_list(task_or_env_factory)
        check("algorithm", algorithm, isinstance(algorithm, Algorithm), "a c3f.algorithms.Algorithm")
        if not algorithm.supports_population:
            raise ValueError(
                f"algorithm={algorithm.name!r} cannot be trained as a population (its acting or learning "
                "keeps per-run state beside the parameters); expected an algorithm with "
                "supports_population, or one SubTaskTrainer per seed"
            )
        config = TrainerConfig() if config is None else config
        check("config", config, isinstance(config, TrainerConfig), "a TrainerConfig or None")
        seeds_ok = isinstance(seeds, (list, tuple)) and len(seeds) >= 1
        seeds_ok = seeds_ok and all(is_int(s) and s >= 0 for s in seeds) and len(set(seeds)) == len(seeds)
        check("seeds", seeds, seeds_ok, "a non-empty list of distinct ints >= 0, one per member (S >= 1)")
        check_run_arguments(config, episodes, checkpoint_every, episode_limit, init_params)
        check("on_episode", on_episode, on_episode is None or callable(on_episode), "None or a callable")
        if isinstance(init_params, Mapping) and not isinstance(init_params, TensorDictBase):
            init_params = TensorDict(dict(init_params))
        if init_params is not None and init_params.batch_dims not in (0, 1):
            raise ValueError(
                f"init_params has batch size {tuple(init_params.shape)}; expected [] (one set for every "
                f"member) or [{len(seeds)}] (one per member)"
            )
        if init_params is not None and init_params.batch_dims == 1 and init_params.shape[0] != len(seeds):
            raise ValueError(
                f"init_params is stacked for {init_params.shape[0]} members; expected {len(seeds)} (len(seeds))"
            )
        self.tasks, self._factories = tasks, factories
        self.algorithm, self.config = algorithm, config
        self.episodes, self.seeds = int(episodes), [int(s) for s in seeds]
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.checkpoint_every = int(checkpoint_every)
        self.init_params, self.episode_limit, self.on_episode = init_params, episode_limit, on_episode
        self.fingerprint = run_fingerprint(
            tasks, algorithm, config, tuple(self.seeds), episode_limit, init_params
        )

    @property
    def members(self) -> int:
        """S."""
        return len(self.seeds)

    # -- the members' state -------------------------------------------------------------------------
    def _build(self, env: EnvBase) -> tuple[Components, list[TensorDict]]:
        """The template components (architecture, loss, acting env) and each member's initial
        parameters (from its own seed, or ``init_params``)."""
        inits = []
        for seed in self.seeds:
            torch.manual_seed(derive_seed(seed, _INIT_STREAM))
            inits.append(self.algorithm.build(env).get_params())
        template = self.algorithm.build(env)
        if self.init_params is not None:
            given = self.init_params
            for s in range(self.members):
                inits[s].update_(given[s] if given.batch_dims == 1 else given)
        return template, inits

    def _validate(self, state: Any, path: Path) -> None:
        version = state.get("version") if isinstance(state, dict) else None
        if version != POPULATION_CHECKPOINT_VERSION or state.get("kind") != "population":
            raise CheckpointError(
                f"{path} is no population checkpoint of format version {POPULATION_CHECKPOINT_VERSION} "
                f"(kind={state.get('kind') if isinstance(state, dict) else None!r}, version={version!r})"
            )
        if state["seeds"] != self.seeds:
            raise CheckpointError(
                f"the checkpoint at {path} has seeds={state['seeds']}; this run has {self.seeds}"
            )
        if state.get("run") != self.fingerprint:
            raise CheckpointError(
                f"{path} belongs to another run (fingerprint {state.get('run')!r}; this run's is "
                f"{self.fingerprint!r}: its task, algorithm, trainer settings or initial parameters differ)"
            )

    # -- the run ------------------------------------------------------------------------------------
    def run(self) -> list[RunResult]:
        """Trains (or resumes and finishes) every member; one :class:`~c3f.meta.RunResult` per seed.
        The torch global RNG is left as it was."""
        outer = torch.random.get_rng_state()
        try:
            return self._run()
        finally:
            torch.random.set_rng_state(outer)

    def _run(self) -> list[RunResult]:
        cfg, S, k = self.config, self.members, self.config.episodes_per_poll
        envs, limits = make_task_envs(self.tasks, self._factories, S * k, cfg, self.episode_limit)
        template, inits = self._build(envs[0])
        make_target_updater(template.loss, cfg)  # the template's own targets are unused; torchrl wants one
        self.learner = learner = _StackedLearner(template, inits, cfg)
        generators = [torch.Generator().manual_seed(derive_seed(s, _RUN_STREAM)) for s in self.seeds]
        buffers = [replay_buffer(cfg, g) for g in generators]
        n_actions = env_sizes(envs[0]).n_actions
        policy = PopulationPolicy(template.policy, template.loss, learner.params, generators, k, n_actions)
        exploration = template.exploration
        if exploration is not None:
            eps_init, eps_end = float(exploration.eps_init), float(exploration.eps_end)
            eps_rate = (eps_init - eps_end) / exploration.annealing_num_steps
            policy.epsilon.fill_(eps_init)
        # Before the restore: building a collector runs the policy once (drawing from the generators).
        collectors = [
            episode_collector(template, env, limit, S * k, policy=policy)
            for env, limit in zip(envs, limits, strict=True)
        ]
        pad_to = max(limits)
        start, metrics = 0, [[] for _ in range(S)]
        state = (
            None if self.checkpoint_path is None else load_checkpoint(self.checkpoint_path, self._validate)
        )
        if state is not None:
            if state["episode"] > self.episodes:
                raise ValueError(
                    f"the checkpoint at {self.checkpoint_path} is at episode {state['episode']}; "
                    f"expected at most episodes={self.episodes}"
                )
            start = int(state["episode"])
            learner.load_state(state["learner"])
            policy.epsilon.copy_(state["epsilon"])
            for buffer, buffer_state in zip(buffers, state["replay_buffers"], strict=True):
                load_replay_state(buffer, buffer_state)
            for g, g_state in zip(generators, state["generators"], strict=True):
                g.set_state(g_state)
            metrics = [[dict(m) for m in rows] for rows in state["episode_metrics"]]
        gamma = self.algorithm.config.gamma
        try:
            batches = [iter(collector) for collector in collectors]
            for first in range(start, self.episodes, k):
                tic = time.perf_counter()
                task = (first // k) % len(collectors)  # joint training: poll p on task p % len(tasks)
                collector = collectors[task]
                collector.reset()  # drop what a world finished beyond its poll (see SubTaskTrainer)
                seed_worlds(collector.env, [episode_seed(s, first) + i for s in self.seeds for i in range(k)])
                data = next(batches[task])  # [S * k, T]
                lengths = data.get(("collector", "mask")).sum(-1).tolist()
                if max(lengths) > limits[task]:
                    raise RuntimeError(
                        f"an episode of {max(lengths)} steps exceeds episode_limit={limits[task]}"
                    )
                epsilon = policy.epsilon.tolist()
                rows = [[] for _ in range(S)]
                for w, length in enumerate(lengths):
                    s = w // k
                    episode = data[w, :length]
                    row = {
                        "return": float(episode["next", "reward"].sum()),
                        "length": float(length),
                        "epsilon": epsilon[s],
                    }
                    if len(collectors) > 1:
                        row["task"] = float(task)
                    rows[s].append(row)
                    buffers[s].extend(replay_item(episode, template, cfg, gamma, pad_to).unsqueeze(0))
                if exploration is not None:
                    frames = torch.tensor(lengths, dtype=torch.float64).view(S, k).sum(-1)
                    policy.epsilon.copy_((policy.epsilon - frames * eps_rate).clamp(min=eps_end))
                learned = learner.learn(buffers, cfg.updates_per_episode * k)
                learner.count_episodes(first, k)
                seconds = (time.perf_counter() - tic) / (S * k)
                for s in range(S):
                    for row in rows[s]:
                        row.update(learned[s], time_s=seconds)
                    metrics[s].extend(rows[s])
                done = first + k
                stop = stop_requested()
                if self.checkpoint_path is not None and (
                    done // self.checkpoint_every > first // self.checkpoint_every
                    or done == self.episodes
                    or stop
                ):
                    save_checkpoint(
                        {
                            "version": POPULATION_CHECKPOINT_VERSION,
                            "kind": "population",
                            "run": self.fingerprint,
                            "seeds": self.seeds,
                            "episode": done,
                            "learner": learner.state(),
                            "epsilon": policy.epsilon.clone(),
                            "replay_buffers": [replay_state(b) for b in buffers],
                            "generators": [g.get_state() for g in generators],
                            "episode_metrics": metrics,
                        },
                        self.checkpoint_path,
                    )
                if stop:
                    where = (
                        "no checkpoint_path: the progress is lost"
                        if self.checkpoint_path is None
                        else f"checkpoint {self.checkpoint_path}; run it again to resume"
                    )
                    raise StopRequested(
                        f"stopped after episode {done} of {self.episodes} ({where})", requested_signal()
                    )
                if self.on_episode is not None:
                    for s in range(S):
                        for i, row in enumerate(rows[s]):
                            self.on_episode(s, first + i, row)
        finally:
            for collector in collectors:
                collector.shutdown()
        return [
            RunResult(
                params=learner.member_params(s),
                episode_returns=[m["return"] for m in metrics[s]],
                episode_metrics=metrics[s],
                replay_buffer=buffers[s],
            )
            for s in range(S)
        ]


class _StackedLearner:
    """The members' parameters, target parameters and optimiser state, stacked ``[S, ...]``, and
    their gradient steps (see the module docstring for why this equals S separate learners)."""

    def __init__(self, template: Components, inits: list[TensorDict], config: TrainerConfig) -> None:
        self.loss, self.config = template.loss, config
        self.params = _stack(inits)
        self._leaves = [leaf.requires_grad_() for leaf in self.params.values(True, True)]
        self.has_target = bool(
            getattr(template.loss, "delay_value", False)
        )  # (not target_params: torchrl warns)
        self.target = _stack(inits) if self.has_target else None
        # Same optimiser class and settings as a separate run's (c3f.algorithms.make_optimizer).
        self.optimizer = type(template.optimizer)(self._leaves, **template.optimizer.defaults)

    def member_params(self, s: int) -> TensorDict:
        return self.params[s].detach().clone()

    def state(self) -> dict:
        return {
            "params": self.params.detach().clone().to_dict(),
            "target": None if self.target is None else self.target.clone().to_dict(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state(self, state: dict) -> None:
        with torch.no_grad():
            self.params.update_(TensorDict(state["params"], batch_size=self.params.shape))
            if self.target is not None:
                self.target.update_(TensorDict(state["target"], batch_size=self.target.shape))
        self.optimizer.load_state_dict(state["optimizer"])

    def count_episodes(self, first: int, k: int) -> None:
        """Hard targets: the copy every ``target_update_episodes`` episodes (torchrl's
        ``HardUpdate`` as the separate run schedules it)."""
        cfg = self.config
        if self.has_target and cfg.target_update == "hard":
            every = cfg.target_update_episodes
            if (first + k) // every > first // every:
                with torch.no_grad():
                    self.target.update_(self.params.detach())

    def learn(self, buffers: list, updates: int) -> list[dict[str, float]]:
        """``updates`` gradient steps of every member; each member's means of the loss, TD error,
        Q-value and (pre-clip) gradient norm over them."""
        keys = (*_LOSS_KEYS, "grad_norm")
        S = len(buffers)
        if len(buffers[0]) < self.config.batch_episodes:
            return [dict.fromkeys(keys, float("nan")) for _ in range(S)]
        sums = torch.zeros(S, len(keys), dtype=torch.float64)
        for _ in range(updates):
            sums += self.step([trim_padding(buffer.sample()) for buffer in buffers])
        return [dict(zip(keys, (sums[s] / updates).tolist(), strict=True)) for s in range(S)]

    def step(self, batches: list[TensorDictBase]) -> torch.Tensor:
        """One gradient step of every member on its batch; ``[S, 4]``: loss, TD error, Q-value,
        gradient norm (before clipping)."""
        cfg, S = self.config, len(batches)
        target = self.target
        outs = []
        for s, batch in enumerate(batches):
            outs.append(
                self.loss.functional_loss(batch, self.params[s], None if target is None else target[s])
            )
        self.optimizer.zero_grad()
        torch.stack([out["loss"] for out in outs]).sum().backward()
        with torch.no_grad():
            # a parameter no loss reached (e.g. DCG's payoffs with one robot) has no gradient
            grads = [leaf.grad for leaf in self._leaves if leaf.grad is not None]
            norms = torch.stack([g.reshape(S, -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
            # clip_grad_norm_'s rule, member by member
            scale = (cfg.grad_clip / (norms + 1e-6)).clamp(max=1.0)
            for g in grads:
                g.mul_(scale.view(S, *[1] * (g.ndim - 1)))
        self.optimizer.step()
        if target is not None and cfg.target_update == "polyak":
            with torch.no_grad():
                target.apply_(lambda t, p: t.lerp_(p, cfg.polyak_tau), self.params.detach())
        metrics = torch.tensor(
            [[float(out[key].detach()) for key in _LOSS_KEYS] for out in outs], dtype=torch.float64
        )
        return torch.cat([metrics, norms.double().unsqueeze(1)], 1)
