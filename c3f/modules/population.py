"""S copies of one value-based actor with their own parameters, acting in one batched env.

The acting half of population training (:class:`c3f.meta.PopulationTrainer`): the worlds of member
``s`` are rows ``s * k ... s * k + k - 1`` of the env's batch of ``S * k`` worlds. The members'
value networks run as one ``torch.vmap`` call over their stacked parameters (one call per step
instead of ``S``: acting is bound by per-call overhead at these sizes, not by arithmetic); the
greedy selector (max-plus, argmax) runs once on the whole batch; epsilon-greedy exploration draws
every member's coins and random actions from that member's own generator, at that member's epsilon.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from c3f.modules.actors import EpsilonGreedyActor

__all__ = ["PopulationPolicy"]


class PopulationPolicy(TensorDictModuleBase):
    """The collection policy of ``S`` members that share ``actor``'s architecture.

    Args:
        actor: the template :class:`~c3f.modules.EpsilonGreedyActor` (its own parameters and
            epsilon are not used).
        loss: the loss built with ``actor`` (``Components.loss``): ``params`` are keyed as its
            ``value_network_params``, which may hold more than the actor reads (a mixer).
        params: the members' parameters, stacked ``[S, ...]`` (shaped like
            ``loss.value_network_params``, e.g. :attr:`c3f.meta.RunResult.params`, with a leading
            member dim). The policy reads them live: updating them in place (an optimiser step)
            changes how it acts.
        generators: one ``torch.Generator`` per member: its exploration draws.
        worlds_per_member: k.
        n_actions: A, the actions of every agent.

    Attributes:
        epsilon: ``[S]`` float64, each member's current epsilon (set by the trainer's schedules).

    Under ``ExplorationType.DETERMINISTIC`` the policy is greedy; otherwise each agent of member
    ``s`` takes a uniformly random available action with probability ``epsilon[s]`` (as
    torchrl's ``EGreedyModule``, one coin per agent).
    """

    def __init__(
        self,
        actor: EpsilonGreedyActor,
        loss: torch.nn.Module,
        params: TensorDictBase,
        generators: list[torch.Generator],
        worlds_per_member: int,
        n_actions: int,
    ) -> None:
        super().__init__()
        if not isinstance(actor, EpsilonGreedyActor):
            raise ValueError(f"actor is a {type(actor).__name__}; expected an EpsilonGreedyActor")
        if params.batch_dims != 1 or params.shape[0] != len(generators):
            raise ValueError(
                f"params has batch size {tuple(params.shape)} and there are {len(generators)} generators; "
                "expected params stacked [S] with one generator per member"
            )
        self.value_network = actor.value_network
        self.selector = actor.module[1]
        encoder = self.value_network.module[0]
        self.record_action = actor.module[-1] if encoder.last_action_key is not None else None
        egreedy = actor.egreedy
        self.action_key = self.selector.action_key
        self.action_mask_key = None if egreedy is None else egreedy.action_mask_key
        self.n_actions = int(n_actions)
        self.params = _acting_params(actor, loss, params)
        self.generators = generators
        self.members, self.k = len(generators), int(worlds_per_member)
        self.epsilon = torch.zeros(self.members, dtype=torch.float64)
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)
        self._vmapped = torch.vmap(self._member_values, (0, 0))

    def _member_values(self, params: TensorDictBase, td: TensorDictBase) -> TensorDictBase:
        with params.to_module(self.value_network):
            return self.value_network(td)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.shape
        worlds = self.members * self.k
        if shape.numel() != worlds:
            raise ValueError(
                f"the input has batch size {tuple(shape)}; expected {worlds} worlds "
                f"({self.members} members x {self.k} worlds each)"
            )
        network_input = tensordict.select(*self.value_network.in_keys, strict=False)
        if self.members == 1:  # vmap's per-op overhead buys nothing for one member
            out = self._member_values(self.params[0], network_input)
        else:
            out = self._vmapped(self.params, network_input.reshape(self.members, self.k))
        tensordict.update(out.reshape(shape).select(*self.value_network.out_keys, strict=False))
        self.selector(tensordict)
        if exploration_type() in (ExplorationType.RANDOM, None):
            self._explore(tensordict)
        if self.record_action is not None:
            self.record_action(tensordict)
        return tensordict

    def _explore(self, tensordict: TensorDictBase) -> None:
        action = tensordict.get(self.action_key)  # [*shape, N]
        flat = action.reshape(self.members, self.k, -1)
        mask = None
        if self.action_mask_key is not None:
            mask = tensordict.get(self.action_mask_key).reshape(self.members, self.k, flat.shape[-1], -1)
        explored = []
        for s, generator in enumerate(self.generators):
            coins = torch.rand(flat.shape[1:], generator=generator) < float(self.epsilon[s])
            if mask is None:
                random = torch.randint(self.n_actions, flat.shape[1:], generator=generator)
            else:
                weights = mask[s].reshape(-1, mask.shape[-1]).to(torch.float)
                random = torch.multinomial(weights, 1, generator=generator).view(flat.shape[1:])
            explored.append(torch.where(coins, random, flat[s]))
        tensordict.set(self.action_key, torch.stack(explored).reshape(action.shape))


def _acting_params(actor: EpsilonGreedyActor, loss: torch.nn.Module, params: TensorDictBase) -> TensorDict:
    """The slices of the stacked loss ``params`` that ``actor.value_network`` reads, keyed as its
    own parameters: each actor parameter is the loss parameter that shares its storage."""
    own = TensorDict.from_module(actor.value_network)
    by_storage = {v.data_ptr(): k for k, v in loss.value_network_params.items(True, True)}
    acting = {}
    for key, value in own.items(True, True):
        if value.data_ptr() not in by_storage:
            raise ValueError(
                f"the actor's parameter {key} is none of the loss's; expected the loss built with actor"
            )
        acting[key] = params.get(by_storage[value.data_ptr()]).detach()
    return TensorDict(acting, batch_size=params.shape[:1])
