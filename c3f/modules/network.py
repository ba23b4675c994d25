"""The DCG value network: history encoder -> utility head f^v and payoff head f^e (-> state value)."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey

from c3f.modules.encoder import MultiAgentGRUEncoder
from c3f.modules.graph import CoordinationGraph
from c3f.modules.heads import PayoffHead, StateValueHead, UtilityHead

__all__ = ["DCGValueNetwork"]


class DCGValueNetwork(TensorDictSequential):
    """The three DCG modules of the paper (Fig. 2) as one ``TensorDictSequential``.

    Writes ``(group, "history")`` ``[*B, N, H]``, ``(group, "utilities")`` ``[*B, N, A]``, the root
    ``"payoffs"`` ``[*B, E, A, A]`` (edges of :attr:`graph`; they have no agent dim, so they live
    at the root) and, with ``state_size``, the DCG-S bias ``"state_value"`` ``[*B, 1]``.

    The parameters do not depend on the graph or the team size: a network built for another
    graph loads this one's ``state_dict``. :meth:`parameter_groups` names the parameters of each
    module for the C3F meta-update.

    Args:
        observation_size: F.
        n_actions: A.
        graph: the coordination graph (its ``n_agents`` is the team size N).

    Keyword Args:
        hidden_size: GRU size H (reference: 64).
        last_action: feed the previous action one-hot to the encoder (pymarl's ``obs_last_action``).
        rank: low-rank payoffs with K factors (None: full rank).
        utility_hidden, payoff_hidden: hidden layer sizes of the heads (reference: none).
        state_size: with a size, add the DCG-S state value head V(s) reading ``state_key``.
        group: the agent group of the default keys.
        observation_key, state_key, utilities_key, payoffs_key, state_value_key: keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = DCGValueNetwork(4, 3, CoordinationGraph.full(5), hidden_size=16)
        >>> td = TensorDict({"agents": TensorDict({"observation": torch.randn(2, 5, 4)}, [2, 5])}, [2])
        >>> out = net(td)
        >>> out["agents", "utilities"].shape, out["payoffs"].shape
        (torch.Size([2, 5, 3]), torch.Size([2, 10, 3, 3]))
    """

    def __init__(
        self,
        observation_size: int,
        n_actions: int,
        graph: CoordinationGraph,
        *,
        hidden_size: int = 64,
        last_action: bool = False,
        rank: int | None = None,
        utility_hidden: Sequence[int] = (),
        payoff_hidden: Sequence[int] = (),
        state_size: int | None = None,
        group: str = "agents",
        observation_key: NestedKey | None = None,
        state_key: NestedKey = "state",
        utilities_key: NestedKey | None = None,
        payoffs_key: NestedKey = "payoffs",
        state_value_key: NestedKey = "state_value",
    ) -> None:
        if not isinstance(graph, CoordinationGraph):
            raise ValueError(f"graph is a {type(graph).__name__}; expected a CoordinationGraph")
        if not isinstance(n_actions, int) or n_actions < 1:
            raise ValueError(f"n_actions={n_actions!r}; expected an int >= 1")
        encoder = MultiAgentGRUEncoder(
            observation_size,
            hidden_size=hidden_size,
            n_actions=n_actions if last_action else None,
            group=group,
            observation_key=observation_key,
        )
        self.utilities_key = utilities_key or (group, "utilities")
        self.payoffs_key, self.state_value_key = payoffs_key, state_value_key
        modules = [
            encoder,
            TensorDictModule(
                UtilityHead(hidden_size, n_actions, utility_hidden),
                in_keys=[encoder.out_key],
                out_keys=[self.utilities_key],
            ),
            TensorDictModule(
                PayoffHead(hidden_size, n_actions, graph, rank, payoff_hidden),
                in_keys=[encoder.out_key],
                out_keys=[payoffs_key],
            ),
        ]
        if state_size is not None:
            modules.append(
                TensorDictModule(StateValueHead(state_size), in_keys=[state_key], out_keys=[state_value_key])
            )
        super().__init__(*modules)
        self.graph, self.n_actions, self.group = graph, n_actions, group

    @property
    def encoder(self) -> MultiAgentGRUEncoder:
        return self.module[0]

    @property
    def utility_head(self) -> UtilityHead:
        return self.module[1].module

    @property
    def payoff_head(self) -> PayoffHead:
        return self.module[2].module

    @property
    def state_value_head(self) -> StateValueHead | None:
        return self.module[3].module if len(self.module) > 3 else None

    def parameter_groups(self) -> dict[str, list[str]]:
        """Parameter names (as in ``named_parameters()``) of each module: ``encoder``, ``utility``,
        ``payoff`` and, for DCG-S, ``state_value``."""
        heads = {"encoder": self.encoder, "utility": self.module[1], "payoff": self.module[2]}
        if self.state_value_head is not None:
            heads["state_value"] = self.module[3]
        index = {id(module): i for i, module in enumerate(self.module)}
        return {
            group: [f"module.{index[id(module)]}.{name}" for name, _ in module.named_parameters()]
            for group, module in heads.items()
        }
