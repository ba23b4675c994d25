"""One training run of an algorithm on one sub-task: the building block of meta-training,
meta-testing fine-tuning and the sequential-transfer baseline.

* :class:`TrainerConfig`: what every algorithm's run shares -- replay, batches, gradient steps and
  clipping, the target schedule, the learning signal (reward scaling, potential shaping).
* An algorithm (:mod:`c3f.algorithms`, e.g. :class:`~c3f.algorithms.DCG`) builds the policy, the
  loss and the optimiser (:class:`~c3f.algorithms.Components`) for an env.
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
    >>> from c3f.algorithms import DCG, DCGConfig
    >>> from c3f.envs import make_task
    >>> algorithm = DCG(DCGConfig(hidden_size=8, eps_anneal_steps=10))
    >>> result = SubTaskTrainer(make_task("matrix", "climbing"), algorithm, TrainerConfig(batch_episodes=2),
    ...                         episodes=4, seed=0).run()
    >>> len(result.episode_returns), len(result.replay_buffer)
    (4, 4)
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase, pad
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType
from torchrl.objectives import HardUpdate, SoftUpdate

from c3f._checks import check, check_fields, is_int, is_real
from c3f.algorithms.common import Algorithm, Components
from c3f.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from c3f.envs.conventions import env_sizes
from c3f.envs.conventions import episode_limit as find_episode_limit
from c3f.objectives.common import padding_follows_episode_ends
from c3f.stopping import StopRequested, requested_signal, stop_requested

__all__ = [
    "RunResult",
    "SubTaskTrainer",
    "TrainerConfig",
    "episode_collector",
    "episode_seed",
    "greedy_episodes",
    "greedy_returns",
    "trim_padding",
]

TARGET_UPDATES = ("hard", "polyak")
#: The key of ``Phi(s)`` for potential-based reward shaping (``TrainerConfig.potential_shaping``).
POTENTIAL_KEY = "potential"
CHECKPOINT_VERSION = 2  # 2: the run fingerprint

# Stored besides the loss's in_keys: the padding mask and the time-limit flag.
_MASK_KEY = ("collector", "mask")
_EXTRA_KEYS = (_MASK_KEY, ("next", "truncated"))


@dataclass(frozen=True)
class TrainerConfig:
    """What a training run does with an algorithm's components, the same for every algorithm
    (defaults: the DCG reference's, ``dcg.md`` section 3; the navigation settings chosen by the
    learning study are :func:`c3f.meta.presets.navigation_trainer_config`'s).

    Attributes:
        batch_episodes: whole episodes per gradient step; learning starts once this many are stored.
        buffer_episodes: replay capacity in episodes (FIFO).
        episodes_per_poll: k: every poll of the collector runs k episodes at once in one batched
            env of k worlds (``factory(batch_size=[k])``); episode counts must be multiples of k.
        updates_per_episode: gradient steps per collected episode (k x this per poll).
        grad_clip: max gradient norm (``clip_grad_norm_``) per step.
        target_update: ``"hard"``: copy the online into the target parameters every
            ``target_update_episodes`` collected episodes; ``"polyak"``: after every gradient step,
            ``target <- (1 - polyak_tau) target + polyak_tau online`` (TorchRL's ``SoftUpdate``).
        target_update_episodes: the hard copy's interval in episodes.
        polyak_tau: the Polyak rate.
        reward_scale, reward_loc: the learning signal is ``reward * reward_scale + reward_loc``
            (as torchrl's ``RewardScaling``), applied to the rewards stored for the loss; the
            recorded returns stay the env's. Where no action can end an episode early (fixed-length
            episodes; not so with the navigation env's ``crash_on_collision``) a constant
            ``reward_loc`` does not change the optimal policy; it removes a reward offset that no
            action can change (e.g. eq. (6)'s ``R_0 / N_max`` per step), which the Q-values would
            otherwise have to learn first.
        potential_shaping: k of potential-based shaping (Ng et al., 1999): the learning signal
            gains ``k * (gamma * Phi(s') - Phi(s))`` (``Phi(s') = 0`` at a termination; ``gamma``
            the algorithm's), with ``Phi`` read from the env's ``"potential"`` entry (0: off). The
            optimal policy is kept and the recorded returns stay the env's. With the navigation
            env's potential (the distance part of eq. (6)'s reward) and ``k = 1 / (1 - gamma)``
            the distance part of the signal becomes ``(Phi(s') - Phi(s)) / (1 - gamma)``: each
            step's progress towards the targets, instead of a state-dependent offset that no action
            changes (exactly so on steps without a crash: the reward counts the robots alive before
            the step, ``Phi(s')`` those after it). Applied before ``reward_scale`` / ``reward_loc``.

    Raises:
        ValueError: naming the offending field and its value.

    Examples:
        >>> TrainerConfig().batch_episodes
        32
        >>> TrainerConfig(polyak_tau=0.0)
        Traceback (most recent call last):
        ...
        ValueError: polyak_tau=0.0; expected a float in (0, 1]
    """

    batch_episodes: int = 32
    buffer_episodes: int = 500
    episodes_per_poll: int = 1
    updates_per_episode: int = 1
    grad_clip: float = 10.0
    target_update: str = "hard"
    target_update_episodes: int = 200
    polyak_tau: float = 0.005
    reward_scale: float = 1.0
    reward_loc: float = 0.0
    potential_shaping: float = 0.0

    def __post_init__(self) -> None:
        check_fields(
            self,
            "positive_int",
            "batch_episodes",
            "buffer_episodes",
            "target_update_episodes",
            "episodes_per_poll",
            "updates_per_episode",
        )
        check_fields(self, "positive_real", "grad_clip", "reward_scale")
        check_fields(self, "real", "reward_loc")
        check_fields(self, "nonnegative_real", "potential_shaping")
        check(
            "polyak_tau",
            self.polyak_tau,
            is_real(self.polyak_tau) and 0 < self.polyak_tau <= 1,
            "a float in (0, 1]",
        )
        check(
            "target_update",
            self.target_update,
            self.target_update in TARGET_UPDATES,
            f"one of {TARGET_UPDATES}",
        )
        if self.buffer_episodes < self.batch_episodes:
            raise ValueError(
                f"buffer_episodes={self.buffer_episodes!r}; expected >= batch_episodes={self.batch_episodes!r}"
            )


def check_run_arguments(
    config: TrainerConfig, episodes: Any, checkpoint_every: Any, episode_limit: Any, init_params: Any
) -> None:
    """The checks every training run (one run, a population) makes of its budget arguments."""
    check("episodes", episodes, is_int(episodes) and episodes >= 0, "an int >= 0")
    k = config.episodes_per_poll
    check("episodes", episodes, episodes % k == 0, f"a multiple of episodes_per_poll={k}")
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


def make_target_updater(loss: Any, config: TrainerConfig) -> HardUpdate | SoftUpdate:
    """The target schedule of ``config`` over ``loss``'s target parameters."""
    if config.target_update == "polyak":
        with warnings.catch_warnings():
            # torchrl warns for tau > 0.5, suspecting eps was meant; here tau is meant.
            warnings.filterwarnings("ignore", message="Found an eps value", category=UserWarning)
            return SoftUpdate(loss, tau=config.polyak_tau)
    # torchrl's HardUpdate copies when its counter reaches the interval and counts from 0,
    # i.e. every (interval + 1) steps: interval - 1 copies every `target_update_episodes`.
    return HardUpdate(loss, value_network_update_interval=config.target_update_episodes - 1)


@dataclass
class RunResult:
    """The outcome of :meth:`SubTaskTrainer.run`.

    Attributes:
        params: the final online parameters (shaped like the loss's ``value_network_params``,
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
    reference samples), drawn with ``generator`` (default: the torch global RNG); stateless."""

    def __init__(self, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.generator = generator

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        n = len(storage)
        if batch_size > n:
            raise RuntimeError(f"cannot sample {batch_size} episodes from {n} stored")
        return torch.randperm(n, generator=self.generator)[:batch_size], {}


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


def replay_buffer(config: TrainerConfig, generator: torch.Generator | None = None) -> TensorDictReplayBuffer:
    """An empty replay of ``config.buffer_episodes`` episodes (FIFO), sampling ``batch_episodes``
    distinct ones per batch with ``generator`` (default: the torch global RNG)."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(config.buffer_episodes),
        sampler=_SubsetSampler(generator),
        batch_size=config.batch_episodes,
    )


def replay_state(buffer: TensorDictReplayBuffer) -> dict:
    """``buffer.state_dict()`` with only the stored episodes: a replay that has not filled yet is
    saved at its size, not at its capacity (2000 skirmish battles of capacity are about 1 GB; a
    checkpoint after 16 of them held it all). Once it has filled it is saved whole, at that size
    again. Read it back with :func:`load_replay_state`, which restores it exactly; a plain
    ``buffer.load_state_dict`` would leave a storage of the stored rows only, and the next
    ``extend`` would write past its end."""
    state = buffer.state_dict()
    storage, capacity = state["_storage"], buffer.storage.max_size
    n = storage["_len"]
    if storage.get("initialized") and n < capacity:
        # clone: saving a view of the first rows would write the whole underlying storage
        storage["_storage"] = _resized_rows(storage["_storage"], capacity, n, lambda t: t[:n].clone())
    return state


def load_replay_state(buffer: TensorDictReplayBuffer, state: dict) -> None:
    """Loads a :func:`replay_state` (or a whole ``state_dict()``) into ``buffer``, its storage back
    at ``buffer``'s capacity: the stored episodes at the same rows, zeros after them (never
    sampled: the sampler draws from the first ``len(buffer)`` rows)."""
    storage, capacity = state["_storage"], buffer.storage.max_size
    n = storage["_len"]
    if storage.get("initialized"):
        rows = storage["_storage"]
        saved = _row_count(rows)
        # a replay of another capacity (whose rows would not fit, or would leave a gap) is refused
        check(
            "replay state's rows",
            saved,
            saved in (n, capacity) and n <= capacity,
            f"{n} (the stored episodes) or {capacity} (this replay's capacity), with at most "
            f"{capacity} stored; was it saved from a replay of another capacity?",
        )
        if saved < capacity:  # a replay_state of a replay that had not filled

            def pad(t: torch.Tensor) -> torch.Tensor:
                return torch.cat([t, t.new_zeros(capacity - n, *t.shape[1:])])

            storage = {**storage, "_storage": _resized_rows(rows, n, capacity, pad)}
            state = {**state, "_storage": storage}
    buffer.load_state_dict(state)


def _row_count(rows: Mapping) -> int | None:
    """The leading size of a storage's state-dict entries (its rows), None if they disagree."""
    counts = {v.shape[0] for v in rows.values() if isinstance(v, torch.Tensor) and v.ndim}
    return counts.pop() if len(counts) == 1 else None


def _resized_rows(rows: Mapping, old: int, new: int, resize: Callable) -> Mapping:
    """A TensorDict state dict (a flat ``OrderedDict`` whose ``_metadata`` holds the batch sizes)
    with every entry of ``old`` rows resized to ``new`` by ``resize``, batch sizes to match."""
    out = type(rows)(
        (key, resize(v) if isinstance(v, torch.Tensor) and v.ndim and v.shape[0] == old else v)
        for key, v in rows.items()
    )
    metadata = getattr(rows, "_metadata", None)
    if metadata is not None:
        out._metadata = type(metadata)(
            (key, {**meta, "batch_size": torch.Size([new, *meta["batch_size"][1:]])})
            if len(meta.get("batch_size", ())) and meta["batch_size"][0] == old
            else (key, meta)
            for key, meta in metadata.items()
        )
    return out


def replay_item(
    episode: TensorDictBase, parts: Components, config: TrainerConfig, gamma: float, pad_to: int
) -> TensorDictBase:
    """One episode ``[T_e]`` as a run stores it: what ``parts.loss`` reads (+ mask, truncated), the
    learning signal of ``config`` (shaped with ``gamma``, scaled, shifted), padded to ``pad_to``."""
    loss = parts.loss
    recurrent = [(key,) if isinstance(key, str) else tuple(key) for key in parts.recurrent_keys]
    recomputed = (*recurrent, *[("next", *key) for key in recurrent])
    # Only what the loss reads (+ mask, truncated): about half of the collected keys. The
    # recurrent states are left out too: every item starts at a reset (is_init at t = 0), from
    # which the loss's encoder recomputes them.
    item = episode.select(*loss.in_keys, *_EXTRA_KEYS, strict=False).exclude(*recomputed)
    reward = item.get(("next", "reward"))
    if config.potential_shaping:
        phi, next_phi = episode.get(POTENTIAL_KEY), episode.get(("next", POTENTIAL_KEY))
        next_phi = torch.where(episode.get(("next", "terminated")), 0.0, next_phi)
        reward = reward + config.potential_shaping * (gamma * next_phi - phi)
    if config.reward_scale != 1.0 or config.reward_loc != 0.0:
        reward = reward * config.reward_scale + config.reward_loc
    item.set(("next", "reward"), reward)
    length = episode.shape[0]
    return pad(item, [0, pad_to - length]) if length < pad_to else item


def trim_padding(batch: TensorDictBase) -> TensorDictBase:
    """``batch`` ``[*B, T]`` (time last) of whole padded episodes cut after the last step that any
    of them fills (pymarl's ``max_t_filled``).

    Every episode is stored padded to the episode limit, but battles mostly end well before it: in a
    replay of 400 skirmish battles half the steps were padding, and the longest of 8 sampled battles
    averaged 98 of 120 steps. Where each episode's last real step is done, the padded steps after the
    cut count in no loss (masked out, and every value estimator stops at ``done``), so the loss is
    the uncut batch's up to float rounding. A batch without a ``("collector", "mask")``, or with a
    real step before padding that is not done (a slice of an episode, whose n-step targets would
    read on), is returned as it is.

    Examples:
        >>> mask = torch.tensor([[True, True, False, False], [True, False, False, False]])
        >>> done = torch.tensor([[False, True, False, False], [True, False, False, False]])
        >>> trim_padding(TensorDict({("collector", "mask"): mask, ("next", "done"): done}, [2, 4])).shape
        torch.Size([2, 2])
    """
    mask, done = batch.get(_MASK_KEY, None), batch.get(("next", "done"), None)
    if mask is None or done is None:
        return batch
    if batch.batch_dims < 2:
        raise ValueError(f"the batch has batch size {tuple(batch.shape)}; expected episodes [*B, T]")
    stored = batch.shape[-1]
    real = mask.reshape(*batch.shape, -1).any(-1)
    if not padding_follows_episode_ends(real, done.reshape(*batch.shape, -1).any(-1)):
        return batch
    filled = real.reshape(-1, stored).any(0).nonzero()
    steps = int(filled.max()) + 1 if filled.numel() else 1
    return batch if steps == stored else batch[..., :steps]


class _Verbatim(str):
    """A string whose repr is itself (to stand for an object inside a hashed repr)."""

    def __repr__(self) -> str:
        return str(self)


def run_fingerprint(
    tasks: Sequence[Any],
    algorithm: Algorithm,
    config: TrainerConfig,
    seed: Any,
    episode_limit: int | None,
    init_params: TensorDictBase | Mapping | None,
) -> str:
    """What makes two runs the same run (a checkpoint of one resumes the other): the tasks, the
    algorithm and its config, the trainer config, the seed(s), the episode limit and the initial
    parameters."""
    # dataclass reprs (Task, the configs) are the same in every process; a bare callable's is not
    names = [repr(t) if dataclasses.is_dataclass(t) else getattr(t, "__qualname__", "") for t in tasks]
    # the algorithm's config as its fingerprint_repr: a config field added later, at the value
    # earlier runs had, leaves their fingerprint as it was
    algorithm_config = _Verbatim(algorithm.config.fingerprint_repr())
    digest = hashlib.sha1(
        repr((names, algorithm.name, algorithm_config, config, seed, episode_limit)).encode()
    )
    if init_params is not None:
        init = init_params if isinstance(init_params, TensorDictBase) else TensorDict(dict(init_params))
        for key in sorted(init.keys(True, True), key=str):
            digest.update(str(key).encode())
            digest.update(init.get(key).detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def _plain(td: TensorDictBase) -> dict:
    return td.detach().clone().to_dict()


def task_list(task_or_env_factory: Any) -> tuple[tuple[Any, ...], tuple[Callable[..., EnvBase], ...]]:
    """The tasks of a training run's ``task_or_env_factory`` (one, or a list for joint training)
    and their env factories."""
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
    return tasks, factories


def make_task_envs(
    tasks: Sequence[Any],
    factories: Sequence[Callable[..., EnvBase]],
    worlds: int,
    config: TrainerConfig,
    episode_limit: int | None,
) -> tuple[list[EnvBase], list[int]]:
    """One env of ``worlds`` worlds per task (unbatched for one) and each task's episode limit,
    after checking that the tasks share one network shape and write what ``config`` needs."""
    envs = [factory(batch_size=[worlds]) if worlds > 1 else factory() for factory in factories]
    if config.potential_shaping and any(POTENTIAL_KEY not in env.full_observation_spec for env in envs):
        raise ValueError(
            f"potential_shaping={config.potential_shaping!r} but an env has no {POTENTIAL_KEY!r} entry; "
            "expected an env that writes Phi(s) (e.g. the navigation env), or potential_shaping=0"
        )
    limits = []
    for i, env in enumerate(envs):
        limit = episode_limit or find_episode_limit(env, tasks[i])
        if limit is None:
            raise ValueError(
                f"episode_limit=None and task {i} has no max_steps/episode_limit; pass episode_limit"
            )
        limits.append(limit)
    sizes = [env_sizes(env) for env in envs]
    if any(s != sizes[0] for s in sizes):
        raise ValueError(f"the tasks have different (F, A, N, action mask) sizes {sizes}; expected one")
    return envs, limits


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
    reset. ``policy`` acts (default: ``parts.policy``); a replacement must still write what the
    policy writes (e.g. ``parts.policy`` followed by a module that overrides some actions)."""
    # The StepCounter truncates at the limit, so every world's episode fits one poll of `limit` steps.
    return Collector(
        parts.acting_env(env, limit),
        parts.policy if policy is None else policy,
        frames_per_batch=episodes * limit,
        total_frames=-1,
        reset_at_each_iter=True,
        trajs_per_batch=episodes,
        traj_format="padded",
        auto_register_policy_transforms=False,
        **collector_kwargs,
    )


def greedy_episodes(
    algorithm: Algorithm,
    params: TensorDictBase | Mapping,
    task: Any,
    *,
    worlds: int,
    seed: int,
    episode_limit: int | None = None,
    final_keys: Sequence[NestedKey] = (),
) -> dict[Any, list[float]]:
    """One greedy episode (e.g. max-plus for DCG, no exploration) with ``params`` on each of
    ``worlds`` fixed evaluation worlds: one batched env ``task.make_env(batch_size=[worlds])``
    seeded ``seed`` (world ``i`` gets ``seed + i``). Deterministic; the torch global RNG is left as
    it was.

    Returns:
        ``{"return": undiscounted returns}`` and, for every key of ``final_keys`` (e.g.
        ``("next", "win")`` of the skirmish env), its value at each episode's last step (the
        episode metrics c3f's envs write there), one float per world.

    Examples:
        >>> from c3f.envs import make_task
        >>> from c3f.algorithms import QMIX, QMIXConfig
        >>> task = make_task("skirmish", "2s3z_vs_2s3z")
        >>> algorithm = QMIX(QMIXConfig(hidden_size=8))
        >>> params = algorithm.build(task.make_env()).get_params()
        >>> out = greedy_episodes(algorithm, params, task, worlds=2, seed=0, episode_limit=3,
        ...                       final_keys=[("next", "ally_hp_loss")])
        >>> sorted(out, key=str), len(out["return"])
        ([('next', 'ally_hp_loss'), 'return'], 2)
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
        parts = algorithm.build(env)
        parts.load_params(params, target=False)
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
    out: dict[Any, list[float]] = {"return": (reward * mask).sum(-1).tolist()}
    last = (mask.sum(-1) - 1).clamp(min=0)  # [worlds]: each episode's last real step
    for key in final_keys:
        value = data.get(key).reshape(worlds, data.shape[1], -1)[..., 0].float()
        out[key] = value.gather(1, last.unsqueeze(1)).squeeze(1).tolist()
    return out


def greedy_returns(
    algorithm: Algorithm,
    params: TensorDictBase | Mapping,
    task: Any,
    *,
    worlds: int,
    seed: int,
    episode_limit: int | None = None,
) -> list[float]:
    """The undiscounted returns of :func:`greedy_episodes` (the greedy policy with ``params`` on
    ``worlds`` fixed evaluation worlds seeded ``seed, seed + 1, ...``).

    Examples:
        >>> from c3f.envs import make_task
        >>> from c3f.algorithms import DCG, DCGConfig
        >>> algorithm = DCG(DCGConfig(hidden_size=8))
        >>> task = make_task("navigation", "1x1")
        >>> params = algorithm.build(task.make_env()).get_params()
        >>> first = greedy_returns(algorithm, params, task, worlds=2, seed=7, episode_limit=5)
        >>> first == greedy_returns(algorithm, params, task, worlds=2, seed=7, episode_limit=5), len(first)
        (True, 2)
    """
    out = greedy_episodes(algorithm, params, task, worlds=worlds, seed=seed, episode_limit=episode_limit)
    return out["return"]


class SubTaskTrainer:
    """One training run of an algorithm on one sub-task (or jointly on several), resumable from its checkpoint.

    Per poll of ``k = episodes_per_poll`` episodes starting at episode ``e``:
    ``env.set_seed(episode_seed(seed, e))`` on the env of ``k`` worlds (world ``i`` is seeded
    ``episode_seed(seed, e) + i``: the poll equals ``k`` one-world episodes on those seeds), a
    TorchRL ``Collector`` (``trajs_per_batch=k, traj_format="padded", reset_at_each_iter=True``)
    yields the ``k`` whole episodes, each zero-padded to the episode limit ``T`` and stored as one
    ``[T]`` item (the keys of ``loss.in_keys`` but the recurrent states, ``("collector", "mask")``
    and ``("next", "truncated")``; the reward as the learning signal: shaped, scaled, shifted); epsilon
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
        algorithm: the :class:`~c3f.algorithms.Algorithm` (e.g. :class:`~c3f.algorithms.DCG`).
        config: the :class:`TrainerConfig` (default ``TrainerConfig()``).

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
        >>> from c3f.algorithms import DCG, DCGConfig
        >>> from c3f.envs import make_task
        >>> algorithm, config = DCG(DCGConfig(hidden_size=8)), TrainerConfig(batch_episodes=2)
        >>> first = SubTaskTrainer(make_task("matrix", "climbing"), algorithm, config, episodes=3, seed=1).run()
        >>> again = SubTaskTrainer(make_task("matrix", "climbing"), algorithm, config, episodes=3, seed=1).run()
        >>> (first.params == again.params).all()
        True
    """

    def __init__(
        self,
        task_or_env_factory: Callable[[], EnvBase] | Sequence[Callable[[], EnvBase]],
        algorithm: Algorithm,
        config: TrainerConfig | None = None,
        *,
        episodes: int,
        seed: int,
        checkpoint_path: str | os.PathLike | None = None,
        checkpoint_every: int = 10,
        init_params: TensorDictBase | Mapping | None = None,
        episode_limit: int | None = None,
        on_episode: Callable[[int, dict[str, float]], None] | None = None,
    ) -> None:
        tasks, factories = task_list(task_or_env_factory)
        check("on_episode", on_episode, on_episode is None or callable(on_episode), "None or a callable")
        check("algorithm", algorithm, isinstance(algorithm, Algorithm), "a c3f.algorithms.Algorithm")
        config = TrainerConfig() if config is None else config
        check("config", config, isinstance(config, TrainerConfig), "a TrainerConfig or None")
        check_run_arguments(config, episodes, checkpoint_every, episode_limit, init_params)
        check("seed", seed, is_int(seed) and seed >= 0, "an int >= 0")
        self.tasks = tasks
        self._factories = factories
        self.on_episode = on_episode
        self.algorithm, self.config = algorithm, config
        self.episodes, self.seed = int(episodes), int(seed)
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.checkpoint_every = int(checkpoint_every)
        self.init_params = init_params
        self.episode_limit = episode_limit

    # -- checkpoints ------------------------------------------------------------------------------
    @property
    def fingerprint(self) -> str:
        """What makes two runs the same run (a checkpoint of one resumes the other): the tasks, the
        algorithm and its config, the trainer config, the seed, the episode limit and the initial
        parameters. Not ``episodes`` (a run may be continued further) or the checkpoint interval."""
        if getattr(self, "_fingerprint", None) is None:
            self._fingerprint = run_fingerprint(
                self.tasks, self.algorithm, self.config, self.seed, self.episode_limit, self.init_params
            )
        return self._fingerprint

    def _validate(self, state: Any, path: Path) -> None:
        """Refuses (:class:`CheckpointError`) a readable checkpoint that is not this run's."""
        version = state.get("version") if isinstance(state, dict) else None
        if version != CHECKPOINT_VERSION:
            raise CheckpointError(
                f"{path} has checkpoint format version={version!r}; this c3f writes and reads "
                f"version {CHECKPOINT_VERSION} (it was written by another c3f version, or is no c3f checkpoint)"
            )
        if state["seed"] != self.seed:
            raise CheckpointError(
                f"the checkpoint at {path} has seed={state['seed']}; this run has {self.seed}"
            )
        k = self.config.episodes_per_poll
        if state.get("episodes_per_poll", 1) != k:
            # Polls of another size see other worlds: the run would not continue as it began.
            raise CheckpointError(
                f"the checkpoint at {path} was written with episodes_per_poll="
                f"{state.get('episodes_per_poll', 1)}; this run has episodes_per_poll={k}"
            )
        if state.get("run") != self.fingerprint:
            raise CheckpointError(
                f"{path} belongs to another run (fingerprint {state.get('run')!r}; this run's is "
                f"{self.fingerprint!r}: its task, algorithm, trainer settings, seed or initial parameters differ)"
            )

    def _state(self, parts: Components, target_updater, buffer, episode: int, metrics: list[dict]) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "run": self.fingerprint,
            "seed": self.seed,
            "episode": episode,
            "episodes_per_poll": self.config.episodes_per_poll,
            "params": _plain(parts.params.data),
            "target_params": _plain(parts.target_params.data),
            "optimizer": parts.optimizer.state_dict(),
            "epsilon": torch.tensor(parts.epsilon)
            if parts.exploration is None
            else parts.exploration.eps.detach().clone(),
            "target_updater_counter": int(getattr(target_updater, "counter", 0)),
            "replay_buffer": replay_state(buffer),
            "rng_state": torch.random.get_rng_state(),
            "episode_returns": [m["return"] for m in metrics],
            "episode_metrics": [dict(m) for m in metrics],
        }

    def _restore(self, state: dict, parts: Components, target_updater, buffer) -> tuple[int, list[dict]]:
        if state["episode"] > self.episodes:
            # Resuming would return the later parameters as if they were those after `episodes`.
            raise ValueError(
                f"the checkpoint at {self.checkpoint_path} is at episode {state['episode']}; "
                f"expected at most episodes={self.episodes}"
            )
        parts.load_params(TensorDict(state["params"]), target=False)
        parts.target_params.data.update_(TensorDict(state["target_params"]))
        parts.optimizer.load_state_dict(state["optimizer"])
        if parts.exploration is not None:
            parts.exploration.eps.copy_(state["epsilon"])
        if isinstance(target_updater, HardUpdate):
            target_updater.counter = state["target_updater_counter"]
        load_replay_state(buffer, state["replay_buffer"])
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

    def _build(self):
        """The run's envs, episode limits, algorithm parts and target updater, with the parameters
        it trains from: the random init of its seed (the construction draws from
        ``torch.manual_seed(seed)``) or ``init_params``."""
        torch.manual_seed(self.seed)
        envs, limits = make_task_envs(
            self.tasks, self._factories, self.config.episodes_per_poll, self.config, self.episode_limit
        )
        parts = self.algorithm.build(envs[0])
        # before loading: torchrl warns when a loss's target parameters change with no updater
        target_updater = make_target_updater(parts.loss, self.config)
        if self.init_params is not None:
            parts.load_params(self.init_params)
        return envs, limits, parts, target_updater

    def initial_params(self) -> TensorDict:
        """The value-network parameters the run starts training from (its random init, or
        ``init_params``), e.g. to measure how far training moved them. The caller's torch global
        RNG is left unchanged."""
        outer_rng = torch.random.get_rng_state()
        try:
            envs, _, parts, _ = self._build()
            for env in envs:
                env.close()
            return parts.get_params()
        finally:
            torch.random.set_rng_state(outer_rng)

    def _run(self) -> RunResult:
        cfg = self.config
        k = cfg.episodes_per_poll
        envs, limits, parts, target_updater = self._build()
        pad_to = max(limits)
        buffer = replay_buffer(cfg)
        collectors = [self._collector(parts, env, limit) for env, limit in zip(envs, limits, strict=True)]
        # The RNG stream of training starts here, after whatever the construction consumed.
        torch.manual_seed(self.seed)
        start, metrics = 0, []
        state = (
            None if self.checkpoint_path is None else load_checkpoint(self.checkpoint_path, self._validate)
        )
        if state is not None:
            start, metrics = self._restore(state, parts, target_updater, buffer)
        try:
            batches = [iter(collector) for collector in collectors]
            for first in range(start, self.episodes, k):
                tic = time.perf_counter()
                poll = first // k
                task = poll % len(collectors)
                epsilon = parts.epsilon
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
                parts.collected(int(sum(lengths)))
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
                    buffer.extend(
                        replay_item(episode, parts, cfg, self.algorithm.config.gamma, pad_to).unsqueeze(0)
                    )
                learned = self._learn(parts, target_updater, buffer, cfg.updates_per_episode * len(lengths))
                if isinstance(target_updater, HardUpdate):
                    for _ in lengths:  # the hard copy's interval counts episodes
                        target_updater.step()
                seconds = (time.perf_counter() - tic) / len(lengths)
                for row in rows:
                    row.update(learned, time_s=seconds)
                metrics.extend(rows)
                done = first + len(lengths)
                stop = stop_requested()  # a signal during the poll: stop here, at a checkpoint
                if self.checkpoint_path is not None and (
                    done // self.checkpoint_every > first // self.checkpoint_every
                    or done == self.episodes
                    or stop
                ):
                    save_checkpoint(
                        self._state(parts, target_updater, buffer, done, metrics), self.checkpoint_path
                    )
                if stop:
                    where = (
                        "no checkpoint_path: the progress is lost"
                        if self.checkpoint_path is None
                        else (f"checkpoint {self.checkpoint_path}; run it again to resume")
                    )
                    raise StopRequested(
                        f"stopped after episode {done} of {self.episodes} ({where})", requested_signal()
                    )
                if self.on_episode is not None:
                    for i, row in enumerate(rows):
                        self.on_episode(first + i, row)
        finally:
            for collector in collectors:
                collector.shutdown()
        return RunResult(
            params=parts.get_params(),
            episode_returns=[m["return"] for m in metrics],
            episode_metrics=metrics,
            replay_buffer=buffer,
        )

    def _collector(self, parts: Components, env: EnvBase, limit: int) -> Collector:
        return episode_collector(parts, env, limit, self.config.episodes_per_poll)

    def _learn(self, parts: Components, target_updater, buffer, updates: int) -> dict[str, float]:
        """``updates`` gradient steps (each on ``batch_episodes`` sampled episodes); the mean
        loss, TD error, Q-value and (pre-clip) gradient norm over them."""
        keys = ("loss", "td_error_abs", "q_value", "grad_norm")
        if len(buffer) < self.config.batch_episodes:
            return dict.fromkeys(keys, float("nan"))
        sums = dict.fromkeys(keys, 0.0)
        polyak = isinstance(target_updater, SoftUpdate)
        for _ in range(updates):
            batch = trim_padding(buffer.sample())  # [batch_episodes, T]
            out = parts.loss(batch)
            parts.optimizer.zero_grad()
            out["loss"].backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(parts.loss.parameters(), self.config.grad_clip)
            parts.optimizer.step()
            if polyak:
                target_updater.step()
            out = out.detach()
            for key in keys[:3]:
                sums[key] += float(out[key])
            sums["grad_norm"] += float(grad_norm)
        return {key: value / updates for key, value in sums.items()}
