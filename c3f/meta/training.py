"""One DCG training run on one sub-task: the building block of meta-training, meta-testing
fine-tuning and the sequential-transfer baseline.

* :class:`DCGConfig`: the DCG hyper-parameters (defaults: the reference's, ``dcg.md`` section 3).
* :class:`DCGMethod`: the "policy + loss + target updater factory" of an algorithm:
  :meth:`DCGMethod.build` returns the :class:`Components` for an env.
* :class:`SubTaskTrainer`: a TorchRL loop -- ``Collector`` yielding ``episodes_per_poll`` whole
  episodes per iteration from one batched env, a replay buffer of padded episodes,
  ``updates_per_episode`` gradient steps per episode, hard or Polyak target updates, linear
  epsilon -- with atomic, resumable checkpoints; :meth:`SubTaskTrainer.run` returns a
  :class:`RunResult`.
* :func:`greedy_returns`: the greedy policy's returns on fixed evaluation worlds.

Determinism: the env is re-seeded before every poll with a seed derived from ``(seed, episode)``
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
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase, pad
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType, StepCounter
from torchrl.objectives import HardUpdate, SoftUpdate, ValueEstimators

from c3f.envs.conventions import env_sizes
from c3f.envs.conventions import episode_limit as find_episode_limit
from c3f.meta._checks import check, is_int, is_real
from c3f.modules.actors import DCGActor
from c3f.modules.graph import CoordinationGraph
from c3f.modules.network import DCGValueNetwork
from c3f.objectives.dcg import DCGLoss

__all__ = [
    "Components",
    "DCGConfig",
    "DCGMethod",
    "RunResult",
    "SubTaskTrainer",
    "episode_collector",
    "episode_seed",
    "greedy_returns",
]

GRAPHS = ("full", "cycle", "line", "star", "empty")
OPTIMIZERS = ("rmsprop", "adam")
TARGET_UPDATES = ("hard", "polyak")
VALUE_ESTIMATORS = ("td0", "nstep", "td_lambda")
#: The key of ``Phi(s)`` for potential-based reward shaping (``DCGConfig.potential_shaping``).
POTENTIAL_KEY = "potential"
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
        state_value: DCG-S: add the state-value head V(s) on the env's global ``"state"``.
        optimizer: ``"rmsprop"`` (the reference's) or ``"adam"``.
        lr: learning rate.
        optim_alpha: RMSprop smoothing constant ``alpha`` (unused by Adam).
        optim_eps: the optimiser's ``eps``.
        grad_clip: max gradient norm (``clip_grad_norm_``) per step.
        gamma: discount.
        value_estimator: the TD target: ``"td0"`` (eq. 3), ``"nstep"`` (``n_steps``-step returns,
            :func:`~c3f.objectives.dcg.n_step_target`) or ``"td_lambda"`` (TorchRL's TD(lambda)
            with ``td_lambda``); every target bootstraps from max-plus on the target network.
        n_steps: n of the ``"nstep"`` target.
        td_lambda: lambda of the ``"td_lambda"`` target.
        batch_episodes: whole episodes per gradient step; learning starts once this many are stored.
        buffer_episodes: replay capacity in episodes (FIFO).
        episodes_per_poll: k: every poll of the collector runs k episodes at once in one batched
            env of k worlds (``factory(batch_size=[k])``); episode counts must be multiples of k.
        updates_per_episode: gradient steps per collected episode (k x this per poll).
        target_update: ``"hard"``: copy the online into the target parameters every
            ``target_update_episodes`` collected episodes; ``"polyak"``: after every gradient step,
            ``target <- (1 - polyak_tau) target + polyak_tau online`` (TorchRL's ``SoftUpdate``).
        target_update_episodes: the hard copy's interval in episodes.
        polyak_tau: the Polyak rate.
        eps_start, eps_end, eps_anneal_steps: linear epsilon schedule over env steps (of all
            worlds). Per phase: the meta-learner's ``fine_tune_method`` carries its own schedule.
        reward_scale, reward_loc: the learning signal is ``reward * reward_scale + reward_loc``
            (as torchrl's ``RewardScaling``), applied to the rewards stored for the loss; the
            recorded returns stay the env's. Where no action can end an episode early (fixed-length
            episodes; not so with the navigation env's ``crash_on_collision``) a constant
            ``reward_loc`` does not change the optimal policy; it removes a reward offset that no
            action can change (e.g. eq. (6)'s ``R_0 / N_max`` per step), which the Q-values would
            otherwise have to learn first.
        potential_shaping: k of potential-based shaping (Ng et al., 1999): the learning signal
            gains ``k * (gamma * Phi(s') - Phi(s))`` (``Phi(s') = 0`` at a termination), with
            ``Phi`` read from the env's ``"potential"`` entry (0: off). The optimal policy is kept
            and the recorded returns stay the env's. With the navigation env's potential (the
            distance part of eq. (6)'s reward) and ``k = 1 / (1 - gamma)`` the distance part of
            the signal becomes ``(Phi(s') - Phi(s)) / (1 - gamma)``: each step's progress towards
            the targets, instead of a state-dependent offset that no action changes (exactly so on
            steps without a crash: the reward counts the robots alive before the step, ``Phi(s')``
            those after it). Applied before ``reward_scale`` / ``reward_loc``.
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
    state_value: bool = False
    optimizer: str = "rmsprop"
    lr: float = 5e-4
    optim_alpha: float = 0.99
    optim_eps: float = 1e-5
    grad_clip: float = 10.0
    gamma: float = 0.99
    value_estimator: str = "td0"
    n_steps: int = 3
    td_lambda: float = 0.8
    batch_episodes: int = 32
    buffer_episodes: int = 500
    episodes_per_poll: int = 1
    updates_per_episode: int = 1
    target_update: str = "hard"
    target_update_episodes: int = 200
    polyak_tau: float = 0.005
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_anneal_steps: int = 50_000
    reward_scale: float = 1.0
    reward_loc: float = 0.0
    potential_shaping: float = 0.0
    use_adjacency: bool = False
    graph: str = "full"
    max_plus_iterations: int = 8

    def __post_init__(self) -> None:
        positive_ints = ("hidden_size", "batch_episodes", "buffer_episodes", "target_update_episodes")
        positive_ints += ("episodes_per_poll", "updates_per_episode", "n_steps")
        for name in (*positive_ints, "eps_anneal_steps", "max_plus_iterations"):
            value = getattr(self, name)
            check(name, value, is_int(value) and value >= 1, "an int >= 1")
        check(
            "rank",
            self.rank,
            self.rank is None or (is_int(self.rank) and self.rank >= 1),
            "None or an int >= 1",
        )
        for name in ("last_action", "use_adjacency", "state_value"):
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
        check(
            "potential_shaping",
            self.potential_shaping,
            is_real(self.potential_shaping) and self.potential_shaping >= 0,
            "a finite float >= 0",
        )
        check(
            "polyak_tau",
            self.polyak_tau,
            is_real(self.polyak_tau) and 0 < self.polyak_tau <= 1,
            "a float in (0, 1]",
        )
        check("optimizer", self.optimizer, self.optimizer in OPTIMIZERS, f"one of {OPTIMIZERS}")
        check(
            "target_update",
            self.target_update,
            self.target_update in TARGET_UPDATES,
            f"one of {TARGET_UPDATES}",
        )
        check(
            "value_estimator",
            self.value_estimator,
            self.value_estimator in VALUE_ESTIMATORS,
            f"one of {VALUE_ESTIMATORS}",
        )
        for name in ("optim_alpha", "gamma", "eps_start", "eps_end", "td_lambda"):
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
    target_updater: HardUpdate | SoftUpdate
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
        state_size = None
        if cfg.state_value:
            if "state" not in env.full_observation_spec:
                raise ValueError(
                    "state_value=True but the env has no global 'state' entry; expected one for DCG-S"
                )
            state_size = int(env.full_observation_spec["state"].shape[-1])
        value_network = DCGValueNetwork(
            obs_size,
            n_actions,
            graph,
            hidden_size=cfg.hidden_size,
            last_action=cfg.last_action,
            rank=cfg.rank,
            state_size=state_size,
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
        if cfg.value_estimator == "td0":
            loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        elif cfg.value_estimator == "nstep":
            loss.make_value_estimator("nstep", gamma=cfg.gamma, n_steps=cfg.n_steps)
        else:
            loss.make_value_estimator(ValueEstimators.TDLambda, gamma=cfg.gamma, lmbda=cfg.td_lambda)
        if cfg.target_update == "polyak":
            with warnings.catch_warnings():
                # torchrl warns for tau > 0.5, suspecting eps was meant; here tau is meant.
                warnings.filterwarnings("ignore", message="Found an eps value", category=UserWarning)
                target_updater = SoftUpdate(loss, tau=cfg.polyak_tau)
        else:
            # torchrl's HardUpdate copies when its counter reaches the interval and counts from 0,
            # i.e. every (interval + 1) steps: interval - 1 copies every `target_update_episodes`.
            target_updater = HardUpdate(loss, value_network_update_interval=cfg.target_update_episodes - 1)
        if cfg.optimizer == "adam":
            optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr, eps=cfg.optim_eps)
        else:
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


def episode_collector(
    parts: Components,
    env: EnvBase,
    limit: int,
    episodes: int,
    policy: TensorDictModuleBase | None = None,
    **collector_kwargs: Any,
) -> Collector:
    """A TorchRL ``Collector`` yielding ``episodes`` whole episodes (at most ``limit`` steps each)
    per iteration, one per world of the batched ``env`` (``batch_size=[episodes]``; unbatched for
    one), as ``[episodes, T_max]`` with ``("collector", "mask")``; every iteration starts from a
    reset. ``policy`` acts (default: ``parts.actor``); a replacement must still write what the
    actor writes (e.g. ``parts.actor`` followed by a module that overrides some actions)."""
    # The StepCounter truncates at the limit, so every world's episode fits one poll of `limit` steps.
    return Collector(
        parts.acting_env(env, limit),
        parts.actor if policy is None else policy,
        frames_per_batch=episodes * limit,
        total_frames=-1,
        reset_at_each_iter=True,
        trajs_per_batch=episodes,
        traj_format="padded",
        auto_register_policy_transforms=False,
        **collector_kwargs,
    )


def greedy_returns(
    method: DCGMethod,
    params: TensorDictBase | Mapping,
    task: Any,
    *,
    worlds: int,
    seed: int,
    episode_limit: int | None = None,
) -> list[float]:
    """The undiscounted returns of the greedy policy (max-plus, no exploration) with ``params``
    on ``worlds`` fixed evaluation worlds: one batched env ``task.make_env(batch_size=[worlds])``
    seeded ``seed`` (world ``i`` gets ``seed + i``), one episode each. Deterministic; the torch
    global RNG is left as it was.

    Examples:
        >>> from c3f.envs import make_task
        >>> method = DCGMethod(DCGConfig(hidden_size=8))
        >>> task = make_task("navigation", "1x1")
        >>> env = task.make_env()
        >>> params = method.build(env).loss.value_network_params.data
        >>> first = greedy_returns(method, params, task, worlds=2, seed=7, episode_limit=5)
        >>> first == greedy_returns(method, params, task, worlds=2, seed=7, episode_limit=5), len(first)
        (True, 2)
    """
    check("worlds", worlds, is_int(worlds) and worlds >= 1, "an int >= 1")
    check("seed", seed, is_int(seed) and seed >= 0, "an int >= 0")
    factory = getattr(task, "make_env", task)
    rng = torch.random.get_rng_state()
    try:
        env = factory(batch_size=[worlds])
        limit = episode_limit or find_episode_limit(env, task)
        if limit is None:
            raise ValueError(
                "episode_limit=None and the task has no max_steps/episode_limit; pass episode_limit"
            )
        parts = method.build(env)
        init = TensorDict(params) if isinstance(params, Mapping) else params
        parts.loss.value_network_params.data.update_(init.detach())
        collector = episode_collector(
            parts, env, limit, worlds, exploration_type=ExplorationType.DETERMINISTIC
        )
        try:
            collector.env.set_seed(int(seed), static_seed=True)
            data = next(iter(collector))
        finally:
            collector.shutdown()
    finally:
        torch.random.set_rng_state(rng)
    mask = data.get(("collector", "mask"))
    reward = data.get(("next", "reward")).squeeze(-1)
    return (reward * mask).sum(-1).tolist()


class SubTaskTrainer:
    """One DCG training run on one sub-task (or jointly on several), resumable from its checkpoint.

    Per poll of ``k = episodes_per_poll`` episodes starting at episode ``e``:
    ``env.set_seed(episode_seed(seed, e))`` on the env of ``k`` worlds (world ``i`` is seeded
    ``episode_seed(seed, e) + i``: the poll equals ``k`` one-world episodes on those seeds), a
    TorchRL ``Collector`` (``trajs_per_batch=k, traj_format="padded", reset_at_each_iter=True``)
    yields the ``k`` whole episodes, each zero-padded to the episode limit ``T`` and stored as one
    ``[T]`` item (the keys of ``loss.in_keys``, ``("collector", "mask")`` and
    ``("next", "truncated")``; the reward as the learning signal: shaped, scaled, shifted); epsilon
    anneals by the poll's steps; once ``batch_episodes`` episodes are stored, ``k *
    updates_per_episode`` gradient steps on ``[batch_episodes, T]`` (grad-norm clipped; Polyak
    targets step after each); hard targets step once per episode (a copy every
    ``target_update_episodes`` episodes). Every episode's metrics row carries its poll's means of
    the loss, TD error, Q-value and gradient norm.

    Given a sequence of tasks, one network is trained on all of them (the ``multitask`` ablation of
    the meta-learner): poll ``p`` is collected on task ``p % len(tasks)`` (one ``Collector`` per
    task) into the one replay buffer, padded to the longest task's limit. The tasks must share the
    observation, action and team sizes.

    Args:
        task_or_env_factory: a :class:`c3f.envs.Task` or any picklable callable returning an env
            that follows c3f's env conventions (unbatched; with ``episodes_per_poll = k > 1`` it is
            called as ``factory(batch_size=[k])`` and world ``i`` of ``set_seed(s)`` must get
            ``s + i``); or a non-empty list / tuple of them.
        method: the :class:`DCGMethod`.

    Keyword Args:
        episodes: training episodes in total, a multiple of ``episodes_per_poll`` (a resumed run
            continues up to this count).
        seed: the run's seed (parameter init, exploration, replay sampling, env seeds).
        checkpoint_path: where to write the checkpoint (None: no checkpoints). If the file exists,
            :meth:`run` resumes from it.
        checkpoint_every: episodes between checkpoints, written after the poll that reaches a
            multiple of it (the final episode is always saved).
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
        k = method.config.episodes_per_poll
        check("episodes", episodes, episodes % k == 0, f"a multiple of episodes_per_poll={k}")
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
            "episodes_per_poll": self.config.episodes_per_poll,
            "params": _plain(parts.loss.value_network_params.data),
            "target_params": _plain(parts.loss.target_value_network_params.data),
            "optimizer": parts.optimizer.state_dict(),
            "epsilon": egreedy.eps.detach().clone(),
            "target_updater_counter": int(getattr(parts.target_updater, "counter", 0)),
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
        k = self.config.episodes_per_poll
        if state.get("episodes_per_poll", 1) != k:
            # Polls of another size see other worlds: the run would not continue as it began.
            raise ValueError(
                f"the checkpoint at {self.checkpoint_path} was written with episodes_per_poll="
                f"{state.get('episodes_per_poll', 1)}; this run has episodes_per_poll={k}"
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
        if isinstance(parts.target_updater, HardUpdate):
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
        k = cfg.episodes_per_poll
        envs = [factory(batch_size=[k]) if k > 1 else factory() for factory in self._factories]
        if cfg.potential_shaping and any(POTENTIAL_KEY not in env.full_observation_spec for env in envs):
            raise ValueError(
                f"potential_shaping={cfg.potential_shaping!r} but an env has no {POTENTIAL_KEY!r} entry; "
                "expected an env that writes Phi(s) (e.g. the navigation env), or potential_shaping=0"
            )
        limits = []
        for i, env in enumerate(envs):
            limit = self.episode_limit or find_episode_limit(env, self.tasks[i])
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
            for first in range(start, self.episodes, k):
                tic = time.perf_counter()
                poll = first // k
                task = poll % len(collectors)
                epsilon = float(actor.egreedy.eps)
                # A world whose episode ended early restarted and may have finished another episode
                # that the collector holds for its next batch: reset() drops it, so that every poll
                # is k fresh episodes on its own seeds (and a resume sees the same).
                collectors[task].reset()
                # World i of the poll is seeded episode_seed(seed, first) + i (c3f's env convention).
                collectors[task].env.set_seed(episode_seed(self.seed, first), static_seed=True)
                data = next(batches[task])  # [k, T_max]: k whole episodes, padded
                lengths = data.get(("collector", "mask")).sum(-1).tolist()
                if max(lengths) > limits[task]:
                    raise RuntimeError(
                        f"an episode of {max(lengths)} steps exceeds episode_limit={limits[task]}"
                    )
                actor.step(int(sum(lengths)))
                rows = []
                for i, length in enumerate(lengths):
                    episode = data[i, :length]
                    row = {
                        "return": float(episode["next", "reward"].sum()),
                        "length": float(length),
                        "epsilon": epsilon,
                    }
                    if len(collectors) > 1:
                        row["task"] = float(task)
                    rows.append(row)
                    buffer.extend(self._replay_item(episode, loss, recomputed, pad_to).unsqueeze(0))
                learned = self._learn(parts, buffer, cfg.updates_per_episode * len(lengths))
                if isinstance(parts.target_updater, HardUpdate):
                    for _ in lengths:  # the hard copy's interval counts episodes
                        parts.target_updater.step()
                seconds = (time.perf_counter() - tic) / len(lengths)
                for row in rows:
                    row.update(learned, time_s=seconds)
                metrics.extend(rows)
                done = first + len(lengths)
                if self.checkpoint_path is not None and (
                    done // self.checkpoint_every > first // self.checkpoint_every or done == self.episodes
                ):
                    atomic_save(self._state(parts, buffer, done, metrics), self.checkpoint_path)
                if self.on_episode is not None:
                    for i, row in enumerate(rows):
                        self.on_episode(first + i, row)
        finally:
            for collector in collectors:
                collector.shutdown()
        return RunResult(
            params=loss.value_network_params.data.detach().clone(),
            episode_returns=[m["return"] for m in metrics],
            episode_metrics=metrics,
            replay_buffer=buffer,
        )

    def _collector(self, parts: Components, env: EnvBase, limit: int) -> Collector:
        return episode_collector(parts, env, limit, self.config.episodes_per_poll)

    def _replay_item(
        self, episode: TensorDictBase, loss: DCGLoss, recomputed: tuple, pad_to: int
    ) -> TensorDictBase:
        """One episode ``[T_e]`` as stored: what the loss reads, the learning signal, padding to ``pad_to``."""
        cfg = self.config
        # Only what the loss reads (+ mask, truncated): about half of the collected keys. The
        # recurrent states are left out too: every item starts at a reset (is_init at t = 0), from
        # which the loss's encoder recomputes them.
        item = episode.select(*loss.in_keys, *_EXTRA_KEYS, strict=False).exclude(*recomputed)
        reward = item.get(("next", "reward"))
        if cfg.potential_shaping:
            phi, next_phi = episode.get(POTENTIAL_KEY), episode.get(("next", POTENTIAL_KEY))
            next_phi = torch.where(episode.get(("next", "terminated")), 0.0, next_phi)
            reward = reward + cfg.potential_shaping * (cfg.gamma * next_phi - phi)
        if cfg.reward_scale != 1.0 or cfg.reward_loc != 0.0:
            reward = reward * cfg.reward_scale + cfg.reward_loc
        item.set(("next", "reward"), reward)
        length = episode.shape[0]
        return pad(item, [0, pad_to - length]) if length < pad_to else item

    def _learn(self, parts: Components, buffer, updates: int) -> dict[str, float]:
        """``updates`` gradient steps (each on ``batch_episodes`` sampled episodes); the mean
        loss, TD error, Q-value and (pre-clip) gradient norm over them."""
        keys = ("loss", "td_error_abs", "q_value", "grad_norm")
        if len(buffer) < self.config.batch_episodes:
            return dict.fromkeys(keys, float("nan"))
        sums = dict.fromkeys(keys, 0.0)
        polyak = isinstance(parts.target_updater, SoftUpdate)
        for _ in range(updates):
            batch = buffer.sample()  # [batch_episodes, T]
            out = parts.loss(batch)
            parts.optimizer.zero_grad()
            out["loss"].backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(parts.loss.parameters(), self.config.grad_clip)
            parts.optimizer.step()
            if polyak:
                parts.target_updater.step()
            out = out.detach()
            for key in keys[:3]:
                sums[key] += float(out[key])
            sums["grad_norm"] += float(grad_norm)
        return {key: value / updates for key, value in sums.items()}
