"""The agent networks of the value-decomposition baselines (IQL, VDN, QMIX, QTRAN): pymarl's RNN agent,
and what every agent network shares (:class:`AgentNetwork`; UPDeT's is the other one).

``Q_i(tau^i, .) = f(GRU history h^i)``: the same shared GRU history encoder as DCG's
(:class:`~c3f.modules.MultiAgentGRUEncoder`) and the same per-agent linear head as DCG's utility
head, so a baseline and DCG differ only in what they do with the per-agent values (sum, mix,
or coordinate through payoffs).
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn

from c3f.modules.encoder import MultiAgentGRUEncoder, RecurrentAgentEncoder
from c3f.modules.heads import UtilityHead

__all__ = ["AgentNetwork", "GRUAgentNetwork"]


class AgentNetwork(TensorDictSequential):
    """Per-agent Q-values ``(group, "action_value")`` ``[*B, N, A]``: a recurrent encoder (module 0,
    a :class:`~c3f.modules.encoder.RecurrentAgentEncoder`) then a Q head (module 1), weights shared
    by all agents.

    Args:
        encoder: the encoder, built for ``group``.
        head: ``nn.Module`` from the encoder's output to the Q-values ``[*B, N, A]``.
        n_actions: A.
        group: the agent group.
        action_value_key: where the Q-values go (default ``(group, "action_value")``).
    """

    def __init__(
        self,
        encoder: RecurrentAgentEncoder,
        head: nn.Module,
        *,
        n_actions: int,
        group: str,
        action_value_key: NestedKey | None = None,
    ) -> None:
        self.action_value_key = action_value_key or (group, "action_value")
        super().__init__(
            encoder, TensorDictModule(head, in_keys=[encoder.out_key], out_keys=[self.action_value_key])
        )
        self.n_actions, self.group = n_actions, group

    @staticmethod
    def check_n_actions(n_actions: int) -> int:
        if not isinstance(n_actions, int) or isinstance(n_actions, bool) or n_actions < 1:
            raise ValueError(f"n_actions={n_actions!r}; expected an int >= 1")
        return n_actions

    @property
    def encoder(self) -> RecurrentAgentEncoder:
        return self.module[0]

    def parameter_groups(self) -> dict[str, list[str]]:
        """Parameter names (as in ``named_parameters()``) of each module: ``encoder`` and ``utility``
        (the per-agent Q head, DCG's utility head's counterpart)."""
        return {
            group: [f"module.{i}.{name}" for name, _ in self.module[i].named_parameters()]
            for i, group in enumerate(("encoder", "utility"))
        }


class GRUAgentNetwork(AgentNetwork):
    """Per-agent Q-values ``(group, "action_value")`` ``[*B, N, A]`` from a GRU history, shared weights.

    Args:
        observation_size: F.
        n_actions: A.

    Keyword Args:
        hidden_size: GRU size H (pymarl: 64).
        last_action: feed the previous action one-hot to the encoder (pymarl's ``obs_last_action``).
        head_hidden: hidden layer sizes of the Q head (pymarl: none).
        group: the agent group of the default keys.
        observation_key, action_value_key: keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = GRUAgentNetwork(4, 3, hidden_size=16)
        >>> td = TensorDict({"agents": TensorDict({"observation": torch.randn(2, 5, 4)}, [2, 5])}, [2])
        >>> net(td)["agents", "action_value"].shape
        torch.Size([2, 5, 3])
    """

    def __init__(
        self,
        observation_size: int,
        n_actions: int,
        *,
        hidden_size: int = 64,
        last_action: bool = False,
        head_hidden: Sequence[int] = (),
        group: str = "agents",
        observation_key: NestedKey | None = None,
        action_value_key: NestedKey | None = None,
    ) -> None:
        self.check_n_actions(n_actions)
        encoder = MultiAgentGRUEncoder(
            observation_size,
            hidden_size=hidden_size,
            n_actions=n_actions if last_action else None,
            group=group,
            observation_key=observation_key,
        )
        super().__init__(
            encoder,
            UtilityHead(hidden_size, n_actions, head_hidden),
            n_actions=n_actions,
            group=group,
            action_value_key=action_value_key,
        )
