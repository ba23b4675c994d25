"""DCG (Boehmer et al., 2020), the coordination-graph learner C3F meta-learns (paper Section III-A)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from torchrl.envs import EnvBase

from c3f._checks import check, check_fields, is_int
from c3f.algorithms.common import QLearningAlgorithm, QLearningConfig
from c3f.modules.actors import DCGActor
from c3f.modules.graph import CoordinationGraph
from c3f.modules.network import DCGValueNetwork
from c3f.objectives.dcg import DCGLoss

__all__ = ["DCG", "DCGConfig", "GRAPHS", "PAYOFF_RATIO"]

GRAPHS = ("full", "cycle", "line", "star", "empty")
#: The paper's ``beta_p`` is "a little smaller than" ``beta_u``: ``beta_p = 0.8 beta_u`` by default.
PAYOFF_RATIO = 0.8


@dataclass(frozen=True)
class DCGConfig(QLearningConfig):
    """DCG's settings (defaults: the reference implementation's, ``dcg.md`` section 3), besides
    :class:`~c3f.algorithms.QLearningConfig`'s.

    Attributes:
        rank: low-rank payoff factors K (None: full-rank payoffs).
        state_value: DCG-S: add the state-value head V(s) on the env's global ``"state"``.
        use_adjacency: dynamic coordination graph: switch edges off with ``("agents", "adjacency")``
            in the actor's max-plus and in the loss.
        graph: coordination graph topology over the team: one of ``"full"``, ``"cycle"``, ``"line"``,
            ``"star"``, ``"empty"``.
        max_plus_iterations: message-passing iterations of max-plus.
        compile_max_plus: compile the max-plus of the loss's TD target (``DCGLoss(compile=True)``):
            on a 2-core CPU a DCG update took 12-15 % less time, after about 12 s of compilation
            per batch shape (``docs/throughput.md``). The acting max-plus stays eager. Its actions
            agree with the eager ones up to float rounding (a near-tie may break the other way), so
            a run is not bit-for-bit the eager run.

    Raises:
        ValueError: naming the offending field and its value.

    Examples:
        >>> DCGConfig(hidden_size=8).graph
        'full'
        >>> DCGConfig(lr=-1.0)
        Traceback (most recent call last):
        ...
        ValueError: lr=-1.0; expected a finite float > 0
    """

    rank: int | None = None
    state_value: bool = False
    use_adjacency: bool = False
    graph: str = "full"
    max_plus_iterations: int = 8
    compile_max_plus: bool = False

    later_fields: ClassVar[Mapping[str, Any]] = {"compile_max_plus": False}

    def __post_init__(self) -> None:
        super().__post_init__()
        check(
            "rank",
            self.rank,
            self.rank is None or (is_int(self.rank) and self.rank >= 1),
            "None or an int >= 1",
        )
        check_fields(self, "bool", "use_adjacency", "state_value", "compile_max_plus")
        check_fields(self, "positive_int", "max_plus_iterations")
        check("graph", self.graph, self.graph in GRAPHS, f"one of {GRAPHS}")


class DCG(QLearningAlgorithm):
    """Deep Coordination Graphs: :class:`~c3f.modules.DCGValueNetwork`, max-plus
    :class:`~c3f.modules.DCGActor`, :class:`~c3f.objectives.DCGLoss`.

    Parameter groups: ``encoder``, ``utility``, ``payoff`` (and ``state_value`` for DCG-S); the
    payoff head's default meta rate is ``PAYOFF_RATIO * beta`` (the paper's ``beta_p``).

    Examples:
        >>> from c3f.envs import make_task
        >>> env = make_task("matrix", "climbing").make_env()
        >>> parts = DCG(DCGConfig(hidden_size=8)).build(env)
        >>> type(parts.loss).__name__, type(parts.optimizer).__name__
        ('DCGLoss', 'RMSprop')
    """

    name = "dcg"
    config_class = DCGConfig
    network_fields = ("hidden_size", "rank", "last_action", "graph", "state_value")
    config: DCGConfig

    def _loss_and_actor(
        self, env: EnvBase, obs_size: int, n_actions: int, n_agents: int, actor_kwargs: dict[str, Any]
    ) -> tuple[DCGLoss, DCGActor]:
        cfg = self.config
        state_size = None
        if cfg.state_value:
            if "state" not in env.full_observation_spec:
                raise ValueError(
                    "state_value=True but the env has no global 'state' entry; expected one for DCG-S"
                )
            state_size = int(env.full_observation_spec["state"].shape[-1])
        network = DCGValueNetwork(
            obs_size,
            n_actions,
            getattr(CoordinationGraph, cfg.graph)(n_agents),
            hidden_size=cfg.hidden_size,
            last_action=cfg.last_action,
            rank=cfg.rank,
            state_size=state_size,
        )
        actor = DCGActor(
            network,
            adjacency_key=("agents", "adjacency") if cfg.use_adjacency else None,
            iterations=cfg.max_plus_iterations,
            **actor_kwargs,
        )
        loss = DCGLoss(
            network,
            use_edge_mask=cfg.use_adjacency,
            iterations=cfg.max_plus_iterations,
            compile=cfg.compile_max_plus,
        )
        return loss, actor

    def default_group_rates(self, beta: float) -> dict[str, float]:
        return {"payoff": PAYOFF_RATIO * beta}
