"""Anchor learners built only from TorchRL's own components: VDN, QMIX and IQL on c3f envs.

An *anchor* answers "is this env learnable at this budget?" without any c3f learning code: the
agents are a shared-parameter :class:`~torchrl.modules.MultiAgentMLP` behind a
:class:`~torchrl.modules.QValueModule` (greedy over the available actions) with an
:class:`~torchrl.modules.EGreedyModule` for collection; the mixer is torchrl's
:class:`~torchrl.modules.VDNMixer` or :class:`~torchrl.modules.QMixer` and the loss
:class:`~torchrl.objectives.multiagent.QMixerLoss` (TD(0)), or, for independent Q-learning (IQL), no
mixer and :class:`~torchrl.objectives.DQNLoss` on every agent's own Q with the team reward (as
BenchMARL's IQL: the root reward and done flags copied to each agent); a
:class:`~torchrl.objectives.SoftUpdate` target; data come from a :class:`~torchrl.collectors.Collector`
on the batched env into a uniform transition replay buffer (``TensorDictReplayBuffer`` +
``LazyTensorStorage`` + ``RandomSampler``). The loop is the one of torchrl's
``sota-implementations/multiagent/qmix_vdn.py``.

* :class:`VDNAnchorConfig`: the hyper-parameters, each a documented, validated field.
* :func:`build_anchor`: the modules, loss, target updater and optimiser for an env.
* :func:`train_anchor`: one training run, with a greedy evaluation callback every
  ``eval_every_frames`` frames (and at 0); returns an :class:`AnchorResult`.
* :func:`greedy_outcomes`: a policy's greedy returns on fixed, seeded evaluation worlds, with the
  episode metrics of their last steps (the skirmish env's win and health lost);
  :func:`greedy_return`: the mean of those returns.

Frames are env steps of one world: a batch of ``worlds`` worlds stepped ``steps_per_batch`` times
is ``worlds * steps_per_batch`` frames. The env must follow :mod:`c3f.envs`' conventions: group
``"agents"`` with ``("agents", "observation")`` ``[*B, N, F]``, a ``Categorical``
``("agents", "action")``, optionally ``("agents", "action_mask")``, and the team reward and
``done``/``terminated`` at the root, ``[*B, 1]`` -- exactly the keys ``QMixerLoss`` reads for the
global value, so no per-agent reward or done keys are needed (a time-limit ``truncated`` end is
bootstrapped through, only ``terminated`` stops the bootstrap).

Determinism: :func:`train_anchor` seeds torch's global RNG (parameter init, exploration, replay
sampling) and the env with ``seed``; evaluations run under a forked RNG, so they do not change the
training run. Same seed, same process, same thread count -> identical evaluations and parameters.

Examples:
    >>> from c3f.envs import Task
    >>> from c3f.envs.navigation.tasks import team_task
    >>> task = Task("navigation", "tiny", team_task(1, 0, 1, max_steps=10))
    >>> cfg = VDNAnchorConfig(worlds=2, steps_per_batch=5, batch_size=8, updates_per_batch=2)
    >>> result = train_anchor(
    ...     task, cfg, total_frames=20, seed=0, eval_every_frames=10,
    ...     evaluate=lambda policy: greedy_return(policy, task, worlds=2, seed=1),
    ... )
    >>> [(frames, episodes) for frames, episodes, _ in result.evaluations]
    [(0, 0), (10, 0), (20, 2)]
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType, RewardSum, set_exploration_type
from torchrl.modules import EGreedyModule, MultiAgentMLP, QMixer, QValueModule, VDNMixer
from torchrl.objectives import DQNLoss, SoftUpdate, ValueEstimators
from torchrl.objectives.multiagent import QMixerLoss

from c3f._checks import check, check_fields, is_int, is_real
from c3f.envs.conventions import env_sizes, episode_limit
from c3f.stopping import StopRequested, requested_signal, stop_requested

__all__ = [
    "AnchorParts",
    "AnchorResult",
    "VDNAnchorConfig",
    "build_anchor",
    "greedy_outcomes",
    "greedy_return",
    "replay_batch",
    "train_anchor",
]

GROUP = "agents"
MIXERS = ("vdn", "qmix", "iql")
LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}

_OBS = (GROUP, "observation")
_MASK = (GROUP, "action_mask")
_ACTION = (GROUP, "action")
_ACTION_VALUE = (GROUP, "action_value")
_CHOSEN = (GROUP, "chosen_action_value")
# IQL's per-agent copies of the team reward and end flags (written by replay_batch).
_AGENT_REWARD, _AGENT_DONE, _AGENT_TERMINATED = ((GROUP, key) for key in ("reward", "done", "terminated"))


@dataclass(frozen=True)
class VDNAnchorConfig:
    """Hyper-parameters of the TorchRL VDN / QMIX anchor (defaults: the learning study's).

    Attributes:
        mixer: ``"vdn"`` (:class:`~torchrl.modules.VDNMixer`, Q_tot = sum of the agents' Qs),
            ``"qmix"`` (:class:`~torchrl.modules.QMixer` on the env's global ``"state"``) or
            ``"iql"`` (no mixer: each agent's Q learns the team reward by ``DQNLoss``).
        hidden_size: width of each hidden layer of the agents' shared MLP.
        depth: number of hidden layers of the agents' MLP.
        activation: hidden activation of the MLP, one of ``"tanh"`` (torchrl's default),
            ``"relu"``, ``"elu"``.
        mixing_embed_dim: QMIX's mixing embedding size (unused by VDN).
        worlds: parallel worlds of the batched training env (``batch_size=[worlds]``).
        steps_per_batch: env steps per world per collector batch; a batch is
            :attr:`frames_per_batch` ``= worlds * steps_per_batch`` frames.
        buffer_size: transition replay capacity (FIFO, ``LazyTensorStorage``).
        batch_size: transitions per gradient step (uniform ``RandomSampler``).
        updates_per_batch: gradient steps after each collector batch.
        lr: Adam learning rate.
        gamma: discount of the TD(0) target.
        tau: ``SoftUpdate`` rate of the target networks (target <- (1 - tau) target + tau online).
        loss_function: TD error distance of ``QMixerLoss``: ``"l2"``, ``"l1"`` or ``"smooth_l1"``.
        max_grad_norm: gradient-norm clip per step (``clip_grad_norm_``); None: no clipping.
        eps_start, eps_end: epsilon of the per-agent epsilon-greedy exploration (random actions
            drawn among the available ones), annealed linearly ...
        eps_anneal_frames: ... over this many frames.
        reward_loc, reward_scale: the learning signal is ``(reward - reward_loc) / reward_scale``,
            written into the replayed transitions only; the returns reported (training metrics,
            :func:`greedy_return`) are the env's raw ones.

    Raises:
        ValueError: naming the offending field and its value.

    Examples:
        >>> VDNAnchorConfig().frames_per_batch
        400
        >>> VDNAnchorConfig(mixer="qtran")
        Traceback (most recent call last):
        ...
        ValueError: mixer='qtran'; expected one of ('vdn', 'qmix', 'iql')
    """

    mixer: str = "vdn"
    hidden_size: int = 64
    depth: int = 2
    activation: str = "tanh"
    mixing_embed_dim: int = 32
    worlds: int = 16
    steps_per_batch: int = 25
    buffer_size: int = 100_000
    batch_size: int = 256
    updates_per_batch: int = 100
    lr: float = 5e-4
    gamma: float = 0.95
    tau: float = 0.005
    loss_function: str = "l2"
    max_grad_norm: float | None = 10.0
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_anneal_frames: int = 20_000
    reward_loc: float = 50.0
    reward_scale: float = 10.0

    def __post_init__(self) -> None:
        check("mixer", self.mixer, self.mixer in MIXERS, f"one of {MIXERS}")
        check("activation", self.activation, self.activation in ACTIVATIONS, f"one of {tuple(ACTIVATIONS)}")
        check(
            "loss_function",
            self.loss_function,
            self.loss_function in LOSS_FUNCTIONS,
            f"one of {LOSS_FUNCTIONS}",
        )
        check_fields(
            self,
            "positive_int",
            "hidden_size",
            "depth",
            "mixing_embed_dim",
            "worlds",
            "steps_per_batch",
            "buffer_size",
            "batch_size",
            "updates_per_batch",
            "eps_anneal_frames",
        )
        check_fields(self, "positive_real", "lr", "reward_scale")
        check_fields(self, "real", "reward_loc")
        check(
            "max_grad_norm",
            self.max_grad_norm,
            self.max_grad_norm is None or (is_real(self.max_grad_norm) and self.max_grad_norm > 0),
            "None or a finite float > 0",
        )
        check_fields(self, "unit_interval", "gamma", "eps_start", "eps_end")
        check("tau", self.tau, is_real(self.tau) and 0 < self.tau <= 1, "a float in (0, 1]")
        if self.eps_end > self.eps_start:
            raise ValueError(f"eps_end={self.eps_end!r}; expected <= eps_start={self.eps_start!r}")
        if self.buffer_size < self.batch_size:
            raise ValueError(f"buffer_size={self.buffer_size!r}; expected >= batch_size={self.batch_size!r}")

    @property
    def frames_per_batch(self) -> int:
        """Frames per collector batch: ``worlds * steps_per_batch``."""
        return self.worlds * self.steps_per_batch


class AnchorParts(NamedTuple):
    """What :func:`build_anchor` returns."""

    qnet: TensorDictSequential  #: greedy Q-value actor: MLP + masked ``QValueModule`` (evaluation policy)
    explore: EGreedyModule  #: the epsilon-greedy module (``.step(frames)`` anneals it)
    policy: TensorDictSequential  #: ``qnet`` then ``explore``: the collection policy
    mixer: (
        TensorDictModule | None
    )  #: VDN / QMIX: ``("agents", "chosen_action_value")`` -> ``"chosen_action_value"``; IQL: None
    loss: QMixerLoss | DQNLoss  #: TD(0) loss on the mixed value (IQL: on each agent's), with target networks
    target_updater: SoftUpdate
    optimizer: torch.optim.Adam
    replay_keys: tuple  #: the entries a transition keeps in the replay buffer


@dataclass
class AnchorResult:
    """What :func:`train_anchor` returns.

    Attributes:
        evaluations: ``(frames, episodes, value)`` per evaluation: frames collected, training
            episodes completed so far, and what ``evaluate(policy)`` returned.
        metrics: one dict per collector batch: ``frames``, ``episodes``, ``eps`` (after the batch's
            annealing step), ``loss`` (mean over the batch's gradient steps), ``td_error`` (mean
            squared TD error on the scaled reward), ``q_tot`` (mean mixed Q of the replayed
            actions of the batch's last minibatch), ``train_return`` (mean raw return of the training episodes that ended in the
            batch; nan if none), ``time`` (seconds since the start).
        policy: the greedy policy (``AnchorParts.qnet``) after training.
        parts: every module of the run.
        wall_time: seconds of the whole run, evaluations included.
    """

    evaluations: list[tuple[int, int, float]]
    metrics: list[dict[str, float]]
    policy: TensorDictSequential
    parts: AnchorParts
    wall_time: float = field(default=0.0)


def _check_env(env: EnvBase, mixer: str) -> None:
    """Raises ValueError unless ``env`` has the entries the anchor reads (see the module doc)."""
    obs_keys = env.full_observation_spec.keys(True)
    if _OBS not in obs_keys:
        raise ValueError(f"the env has no {_OBS!r} observation; expected c3f's env conventions (c3f.envs)")
    if _ACTION not in env.full_action_spec.keys(True):
        raise ValueError(f"the env has no {_ACTION!r} action; expected c3f's env conventions (c3f.envs)")
    reward_spec = env.full_reward_spec
    if "reward" not in reward_spec or reward_spec["reward"].shape != (*env.batch_size, 1):
        raise ValueError(
            "the env has no root team reward 'reward' of shape [*B, 1] (QMixerLoss's global TD target "
            "reads it at the root); for per-agent rewards, average them into the root key first"
        )
    done_keys = env.full_done_spec.keys()
    for key in ("done", "terminated"):
        if key not in done_keys:
            raise ValueError(f"the env has no root {key!r} flag (QMixerLoss reads it at the root)")
    if mixer == "qmix" and "state" not in obs_keys:
        raise ValueError("mixer='qmix' needs the env's global 'state'; this env has none (use mixer='vdn')")


def build_anchor(env: EnvBase, config: VDNAnchorConfig) -> AnchorParts:
    """The anchor's TorchRL modules for ``env``: Q-value actor, epsilon-greedy, mixer, loss,
    soft target updater and Adam.

    Args:
        env: a (batched) env following :mod:`c3f.envs`' conventions.
        config: the hyper-parameters.

    Raises:
        ValueError: if the env lacks an entry the anchor needs.

    Examples:
        >>> from c3f.envs import make_task
        >>> env = make_task("navigation", "I").make_env(batch_size=[2], seed=0)
        >>> parts = build_anchor(env, VDNAnchorConfig())
        >>> td = parts.qnet(env.reset())
        >>> td["agents", "action_value"].shape, td["agents", "action"].shape
        (torch.Size([2, 5, 5]), torch.Size([2, 5]))
    """
    if not isinstance(config, VDNAnchorConfig):
        raise ValueError(f"config is a {type(config).__name__}; expected a VDNAnchorConfig")
    _check_env(env, config.mixer)
    obs_size, n_actions, n_agents, has_mask = env_sizes(env)
    mask_key = _MASK if has_mask else None

    net = MultiAgentMLP(
        n_agent_inputs=obs_size,
        n_agent_outputs=n_actions,
        n_agents=n_agents,
        centralized=False,
        share_params=True,
        depth=config.depth,
        num_cells=config.hidden_size,
        activation_class=ACTIVATIONS[config.activation],
    )
    qnet = TensorDictSequential(
        TensorDictModule(net, in_keys=[_OBS], out_keys=[_ACTION_VALUE]),
        QValueModule(
            action_space="categorical",
            action_value_key=_ACTION_VALUE,
            action_mask_key=mask_key,
            out_keys=[_ACTION, _ACTION_VALUE, _CHOSEN],
            spec=env.full_action_spec_unbatched,
        ),
    )
    explore = EGreedyModule(
        env.full_action_spec_unbatched,
        eps_init=config.eps_start,
        eps_end=config.eps_end,
        annealing_num_steps=config.eps_anneal_frames,
        action_key=_ACTION,
        action_mask_key=mask_key,
    )
    policy = TensorDictSequential(qnet, explore)

    if config.mixer == "iql":
        mixer = None
        # Each agent's TD(0) target from its own Q and the team reward copied to it (replay_batch).
        loss = DQNLoss(qnet, loss_function=config.loss_function, delay_value=True, action_space="categorical")
        loss.set_keys(
            value=_CHOSEN,
            action_value=_ACTION_VALUE,
            action=_ACTION,
            reward=_AGENT_REWARD,
            done=_AGENT_DONE,
            terminated=_AGENT_TERMINATED,
        )
    else:
        if config.mixer == "vdn":
            mixer = TensorDictModule(
                VDNMixer(n_agents=n_agents, device="cpu"), in_keys=[_CHOSEN], out_keys=["chosen_action_value"]
            )
        else:
            state_shape = tuple(env.full_observation_spec["state"].shape[len(env.batch_size) :])
            mixer = TensorDictModule(
                QMixer(
                    state_shape=state_shape,
                    mixing_embed_dim=config.mixing_embed_dim,
                    n_agents=n_agents,
                    device="cpu",
                ),
                in_keys=[_CHOSEN, "state"],
                out_keys=["chosen_action_value"],
            )
        loss = QMixerLoss(
            qnet, mixer, loss_function=config.loss_function, delay_value=True, action_space="categorical"
        )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    target_updater = SoftUpdate(loss, tau=config.tau)
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)

    replay_keys = [
        _OBS,
        _ACTION,
        ("next", *_OBS),
        ("next", "reward"),
        ("next", "done"),
        ("next", "terminated"),
    ]
    if has_mask:
        replay_keys += [_MASK, ("next", *_MASK)]
    if config.mixer == "qmix":
        replay_keys += ["state", ("next", "state")]
    return AnchorParts(qnet, explore, policy, mixer, loss, target_updater, optimizer, tuple(replay_keys))


def replay_batch(data: TensorDictBase, replay_keys: Sequence, config: VDNAnchorConfig) -> TensorDictBase:
    """A collector batch as flat transitions for the replay buffer: only ``replay_keys``, batch
    dims flattened, and ``("next", "reward")`` replaced by the learning signal
    ``(reward - reward_loc) / reward_scale`` (``data`` itself is left unchanged). For IQL the
    signal and the ``done`` / ``terminated`` flags are also copied to every agent,
    ``("next", "agents", key)`` ``[*, N, 1]``: ``DQNLoss`` reads them beside each agent's Q.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"next": {"reward": torch.full((2, 3, 1), 60.0)}}, [2, 3])
        >>> replay_batch(data, [("next", "reward")], VDNAnchorConfig())["next", "reward"].flatten().tolist()
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    out = data.select(*replay_keys).reshape(-1)
    reward = out.get(("next", "reward"))
    out.set(("next", "reward"), (reward - config.reward_loc) / config.reward_scale)
    if config.mixer == "iql":
        n_agents = out.get(_ACTION).shape[-1]
        for root, agent_key in (
            ("reward", _AGENT_REWARD),
            ("done", _AGENT_DONE),
            ("terminated", _AGENT_TERMINATED),
        ):
            value = out.get(("next", root))  # [*, 1]
            out.set(("next", *agent_key), value.unsqueeze(-2).expand(*value.shape[:-1], n_agents, 1).clone())
    return out


def _positive_multiple(name: str, value: Any, unit: int) -> int:
    check(
        name,
        value,
        is_int(value) and value >= 1 and value % unit == 0,
        f"a positive multiple of frames_per_batch={unit}",
    )
    return int(value)


def _seeded_call(fn: Callable[[Any], Any], arg: Any, seed: int) -> Any:
    """``fn(arg)`` greedy (no grad, deterministic exploration), on a forked, seeded global RNG."""
    with (
        torch.random.fork_rng(devices=[]),
        torch.no_grad(),
        set_exploration_type(ExplorationType.DETERMINISTIC),
    ):
        torch.manual_seed(seed)
        return fn(arg)


def train_anchor(
    task: Any,
    config: VDNAnchorConfig | None = None,
    *,
    total_frames: int,
    seed: int,
    eval_every_frames: int | None = None,
    evaluate: Callable[[TensorDictModuleBase], float] | None = None,
) -> AnchorResult:
    """Trains the anchor on ``task`` for ``total_frames`` frames.

    The loop of torchrl's multi-agent QMIX/VDN recipe: per collector batch of
    ``config.frames_per_batch`` frames (epsilon-greedy), store the transitions, take
    ``config.updates_per_batch`` gradient steps on uniform minibatches (clip, Adam, soft target
    update), anneal epsilon by the batch's frames.

    Args:
        task: a :class:`c3f.envs.Task` (anything with ``make_env(batch_size=..., seed=...)``);
            the training env is ``task.make_env(batch_size=[config.worlds], seed=seed)``.
        config: the hyper-parameters (None: the defaults).

    Keyword Args:
        total_frames: frames to collect, a positive multiple of ``config.frames_per_batch``.
        seed: seeds torch's global RNG (at the start) and the training env.
        eval_every_frames: evaluate at frame 0, every this many frames (a positive multiple of
            ``config.frames_per_batch``) and at ``total_frames``; None: at 0 and at the end only.
        evaluate: ``evaluate(policy) -> float``, called with the greedy policy (``qnet``) under
            ``torch.no_grad()``, deterministic exploration and a forked global RNG seeded with
            ``seed`` (so it does not perturb training); e.g.
            ``lambda p: greedy_return(p, task, worlds=16, seed=12345)``. None: no evaluations.

    Returns:
        An :class:`AnchorResult`.

    Raises:
        ValueError: for a bad argument, naming it and its value.
        StopRequested: a stop was requested (:mod:`c3f.stopping`): raised after the poll that was
            running; the anchor keeps no checkpoint, so a rerun trains it again.
    """
    t0 = time.perf_counter()
    if config is None:
        config = VDNAnchorConfig()
    if not isinstance(config, VDNAnchorConfig):
        raise ValueError(f"config is a {type(config).__name__}; expected a VDNAnchorConfig")
    fpb = config.frames_per_batch
    total_frames = _positive_multiple("total_frames", total_frames, fpb)
    if eval_every_frames is not None:
        eval_every_frames = _positive_multiple("eval_every_frames", eval_every_frames, fpb)
    check("seed", seed, is_int(seed) and seed >= 0, "an int >= 0")
    if evaluate is not None and not callable(evaluate):
        raise ValueError(f"evaluate={evaluate!r}; expected a callable evaluate(policy) -> float or None")

    torch.manual_seed(seed)
    base_env = task.make_env(batch_size=[config.worlds], seed=seed)
    parts = build_anchor(base_env, config)
    env = base_env.append_transform(RewardSum())  # ("next", "episode_reward"): raw training returns
    replay = TensorDictReplayBuffer(
        storage=LazyTensorStorage(config.buffer_size),
        sampler=RandomSampler(),
        batch_size=config.batch_size,
    )
    collector = Collector(
        env,
        parts.policy,
        frames_per_batch=fpb,
        total_frames=total_frames,
        exploration_type=ExplorationType.RANDOM,
        # torchrl 0.14 asks for an InitTracker for any module policy (FutureWarning); this MLP
        # policy has no recurrent state, so nothing is to be appended.
        auto_register_policy_transforms=False,
    )
    params = list(parts.loss.parameters())

    evaluations: list[tuple[int, int, float]] = []
    metrics: list[dict[str, float]] = []
    frames = episodes = 0

    def run_eval() -> None:
        if evaluate is not None:
            evaluations.append((frames, episodes, float(_seeded_call(evaluate, parts.qnet, seed))))

    run_eval()
    try:
        for data in collector:
            frames += data.numel()
            done = data["next", "done"]
            episodes += int(done.sum())
            ended = data["next", "episode_reward"][done]
            replay.extend(replay_batch(data, parts.replay_keys, config))

            losses, td_errors = [], []
            for _ in range(config.updates_per_batch):
                batch = replay.sample()
                out = parts.loss(batch)
                parts.optimizer.zero_grad(set_to_none=True)
                out["loss"].backward()
                if config.max_grad_norm is not None:
                    torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
                parts.optimizer.step()
                parts.target_updater.step()
                losses.append(out["loss"].detach())
                td_errors.append(batch["td_error"].mean())
            with torch.no_grad():  # Q_tot of the replayed actions on the last minibatch
                q_tot = float(_q_tot(parts, batch))
            parts.explore.step(data.numel())
            collector.update_policy_weights_()
            metrics.append(
                {
                    "frames": frames,
                    "episodes": episodes,
                    "eps": float(parts.explore.eps),
                    "loss": float(torch.stack(losses).mean()),
                    "td_error": float(torch.stack(td_errors).mean()),
                    "q_tot": q_tot,
                    "train_return": float(ended.mean()) if ended.numel() else math.nan,
                    "time": time.perf_counter() - t0,
                }
            )
            if (eval_every_frames is not None and frames % eval_every_frames == 0) or frames == total_frames:
                run_eval()
            if stop_requested() and frames < total_frames:
                raise StopRequested(
                    f"stopped the anchor after {frames} of {total_frames} frames; it keeps no "
                    "checkpoint, so the same command trains it again",
                    requested_signal(),
                )
    finally:
        collector.shutdown()
    return AnchorResult(evaluations, metrics, parts.qnet, parts, time.perf_counter() - t0)


def _q_tot(parts: AnchorParts, batch: TensorDictBase) -> torch.Tensor:
    """Mean mixed Q of the replayed actions, with the online parameters (IQL: the agents' mean Q,
    each an estimate of the team's return)."""
    now_keys = [k for k in parts.replay_keys if not (isinstance(k, tuple) and k[0] == "next")]
    td = parts.qnet(batch.select(*now_keys).clone(False))
    q = td.get(_ACTION_VALUE).gather(-1, batch.get(_ACTION).unsqueeze(-1))
    if parts.mixer is None:
        return q.mean()
    td.set(_CHOSEN, q)
    return parts.mixer(td).get("chosen_action_value").mean()


def greedy_outcomes(
    policy: TensorDictModuleBase,
    task: Any,
    worlds: int = 16,
    seed: int = 12345,
    max_steps: int | None = None,
    final_keys: Sequence = (),
) -> dict[Any, list[float]]:
    """One greedy episode of ``policy`` on each of ``worlds`` fixed evaluation worlds: its
    undiscounted return and, for each key of ``final_keys`` (e.g. ``("next", "win")`` of the
    skirmish env), its value at the episode's last step.

    One batched env ``task.make_env(batch_size=[worlds], seed=seed)`` is rolled out for one
    episode limit (``max_steps``, default: the task's ``max_steps`` / ``episode_limit``) with
    ``break_when_any_done=False``, under ``torch.no_grad()``, deterministic exploration and a forked
    global RNG seeded with ``seed``; a world's steps after its first episode end are not counted.
    Deterministic: the same policy, task and seed give the same values. The worlds are those
    :func:`c3f.meta.greedy_episodes` evaluates c3f's algorithms on for the same ``seed``.

    Args:
        policy: a TensorDict policy writing ``("agents", "action")`` (e.g. ``AnchorResult.policy``).
        task: a :class:`c3f.envs.Task` (anything with ``make_env(batch_size=..., seed=...)``).
        worlds: evaluation worlds (env batch size).
        seed: env seed of the evaluation worlds (world ``b`` is seeded ``seed + b``).
        max_steps: steps to roll out (None: the task's episode limit).
        final_keys: keys of the rollout whose last-step value to report, one float per world.

    Returns:
        ``{"return": [worlds floats], key: [worlds floats] for key in final_keys}``. A world whose
        episode has not ended within ``max_steps`` reports its values at the last step rolled out.
    """
    check("worlds", worlds, is_int(worlds) and worlds >= 1, "an int >= 1")
    check("seed", seed, is_int(seed) and seed >= 0, "an int >= 0")
    env = task.make_env(batch_size=[worlds], seed=seed)
    limit = max_steps if max_steps is not None else episode_limit(env, task)
    check("max_steps", limit, is_int(limit) and limit >= 1, "an int >= 1 (none found on the task)")

    def rollout(p: TensorDictModuleBase) -> TensorDictBase:
        return env.rollout(limit, p, break_when_any_done=False)

    td = _seeded_call(rollout, policy, seed)
    env.close()
    reward = td.get(("next", "reward"))[..., 0]  # [W, T]
    done = td.get(("next", "done"))[..., 0].long()
    first_episode = (done.cumsum(-1) - done) == 0  # up to and including the first done
    out: dict[Any, list[float]] = {"return": (reward * first_episode).sum(-1).tolist()}
    # Each world's first episode end, or its last step if it has not ended.
    last = torch.where(done.any(-1), done.argmax(-1), torch.full_like(done[:, 0], limit - 1))
    for key in final_keys:
        value = td.get(key).reshape(worlds, td.shape[1], -1)[..., 0].float()
        out[key] = value.gather(1, last.unsqueeze(1)).squeeze(1).tolist()
    return out


def greedy_return(
    policy: TensorDictModuleBase,
    task: Any,
    worlds: int = 16,
    seed: int = 12345,
    max_steps: int | None = None,
) -> float:
    """Mean undiscounted return of ``policy`` on ``worlds`` fixed evaluation worlds: the mean
    ``"return"`` of :func:`greedy_outcomes`.

    Examples:
        >>> from c3f.envs import make_task
        >>> task = make_task("navigation", "I")
        >>> env = task.make_env(batch_size=[2], seed=0)
        >>> policy = build_anchor(env, VDNAnchorConfig()).qnet
        >>> greedy_return(policy, task, worlds=2, seed=3, max_steps=5) == greedy_return(
        ...     policy, task, worlds=2, seed=3, max_steps=5
        ... )
        True
    """
    return float(torch.tensor(greedy_outcomes(policy, task, worlds, seed, max_steps)["return"]).mean())
