"""One DCG training run on one sub-task: the building block of meta-training, meta-testing
fine-tuning and the sequential-transfer baseline.

* :class:`DCGConfig`: the DCG hyper-parameters (defaults: the reference's, ``dcg.md`` section 3).
* :class:`DCGMethod`: the "policy + loss + target updater factory" of an algorithm:
  :meth:`DCGMethod.build` returns the :class:`Components` for an env.
* :class:`SubTaskTrainer`: a TorchRL loop -- ``Collector`` yielding one whole episode per iteration,
  a replay buffer of padded episodes, one gradient step per episode, hard target copies, linear
  epsilon -- with atomic, resumable checkpoints; :meth:`SubTaskTrainer.run` returns a
  :class:`RunResult`.

Determinism: the env is re-seeded before every episode with a seed derived from ``(seed, episode)``
and the torch global RNG (parameter init, exploration, replay sampling) is checkpointed, so a run
killed at any point and restarted ends with bit-identical parameters to an uninterrupted one.

Examples:
    >>> from c3f.envs import make_task
    >>> method = DCGMethod(DCGConfig(hidden_size=8, batch_episodes=2, eps_anneal_steps=10))
    >>> result = SubTaskTrainer(make_task("matrix", "climbing"), method, episodes=4, seed=0).run()
    >>> len(result.episode_returns), len(result.replay_buffer)
    (4, 4)
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase, pad
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase, StepCounter
from torchrl.objectives import HardUpdate

from c3f.envs.conventions import env_sizes, episode_limit
from c3f.meta._checks import check, is_int, is_real
from c3f.modules.actors import DCGActor
from c3f.modules.graph import CoordinationGraph
from c3f.modules.network import DCGValueNetwork
from c3f.objectives.dcg import DCGLoss

__all__ = ["Components", "DCGConfig", "DCGMethod", "RunResult", "SubTaskTrainer", "episode_seed"]

GRAPHS = ("full", "cycle", "line", "star", "empty")
CHECKPOINT_VERSION = 1

# Stored besides the loss's in_keys: the padding mask and the time-limit flag.
_EXTRA_KEYS = (("collector", "mask"), ("next", "truncated"))


@dataclass(frozen=True)
class DCGConfig:
    """DCG hyper-parameters (defaults: the reference implementation's).

    Attributes:
        hidden_size: GRU size H of the history encoder.
        rank: low-rank payoff factors K (None: full-rank payoffs).
        last_action: feed each agent's previous action (one-hot) to its encoder.
        lr: RMSprop learning rate.
        optim_alpha: RMSprop smoothing constant ``alpha``.
        optim_eps: RMSprop ``eps``.
        grad_clip: max gradient norm (``clip_grad_norm_``) per step.
        gamma: discount.
        batch_episodes: whole episodes per gradient step; learning starts once this many are stored.
        buffer_episodes: replay capacity in episodes (FIFO).
        target_update_episodes: hard copy of the online into the target parameters every this many
            collected episodes.
        eps_start, eps_end, eps_anneal_steps: linear epsilon schedule over env steps.
        reward_scale, reward_loc: the learning signal is ``reward * reward_scale + reward_loc``
            (as torchrl's ``RewardScaling``), applied to the rewards stored for the loss; the
            recorded returns stay the env's. Where no action can end an episode early (fixed-length
            episodes; not so with the navigation env's ``crash_on_collision``) a constant
            ``reward_loc`` does not change the optimal policy; it removes a reward offset that no
            action can change (e.g. eq. (6)'s ``R_0 / N_max`` per step), which the Q-values would
            otherwise have to learn first.
        use_adjacency: dynamic coordination graph: switch edges off with ``("agents", "adjacency")``
            in the actor's max-plus and in the loss.
        graph: coordination graph topology over the team: one of ``"full"``, ``"cycle"``, ``"line"``,
            ``"star"``, ``"empty"``.
        max_plus_iterations: message-passing iterations of max-plus.

    Raises:
        ValueError: naming the offending field and its value.

    Examples:
        >>> DCGConfig(hidden_size=8).batch_episodes
        32
        >>> DCGConfig(lr=-1.0)
        Traceback (most recent call last):
        ...
        ValueError: lr=-1.0; expected a finite float > 0
    """

    hidden_size: int = 64
    rank: int | None = None
    last_action: bool = True
    lr: float = 5e-4
    optim_alpha: float = 0.99
    optim_eps: float = 1e-5
    grad_clip: float = 10.0
    gamma: float = 0.99
    batch_episodes: int = 32
    buffer_episodes: int = 500
    target_update_episodes: int = 200
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_anneal_steps: int = 50_000
    reward_scale: float = 1.0
    reward_loc: float = 0.0
    use_adjacency: bool = False
    graph: str = "full"
    max_plus_iterations: int = 8

    def __post_init__(self) -> None:
        positive_ints = ("hidden_size", "batch_episodes", "buffer_episodes", "target_update_episodes")
        for name in (*positive_ints, "eps_anneal_steps", "max_plus_iterations"):
            value = getattr(self, name)
            check(name, value, is_int(value) and value >= 1, "an int >= 1")
        check(
            "rank",
            self.rank,
            self.rank is None or (is_int(self.rank) and self.rank >= 1),
            "None or an int >= 1",
        )
        for name in ("last_action", "use_adjacency"):
            check(name, getattr(self, name), isinstance(getattr(self, name), bool), "a bool")
        for name in ("lr", "optim_eps", "grad_clip"):
            value = getattr(self, name)
            check(name, value, is_real(value) and value > 0, "a finite float > 0")
        check(
            "reward_scale",
            self.reward_scale,
            is_real(self.reward_scale) and self.reward_scale > 0,
            "a finite float > 0",
        )
        check("reward_loc", self.reward_loc, is_real(self.reward_loc), "a finite float")
        for name in ("optim_alpha", "gamma", "eps_start", "eps_end"):
            value = getattr(self, name)
            check(name, value, is_real(value) and 0 <= value <= 1, "a float in [0, 1]")
        check("graph", self.graph, self.graph in GRAPHS, f"one of {GRAPHS}")
        if self.buffer_episodes < self.batch_episodes:
            raise ValueError(
                f"buffer_episodes={self.buffer_episodes!r}; expected >= batch_episodes={self.batch_episodes!r}"
            )


class Components(NamedTuple):
    """What :meth:`DCGMethod.build` returns: everything one training run needs besides data."""

    value_network: DCGValueNetwork
    actor: DCGActor
    loss: DCGLoss
    target_updater: HardUpdate
    optimizer: torch.optim.Optimizer

    def acting_env(self, env: EnvBase, episode_limit: int) -> EnvBase:
        """``env`` with what the actor needs (``actor.env_transforms``: InitTracker, zero recurrent
        state) and a ``StepCounter`` truncating episodes at ``episode_limit`` (a no-op where the env
        truncates there itself)."""
        return env.append_transform(self.actor.env_transforms(env_sizes(env).n_agents)).append_transform(
            StepCounter(max_steps=episode_limit)
        )


class DCGMethod:
    """The DCG algorithm as a "policy + loss + target updater factory" for the meta-learner.

    Args:
        config: the hyper-parameters.

    Examples:
        >>> from c3f.envs import make_task
        >>> env = make_task("matrix", "climbing").make_env()
        >>> parts = DCGMethod(DCGConfig(hidden_size=8)).build(env)
        >>> type(parts.loss).__name__, type(parts.optimizer).__name__
        ('DCGLoss', 'RMSprop')
    """

    def __init__(self, config: DCGConfig | None = None) -> None:
        if config is None:
            config = DCGConfig()
        if not isinstance(config, DCGConfig):
            raise ValueError(f"config is a {type(config).__name__}; expected a DCGConfig")
        self.config = config

    def __repr__(self) -> str:
        return f"DCGMethod({self.config!r})"

    def build(self, env: EnvBase) -> Components:
        """Builds fresh (randomly initialised, torch global RNG) components for ``env``.

        Sizes come from the specs: ``F`` from ``("agents", "observation")`` ``[N, F]``, ``A`` from
        the ``Categorical`` action spec, ``N`` from the agent dimension. Call
        ``components.acting_env(env, episode_limit)`` gives the env to collect with.
        """
        cfg = self.config
        obs_size, n_actions, n_agents, has_mask = env_sizes(env)
        graph = getattr(CoordinationGraph, cfg.graph)(n_agents)
        value_network = DCGValueNetwork(
            obs_size,
            n_actions,
            graph,
            hidden_size=cfg.hidden_size,
            last_action=cfg.last_action,
            rank=cfg.rank,
        )
        adjacency_key = ("agents", "adjacency") if cfg.use_adjacency else None
        actor = DCGActor(
            value_network,
            action_spec=env.full_action_spec,
            eps_init=cfg.eps_start,
            eps_end=cfg.eps_end,
            annealing_num_steps=cfg.eps_anneal_steps,
            action_mask_key=("agents", "action_mask") if has_mask else None,
            adjacency_key=adjacency_key,
            iterations=cfg.max_plus_iterations,
        )
        loss = DCGLoss(value_network, use_edge_mask=cfg.use_adjacency, iterations=cfg.max_plus_iterations)
        loss.make_value_estimator(gamma=cfg.gamma)
        # torchrl's HardUpdate copies when its counter reaches the interval and counts from 0, i.e.
        # every (interval + 1) steps: interval - 1 gives a copy every `target_update_episodes` steps.
        target_updater = HardUpdate(loss, value_network_update_interval=cfg.target_update_episodes - 1)
        optimizer = torch.optim.RMSprop(
            loss.parameters(), lr=cfg.lr, alpha=cfg.optim_alpha, eps=cfg.optim_eps
        )
        return Components(value_network, actor, loss, target_updater, optimizer)


@dataclass
class RunResult:
    """The outcome of :meth:`SubTaskTrainer.run`.

    Attributes:
        params: the final value-network parameters (shaped like ``DCGLoss.value_network_params``,
            detached copies).
        episode_returns: the undiscounted team return of every training episode.
        episode_metrics: per episode: ``return``, ``length``, ``epsilon`` (during the episode),
            ``loss``/``td_error_abs``/``q_value``/``grad_norm`` (NaN before learning starts) and
            ``time_s`` (wall time of collection + learning; after a resume only the episodes of
            the resumed process were timed by it).
        replay_buffer: the run's replay buffer of padded episodes ``[T]``.
    """

    params: TensorDict
    episode_returns: list[float]
    episode_metrics: list[dict[str, float]]
    replay_buffer: TensorDictReplayBuffer


class _SubsetSampler(RandomSampler):
    """A uniformly random subset of stored episodes (without replacement within a batch, as the
    reference samples), drawn with the torch global RNG; stateless."""

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        n = len(storage)
        if batch_size > n:
            raise RuntimeError(f"cannot sample {batch_size} episodes from {n} stored")
        return torch.randperm(n)[:batch_size], {}


def derive_seed(seed: int, *path: int) -> int:
    """A seed for a part (phase, task, episode, ...) of a run seeded ``seed``; distinct for distinct
    paths (``SeedSequence`` mixing, unlike ``seed + i``, which collides across runs).

    Examples:
        >>> derive_seed(0, 0, 1) != derive_seed(0, 1, 0)
        True
    """
    return int(np.random.SeedSequence([int(seed), *map(int, path)]).generate_state(1, dtype=np.uint32)[0])


def episode_seed(seed: int, episode: int) -> int:
    """The env seed of ``episode`` of a run seeded ``seed`` (distinct across seeds and episodes).

    Examples:
        >>> episode_seed(0, 1) != episode_seed(1, 0)
        True
    """
    return derive_seed(seed, episode)


def _plain(td: TensorDictBase) -> dict:
    return td.detach().clone().to_dict()


def atomic_save(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, fsync, then rename: a kill leaves the old file or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class SubTaskTrainer:
    """One DCG training run on one sub-task (or jointly on several), resumable from its checkpoint.

    Per episode ``e``: ``env.set_seed(episode_seed(seed, e))``, a TorchRL ``Collector``
    (``trajs_per_batch=1, traj_format="padded", reset_at_each_iter=True``) yields the whole episode,
    which is zero-padded to the episode limit ``T`` and stored as one ``[T]`` item (the keys of
    ``loss.in_keys``, ``("collector", "mask")`` and ``("next", "truncated")``); epsilon anneals by
    the episode's steps; once ``batch_episodes`` episodes are stored, one gradient step on
    ``[batch_episodes, T]`` (grad-norm clipped); the target updater steps once per episode (a hard
    copy every ``target_update_episodes`` episodes).

    Given a sequence of tasks, one network is trained on all of them (the ``multitask`` ablation of
    the meta-learner): episode ``e`` is collected on task ``e % len(tasks)`` (one ``Collector`` per
    task) into the one replay buffer, padded to the longest task's limit. The tasks must share the
    observation, action and team sizes.

    Args:
        task_or_env_factory: a :class:`c3f.envs.Task` or any picklable callable returning an env
            that follows c3f's env conventions (unbatched); or a non-empty list / tuple of them.
        method: the :class:`DCGMethod`.

    Keyword Args:
        episodes: training episodes in total (a resumed run continues up to this count).
        seed: the run's seed (parameter init, exploration, replay sampling, env seeds).
        checkpoint_path: where to write the checkpoint (None: no checkpoints). If the file exists,
            :meth:`run` resumes from it.
        checkpoint_every: episodes between checkpoints (the final episode is always saved).
        init_params: value-network parameters loaded (online and target) instead of the random
            init, e.g. the meta policy for meta-testing.
        episode_limit: the episode length bound ``T``: episodes are truncated there (torchrl's
            ``StepCounter``) and padded to it in the buffer (default: the task config's / env's
            ``max_steps`` or ``episode_limit``; 1 for the matrix games; with several tasks the
            bound of each and the padding to the largest).
        on_episode: called after every episode as ``on_episode(episode, metrics)`` (the 0-based
            episode index and its :attr:`RunResult.episode_metrics` row), e.g. to drive a progress
            bar; after a resume the first call comes for the first episode trained.

    Examples:
        >>> from c3f.envs import make_task
        >>> method = DCGMethod(DCGConfig(hidden_size=8, batch_episodes=2))
        >>> first = SubTaskTrainer(make_task("matrix", "climbing"), method, episodes=3, seed=1).run()
        >>> again = SubTaskTrainer(make_task("matrix", "climbing"), method, episodes=3, seed=1).run()
        >>> (first.params == again.params).all()
        True
    """

    def __init__(
        self,
        task_or_env_factory: Callable[[], EnvBase] | Sequence[Callable[[], EnvBase]],
        method: DCGMethod,
        *,
        episodes: int,
        seed: int,
        checkpoint_path: str | os.PathLike | None = None,
        checkpoint_every: int = 10,
        init_params: TensorDictBase | Mapping | None = None,
        episode_limit: int | None = None,
        on_episode: Callable[[int, dict[str, float]], None] | None = None,
    ) -> None:
        tasks = (
            tuple(task_or_env_factory)
            if isinstance(task_or_env_factory, (list, tuple))
            else (task_or_env_factory,)
        )
        factories = tuple(getattr(task, "make_env", task) for task in tasks)
        check(
            "task_or_env_factory",
            task_or_env_factory,
            len(tasks) > 0 and all(callable(f) for f in factories),
            "a Task or an env factory, or a non-empty list of them",
        )
        check("on_episode", on_episode, on_episode is None or callable(on_episode), "None or a callable")
        check("method", method, hasattr(method, "build") and hasattr(method, "config"), "a DCGMethod")
        check("episodes", episodes, is_int(episodes) and episodes >= 0, "an int >= 0")
        check("seed", seed, is_int(seed) and seed >= 0, "an int >= 0")
        check(
            "checkpoint_every",
            checkpoint_every,
            is_int(checkpoint_every) and checkpoint_every >= 1,
            "an int >= 1",
        )
        check(
            "episode_limit",
            episode_limit,
            episode_limit is None or (is_int(episode_limit) and episode_limit >= 1),
            "None or an int >= 1",
        )
        if init_params is not None and not isinstance(init_params, (TensorDictBase, Mapping)):
            raise ValueError(f"init_params is a {type(init_params).__name__}; expected a TensorDict or None")
        self.tasks = tasks
        self._factories = factories
        self.on_episode = on_episode
        self.method = method
        self.config: DCGConfig = method.config
        self.episodes, self.seed = int(episodes), int(seed)
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.checkpoint_every = int(checkpoint_every)
        self.init_params = init_params
        self.episode_limit = episode_limit

    # -- checkpoints ------------------------------------------------------------------------------
    def _state(self, parts: Components, buffer, episode: int, metrics: list[dict]) -> dict:
        egreedy = parts.actor.egreedy
        return {
            "version": CHECKPOINT_VERSION,
            "seed": self.seed,
            "episode": episode,
            "params": _plain(parts.loss.value_network_params.data),
            "target_params": _plain(parts.loss.target_value_network_params.data),
            "optimizer": parts.optimizer.state_dict(),
            "epsilon": egreedy.eps.detach().clone(),
            "target_updater_counter": int(parts.target_updater.counter),
            "replay_buffer": buffer.state_dict(),
            "rng_state": torch.random.get_rng_state(),
            "episode_returns": [m["return"] for m in metrics],
            "episode_metrics": [dict(m) for m in metrics],
        }

    def _restore(self, state: dict, parts: Components, buffer) -> tuple[int, list[dict]]:
        if state.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint version={state.get('version')!r}; expected {CHECKPOINT_VERSION}")
        if state["seed"] != self.seed:
            raise ValueError(
                f"the checkpoint at {self.checkpoint_path} has seed={state['seed']}; this run has {self.seed}"
            )
        if state["episode"] > self.episodes:
            # Resuming would return the later parameters as if they were those after `episodes`.
            raise ValueError(
                f"the checkpoint at {self.checkpoint_path} is at episode {state['episode']}; "
                f"expected at most episodes={self.episodes}"
            )
        loss = parts.loss
        loss.value_network_params.data.update_(TensorDict(state["params"]))
        loss.target_value_network_params.data.update_(TensorDict(state["target_params"]))
        parts.optimizer.load_state_dict(state["optimizer"])
        parts.actor.egreedy.eps.copy_(state["epsilon"])
        parts.target_updater.counter = state["target_updater_counter"]
        buffer.load_state_dict(state["replay_buffer"])
        torch.random.set_rng_state(state["rng_state"])
        return int(state["episode"]), [dict(m) for m in state["episode_metrics"]]

    # -- the run ----------------------------------------------------------------------------------
    def run(self) -> RunResult:
        """Trains (or resumes and finishes training) and returns the :class:`RunResult`.

        The torch global RNG state is restored on return, so the caller's stream is unaffected.
        """
        outer_rng = torch.random.get_rng_state()
        try:
            return self._run()
        finally:
            torch.random.set_rng_state(outer_rng)

    def _run(self) -> RunResult:
        cfg = self.config
        torch.manual_seed(self.seed)
        envs = [factory() for factory in self._factories]
        limits = []
        for i, env in enumerate(envs):
            limit = self.episode_limit or episode_limit(env, self.tasks[i])
            if limit is None:
                raise ValueError(
                    f"episode_limit=None and task {i} has no max_steps/episode_limit; pass episode_limit"
                )
            limits.append(limit)
        sizes = [env_sizes(env) for env in envs]
        if any(s != sizes[0] for s in sizes):
            raise ValueError(f"the tasks have different (F, A, N, action mask) sizes {sizes}; expected one")
        parts = self.method.build(envs[0])
        loss, actor = parts.loss, parts.actor
        if self.init_params is not None:
            init = TensorDict(self.init_params) if isinstance(self.init_params, Mapping) else self.init_params
            loss.value_network_params.data.update_(init.detach())
            loss.target_value_network_params.data.update_(init.detach())
        pad_to = max(limits)
        hidden_key = parts.value_network.encoder.hidden_key
        hidden_key = (hidden_key,) if isinstance(hidden_key, str) else tuple(hidden_key)
        recomputed = (hidden_key, ("next", *hidden_key))
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_episodes),
            sampler=_SubsetSampler(),
            batch_size=cfg.batch_episodes,
        )
        collectors = [self._collector(parts, env, limit) for env, limit in zip(envs, limits, strict=True)]
        # The RNG stream of training starts here, after whatever the construction consumed.
        torch.manual_seed(self.seed)
        start, metrics = 0, []
        if self.checkpoint_path is not None and self.checkpoint_path.exists():
            state = torch.load(self.checkpoint_path, weights_only=True)
            start, metrics = self._restore(state, parts, buffer)
        try:
            batches = [iter(collector) for collector in collectors]
            for episode in range(start, self.episodes):
                tic = time.perf_counter()
                task = episode % len(collectors)
                epsilon = float(actor.egreedy.eps)
                collectors[task].env.set_seed(episode_seed(self.seed, episode), static_seed=True)
                data = next(batches[task])[0]  # [T_e]: one whole episode
                length = data.shape[0]
                if length > limits[task]:
                    raise RuntimeError(f"an episode of {length} steps exceeds episode_limit={limits[task]}")
                actor.step(length)
                row = {
                    "return": float(data["next", "reward"].sum()),
                    "length": float(length),
                    "epsilon": epsilon,
                }
                if len(collectors) > 1:
                    row["task"] = float(task)
                # Only what the loss reads (+ mask, truncated): about half of the collected keys.
                # The recurrent states are left out too: every item starts at a reset (is_init at
                # t = 0), from which the loss's encoder recomputes them.
                item = data.select(*loss.in_keys, *_EXTRA_KEYS, strict=False).exclude(*recomputed)
                if cfg.reward_scale != 1.0 or cfg.reward_loc != 0.0:
                    reward = item.get(("next", "reward"))
                    item.set(("next", "reward"), reward * cfg.reward_scale + cfg.reward_loc)
                if length < pad_to:
                    item = pad(item, [0, pad_to - length])
                buffer.extend(item.unsqueeze(0))
                row.update(self._learn(parts, buffer))
                parts.target_updater.step()
                row["time_s"] = time.perf_counter() - tic
                metrics.append(row)
                done = episode + 1
                if self.checkpoint_path is not None and (
                    done % self.checkpoint_every == 0 or done == self.episodes
                ):
                    atomic_save(self._state(parts, buffer, done, metrics), self.checkpoint_path)
                if self.on_episode is not None:
                    self.on_episode(episode, row)
        finally:
            for collector in collectors:
                collector.shutdown()
        return RunResult(
            params=loss.value_network_params.data.detach().clone(),
            episode_returns=[m["return"] for m in metrics],
            episode_metrics=metrics,
            replay_buffer=buffer,
        )

    @staticmethod
    def _collector(parts: Components, env: EnvBase, limit: int) -> Collector:
        """A collector yielding one whole episode (at most ``limit`` steps) per iteration."""
        # The StepCounter truncates at the limit, so every episode fits one poll of `limit` frames.
        return Collector(
            parts.acting_env(env, limit),
            parts.actor,
            frames_per_batch=limit,
            total_frames=-1,
            reset_at_each_iter=True,
            trajs_per_batch=1,
            traj_format="padded",
            auto_register_policy_transforms=False,
        )

    def _learn(self, parts: Components, buffer) -> dict[str, float]:
        nan = float("nan")
        if len(buffer) < self.config.batch_episodes:
            return {"loss": nan, "td_error_abs": nan, "q_value": nan, "grad_norm": nan}
        batch = buffer.sample()  # [batch_episodes, T]
        out = parts.loss(batch)
        parts.optimizer.zero_grad()
        out["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(parts.loss.parameters(), self.config.grad_clip)
        parts.optimizer.step()
        out = out.detach()
        return {
            "loss": float(out["loss"]),
            "td_error_abs": float(out["td_error_abs"]),
            "q_value": float(out["q_value"]),
            "grad_norm": float(grad_norm),
        }
