"""What every c3f algorithm is: a config, and a builder of the parts one training run needs.

In the spirit of BenchMARL's ``Algorithm`` (``benchmarl/algorithms/common.py``), smaller and
TorchRL-native. An algorithm is built from its own frozen config dataclass; for an env it builds
the :class:`Components` -- the collection policy, the loss (a TorchRL ``LossModule``), the
optimiser -- and it names the parameter groups of its loss (for per-module meta rates). What a
training run does with them (replay, target updates, budgets, reward shaping) is the trainer's
:class:`~c3f.meta.TrainerConfig`, shared by every algorithm; the trainer builds the target
updater from its schedule, as TorchRL's training scripts do.

Every value-based algorithm here acts epsilon-greedily on GRU agents over the agent dim and learns
from whole episodes; :class:`QLearningConfig` holds what they share.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, StepCounter, Transform
from torchrl.modules import EGreedyModule
from torchrl.objectives import LossModule, ValueEstimators

from c3f._checks import check, check_fields, is_real
from c3f.envs.conventions import env_sizes
from c3f.modules.actors import EpsilonGreedyActor

__all__ = [
    "Algorithm",
    "AlgorithmConfig",
    "Components",
    "QLearningAlgorithm",
    "QLearningConfig",
    "make_optimizer",
    "set_value_estimator",
]

OPTIMIZERS = ("rmsprop", "adam")
VALUE_ESTIMATORS = ("td0", "nstep", "td_lambda")


@dataclass(frozen=True)
class AlgorithmConfig:
    """Base of every algorithm's config (frozen, validated at construction).

    Attributes:
        gamma: discount (the trainer's potential shaping uses it too).
    """

    gamma: float = 0.99

    #: Fields a config class gained after runs had been made, with the value those runs had: a
    #: run's fingerprint (:meth:`fingerprint_repr`) leaves them out while they hold that value, so
    #: the checkpoints written before the field existed still resume. A subclass that adds its
    #: own keeps its parent's: ``{**Parent.later_fields, "new_field": old_value}``.
    later_fields: ClassVar[Mapping[str, Any]] = {}

    def __post_init__(self) -> None:
        check("gamma", self.gamma, is_real(self.gamma) and 0 <= self.gamma <= 1, "a float in [0, 1]")

    def fingerprint_repr(self) -> str:
        """The dataclass ``repr`` without the :attr:`later_fields` that hold their earlier value
        (what :func:`~c3f.meta.training.run_fingerprint` hashes).

        Examples:
            >>> from c3f.algorithms import DCGConfig
            >>> "compile_max_plus" in DCGConfig().fingerprint_repr()
            False
            >>> "compile_max_plus=True" in DCGConfig(compile_max_plus=True).fingerprint_repr()
            True
        """
        earlier = {name for name, value in self.later_fields.items() if getattr(self, name) == value}
        if not earlier:
            return repr(self)
        shown = [
            f"{f.name}={getattr(self, f.name)!r}" for f in fields(self) if f.repr and f.name not in earlier
        ]
        return f"{type(self).__qualname__}({', '.join(shown)})"


@dataclass(frozen=True)
class QLearningConfig(AlgorithmConfig):
    """What the value-based algorithms share: GRU agents, TD targets, optimiser, epsilon-greedy.

    Defaults are pymarl's / the DCG reference's (``dcg.md`` section 3); the navigation settings
    chosen by the learning study are :func:`c3f.meta.presets.navigation_dcg_config`'s.

    Attributes:
        hidden_size: GRU size H of the history encoder.
        last_action: feed each agent's previous action (one-hot) to its encoder.
        optimizer: ``"rmsprop"`` (pymarl's) or ``"adam"``.
        lr: learning rate.
        optim_alpha: RMSprop smoothing constant ``alpha`` (unused by Adam).
        optim_eps: the optimiser's ``eps``.
        value_estimator: the TD target: ``"td0"``, ``"nstep"`` (``n_steps``-step returns) or
            ``"td_lambda"`` (TorchRL's TD(lambda) with ``td_lambda``); the bootstrap is the
            target network's value of the online network's greedy action (double Q).
        n_steps: n of the ``"nstep"`` target.
        td_lambda: lambda of the ``"td_lambda"`` target.
        eps_start, eps_end, eps_anneal_steps: linear epsilon schedule over env steps (of all
            worlds); a phase of a protocol may carry its own (e.g. meta-test fine-tuning).

    Raises:
        ValueError: naming the offending field and its value.
    """

    hidden_size: int = 64
    last_action: bool = True
    optimizer: str = "rmsprop"
    lr: float = 5e-4
    optim_alpha: float = 0.99
    optim_eps: float = 1e-5
    value_estimator: str = "td0"
    n_steps: int = 3
    td_lambda: float = 0.8
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_anneal_steps: int = 50_000

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, "positive_int", "hidden_size", "n_steps", "eps_anneal_steps")
        check_fields(self, "bool", "last_action")
        check_fields(self, "positive_real", "lr", "optim_eps")
        check("optimizer", self.optimizer, self.optimizer in OPTIMIZERS, f"one of {OPTIMIZERS}")
        check(
            "value_estimator",
            self.value_estimator,
            self.value_estimator in VALUE_ESTIMATORS,
            f"one of {VALUE_ESTIMATORS}",
        )
        check_fields(self, "unit_interval", "optim_alpha", "eps_start", "eps_end", "td_lambda")


@dataclass
class Components:
    """What :meth:`Algorithm.build` returns: everything one training run needs besides data.

    Attributes:
        policy: the collection policy (explores under the collectors' default exploration type,
            greedy under ``ExplorationType.DETERMINISTIC``).
        loss: the TorchRL ``LossModule``; ``loss(batch)["loss"]`` on ``[B, T]`` episodes, and
            ``loss.functional_loss(batch, params, target_params)`` for MAML.
        optimizer: over ``loss.parameters()``.
        exploration: the ``EGreedyModule`` inside ``policy`` (its epsilon is checkpointed), or None.
        env_transforms: what an env needs to run ``policy`` (``InitTracker``, the zero recurrent
            state at reset), as a transform to append.
        recurrent_keys: the policy's recurrent-state keys, which the loss recomputes from every
            episode's start: replay stores neither them nor their ``"next"`` copies.
        on_frames: what the algorithm schedules by env steps besides epsilon, called with the
            number of new frames after every collection (RODE's role clustering), or None.
    """

    policy: TensorDictModuleBase
    loss: LossModule
    optimizer: torch.optim.Optimizer
    exploration: EGreedyModule | None
    env_transforms: Transform
    recurrent_keys: tuple[NestedKey, ...]
    on_frames: Callable[[int], Any] | None = None

    def acting_env(self, env: EnvBase, episode_limit: int) -> EnvBase:
        """``env`` with :attr:`env_transforms` and a ``StepCounter`` truncating episodes at
        ``episode_limit`` (a no-op where the env truncates there itself)."""
        return env.append_transform(self.env_transforms.clone()).append_transform(
            StepCounter(max_steps=episode_limit)
        )

    @property
    def params(self) -> TensorDictBase:
        """The loss's live online parameters (c3f's losses keep them as ``value_network_params``)."""
        return self.loss.value_network_params

    @property
    def target_params(self) -> TensorDictBase | None:
        """The loss's live target parameters (None without a target network). TorchRL warns when
        they are read before a target updater is attached to the loss."""
        return self.loss.target_value_network_params if getattr(self.loss, "delay_value", False) else None

    def get_params(self, target: bool = False) -> TensorDict:
        """Detached copies of the online (or target) parameters."""
        source = self.target_params if target else self.params
        if source is None:
            raise ValueError("target=True but the loss keeps no target parameters")
        return source.data.detach().clone()

    def load_params(self, params: TensorDictBase | Mapping, *, target: bool = True) -> None:
        """Loads ``params`` (shaped like :attr:`params`) into the online parameters and, with
        ``target`` (default), into the target parameters too."""
        params = TensorDict(params) if isinstance(params, Mapping) else params
        self.params.data.update_(params.detach())
        if target and self.target_params is not None:
            self.target_params.data.update_(params.detach())

    def step_exploration(self, frames: int) -> None:
        """Anneals epsilon by ``frames`` env steps (no-op without exploration)."""
        if self.exploration is not None:
            self.exploration.step(frames)

    def collected(self, frames: int) -> None:
        """What a trainer calls after collecting ``frames`` env steps: anneals epsilon and runs
        :attr:`on_frames`."""
        self.step_exploration(frames)
        if self.on_frames is not None:
            self.on_frames(frames)

    @property
    def epsilon(self) -> float:
        """The current epsilon (0.0 without exploration)."""
        return 0.0 if self.exploration is None else float(self.exploration.eps)


class Algorithm(abc.ABC):
    """Base of every algorithm: built from its config, builds :class:`Components` for an env.

    Subclasses set :attr:`name`, :attr:`config_class` and :attr:`network_fields` and implement
    :meth:`build`; the registry :data:`c3f.algorithms.ALGORITHMS` names them.

    Args:
        config: the algorithm's config (default: ``config_class()``).

    Raises:
        ValueError: ``config`` is not a ``config_class``.
    """

    #: The registry name.
    name: ClassVar[str]
    #: The config dataclass.
    config_class: ClassVar[type[AlgorithmConfig]]
    #: Config fields that shape the parameters: two configs that agree on them load each other's.
    network_fields: ClassVar[tuple[str, ...]]
    #: Whether :class:`~c3f.meta.PopulationTrainer` can train it (its acting and learning are
    #: functions of the parameters alone).
    supports_population: ClassVar[bool] = True

    def __init__(self, config: AlgorithmConfig | None = None) -> None:
        if config is None:
            config = self.config_class()
        if type(config) is not self.config_class:
            raise ValueError(f"config is a {type(config).__name__}; expected a {self.config_class.__name__}")
        self.config = config

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config!r})"

    @abc.abstractmethod
    def build(self, env: EnvBase) -> Components:
        """Fresh components (random init from the torch global RNG) for ``env``'s specs."""

    def default_group_rates(self, beta: float) -> dict[str, float]:
        """Meta-update rates of parameter groups that differ from the common outer rate ``beta``
        (default: none). DCG's payoff head gets ``0.8 * beta`` (the paper's ``beta_p``)."""
        return {}

    def compatible(self, other: Algorithm) -> bool:
        """Whether ``other`` builds the same parameters (so it can load this one's)."""
        return other.name == self.name and all(
            getattr(other.config, f) == getattr(self.config, f) for f in self.network_fields
        )

    def replace(self, **changes: Any) -> Algorithm:
        """A copy with config fields replaced (e.g. another epsilon schedule for fine-tuning)."""
        known = {f.name for f in fields(self.config)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(
                f"{unknown} are not fields of {type(self.config).__name__}; expected some of {sorted(known)}"
            )
        return type(self)(type(self.config)(**{**self.config.__dict__, **changes}))


def make_optimizer(config: QLearningConfig, loss: LossModule) -> torch.optim.Optimizer:
    """The optimiser of ``config`` over ``loss.parameters()`` (Adam or pymarl's RMSprop)."""
    if config.optimizer == "adam":
        return torch.optim.Adam(loss.parameters(), lr=config.lr, eps=config.optim_eps)
    return torch.optim.RMSprop(
        loss.parameters(), lr=config.lr, alpha=config.optim_alpha, eps=config.optim_eps
    )


def set_value_estimator(loss: LossModule, config: QLearningConfig) -> None:
    """``loss.make_value_estimator`` for ``config.value_estimator`` and ``config.gamma``."""
    if config.value_estimator == "td0":
        loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    elif config.value_estimator == "nstep":
        loss.make_value_estimator("nstep", gamma=config.gamma, n_steps=config.n_steps)
    else:
        loss.make_value_estimator(ValueEstimators.TDLambda, gamma=config.gamma, lmbda=config.td_lambda)


class QLearningAlgorithm(Algorithm):
    """Base of the value-based algorithms: :meth:`build` assembles the loss and epsilon-greedy actor
    of :meth:`_loss_and_actor` with the config's value estimator and optimiser."""

    config: QLearningConfig

    @abc.abstractmethod
    def _loss_and_actor(
        self, env: EnvBase, obs_size: int, n_actions: int, n_agents: int, actor_kwargs: dict[str, Any]
    ) -> tuple[LossModule, EpsilonGreedyActor]:
        """The loss and the actor for ``env``; ``actor_kwargs`` are the exploration settings and
        the action mask key, to pass to the actor."""

    def build(self, env: EnvBase) -> Components:
        cfg = self.config
        obs_size, n_actions, n_agents, has_mask = env_sizes(env)
        actor_kwargs = {
            "action_spec": env.full_action_spec,
            "eps_init": cfg.eps_start,
            "eps_end": cfg.eps_end,
            "annealing_num_steps": cfg.eps_anneal_steps,
            "action_mask_key": ("agents", "action_mask") if has_mask else None,
        }
        loss, actor = self._loss_and_actor(env, obs_size, n_actions, n_agents, actor_kwargs)
        set_value_estimator(loss, cfg)
        return Components(
            policy=actor,
            loss=loss,
            optimizer=make_optimizer(cfg, loss),
            exploration=actor.egreedy,
            env_transforms=actor.env_transforms(n_agents),
            recurrent_keys=(actor.value_network.module[0].hidden_key,),
        )
