"""RODE's networks (Wang et al., ICLR 2021, "RODE: Learning Roles to Decompose Multi-Agent Tasks";
``TonghanWang/RODE``): action representations, roles as restricted action spaces, a role selector.

* :class:`ActionModel`: action representations ``e_a`` (``action_latent_dim``, 20) learned by
  predicting, from an agent's observation, its action's representation and the other agents'
  actions, its next observation and the team reward (RODE's ``ObsRewardEncoder``).
* :func:`kmeans` and :func:`role_action_spaces`: the representations clustered into roles, each
  a restricted action space, with RODE's rule for SMAC's action layout or the plain clusters.
* :class:`RODEAgents`: per agent, two GRU histories (RODE's agent and role agent); every role's
  action values ``Q_k(tau, a) = (W_k h) . e_a`` (``DotRole``) and the role values
  ``Q^beta(tau, k) = MLP(h^beta) . z_k`` (``DotSelector``, ``z_k`` the mean representation of the
  role's actions). The representations, role latents, role action spaces and which roles exist
  are buffers of the network, so a run's checkpoint, a transfer's initial parameters and an
  evaluation's loaded parameters all carry the roles.
* :class:`RoleSelector` and :class:`RoleActionValues`: acting. Every ``role_interval`` steps (and
  at an episode's start) each agent picks a role, epsilon-greedily over the existing roles; in
  between it keeps it. Its action values are those of its role, its greedy action is restricted
  to the role's action space (within the available actions; an agent whose role leaves it no
  available action chooses among all available ones, where RODE falls back to a random one).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type

from c3f.modules.encoder import MultiAgentGRUEncoder

__all__ = [
    "ROLE_SPACE_RULES",
    "ActionModel",
    "RODEAgents",
    "RoleActionValues",
    "RoleSelector",
    "actions_in_no_role",
    "kmeans",
    "other_agents_actions",
    "role_action_spaces",
]

#: How clusters of actions become role action spaces (see :func:`role_action_spaces`).
ROLE_SPACE_RULES = ("smac", "clusters")


def other_agents_actions(one_hot: torch.Tensor) -> torch.Tensor:
    """``[*B, N, (N - 1) * A]``: for every agent, the other agents' one-hot actions in slot order.

    Examples:
        >>> a = torch.eye(3)[torch.tensor([[0, 1, 2]])]  # 3 agents, 3 actions
        >>> other_agents_actions(a)[0, 1].tolist()
        [1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    """
    n = one_hot.shape[-2]
    others = torch.tensor([[j for j in range(n) if j != i] for i in range(n)], dtype=torch.long)
    return one_hot[..., others.reshape(-1), :].reshape(*one_hot.shape[:-2], n, (n - 1) * one_hot.shape[-1])


class ActionModel(nn.Module):
    """RODE's action encoder: ``e_a = MLP(onehot(a))``, and the predictions it is trained by,
    ``o'_i, r = decoders(MLP([o_i, other agents' actions]), e_{a_i})``.

    Args:
        observation_size: F.
        n_actions: A.
        n_agents: N (the other agents' actions are an input).

    Keyword Args:
        action_latent_dim: d, the representation size (RODE: 20).
        state_latent_dim: the encoders' width (RODE: 32).
    """

    def __init__(
        self,
        observation_size: int,
        n_actions: int,
        n_agents: int,
        *,
        action_latent_dim: int,
        state_latent_dim: int,
    ) -> None:
        super().__init__()
        w = state_latent_dim
        self.n_actions = n_actions
        self.obs_encoder = nn.Sequential(
            nn.Linear(observation_size + n_actions * (n_agents - 1), 2 * w), nn.ReLU(), nn.Linear(2 * w, w)
        )
        self.action_encoder = nn.Sequential(
            nn.Linear(n_actions, 2 * w), nn.ReLU(), nn.Linear(2 * w, action_latent_dim)
        )
        self.obs_decoder = nn.Sequential(
            nn.Linear(w + action_latent_dim, w), nn.ReLU(), nn.Linear(w, observation_size)
        )
        self.reward_decoder = nn.Sequential(nn.Linear(w + action_latent_dim, w), nn.ReLU(), nn.Linear(w, 1))

    def representations(self) -> torch.Tensor:
        """``[A, d]``: every action's representation ``e_a``."""
        eye = torch.eye(self.n_actions, device=self.obs_encoder[0].weight.device)
        return self.action_encoder(eye)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictions ``(next observation [*B, N, F], reward [*B, N])`` from the observations
        ``[*B, N, F]`` and the actions taken ``[*B, N]``."""
        one_hot = nn.functional.one_hot(action, self.n_actions).to(observation.dtype)
        latent = self.obs_encoder(torch.cat([observation, other_agents_actions(one_hot)], -1))
        x = torch.cat([latent, self.action_encoder(one_hot)], -1)
        return self.obs_decoder(x), self.reward_decoder(x).squeeze(-1)


def kmeans(points: torch.Tensor, k: int, *, iterations: int = 100, seed: int = 0) -> torch.Tensor:
    """Lloyd's k-means with k-means++ seeding: the cluster of every point ``[P]`` (``points [P, d]``).

    Deterministic for a ``seed`` (its own generator; the global RNG is not touched). A cluster that
    loses all its points keeps its centre, so fewer than ``k`` clusters may be used.

    Examples:
        >>> x = torch.tensor([[0.0], [0.1], [5.0], [5.2]])
        >>> labels = kmeans(x, 2)
        >>> bool(labels[0] == labels[1]) and bool(labels[2] == labels[3]) and bool(labels[0] != labels[2])
        True
    """
    if not 1 <= k <= points.shape[0]:
        raise ValueError(f"k={k!r}; expected an int in [1, {points.shape[0]}] (the number of points)")
    generator = torch.Generator().manual_seed(seed)
    points = points.detach().double().cpu()
    centres = points[torch.randint(points.shape[0], (1,), generator=generator)]
    while centres.shape[0] < k:  # k-means++: the next centre drawn by squared distance
        d2 = torch.cdist(points, centres).min(1).values.pow(2)
        pick = torch.multinomial(d2 / d2.sum(), 1, generator=generator) if d2.sum() > 0 else torch.tensor([0])
        centres = torch.cat([centres, points[pick]])
    labels = torch.cdist(points, centres).argmin(1)
    for _ in range(iterations):
        for j in range(k):
            if bool((labels == j).any()):
                centres[j] = points[labels == j].mean(0)
        new = torch.cdist(points, centres).argmin(1)
        if torch.equal(new, labels):
            break
        labels = new
    return labels


def role_action_spaces(labels: torch.Tensor, n_clusters: int, rule: str) -> torch.Tensor:
    """``[R, A]`` 0/1 role action spaces from the clusters of the ``A`` actions.

    * ``"smac"``: RODE's rule for SMAC's action layout (0 no-op, 1 stop, 2-5 moves, 6+ attacks):
      a cluster with two actions besides no-op and stop is a role as it is; one with three or
      more gets no-op, stop and the moves added; no-op joins every role (RODE's
      ``update_role_action_spaces``).
    * ``"clusters"``: every non-empty cluster is a role.

    Either way, with fewer than three roles the first two are repeated (RODE's rule): the
    network starts with three roles, and the replay's role indices 0-2 must stay roles.

    Examples:
        >>> labels = torch.tensor([0, 0, 1, 1, 1, 1, 2, 2, 2])  # no-op/stop, moves, attacks
        >>> spaces = role_action_spaces(labels, 3, "smac").int().tolist()
        >>> spaces[0], spaces[1], spaces[2:] == spaces[:2]
        ([1, 1, 1, 1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 1, 1, 1, 1], True)
    """
    if rule not in ROLE_SPACE_RULES:
        raise ValueError(f"rule={rule!r}; expected one of {ROLE_SPACE_RULES}")
    clusters = [(labels == j).double() for j in range(n_clusters)]
    spaces = [c for c in clusters if c.sum() > 0] if rule == "clusters" else _smac_spaces(clusters)
    while len(spaces) < 3:
        spaces.extend([s.clone() for s in spaces[:2]])
    return torch.stack(spaces)


def actions_in_no_role(role_spaces: torch.Tensor, role_active: torch.Tensor) -> list[int]:
    """The actions that no existing role may take, from :class:`RODEAgents`' ``role_spaces [R, A]``
    and ``role_active [R]`` buffers (of a checkpoint, say). An agent's greedy action is in its
    role's space unless that allows none of its available actions (see :class:`RoleActionValues`),
    so a greedy agent takes these actions only then. A live agent can always stop, so in a role
    that holds stop (under the "smac" rule, every role made from three or more actions) it never
    attacks an enemy whose attack is among them (the rule drops the clusters of a single attack).

    Examples:
        >>> spaces = torch.tensor([[1.0, 1, 0, 0], [1, 0, 1, 0], [1, 1, 1, 1]])
        >>> actions_in_no_role(spaces, torch.tensor([1.0, 1, 0]))  # the third role does not exist
        [3]
    """
    if role_spaces.dim() != 2 or role_active.shape != role_spaces.shape[:1]:
        raise ValueError(
            f"role_spaces of shape {tuple(role_spaces.shape)} and role_active of shape "
            f"{tuple(role_active.shape)}; expected [R, A] and [R]"
        )
    covered = (role_spaces[role_active > 0.5] > 0.5).any(0)
    return [int(a) for a in torch.nonzero(~covered).flatten()]


def _smac_spaces(clusters: list[torch.Tensor]) -> list[torch.Tensor]:
    spaces = []
    for cluster in clusters:
        rest = cluster.clone()
        rest[:2] = 0.0
        if rest.sum() == 2:
            spaces.append(cluster.clone())
        elif rest.sum() >= 3:
            rest[:6] = 1.0
            spaces.append(rest)
    if not spaces:  # (RODE would fail here: no cluster beyond no-op and stop) one role of every action
        spaces.append(torch.ones_like(clusters[0]))
    for space in spaces:
        space[0] = 1.0
    return spaces


class RODEAgents(TensorDictModuleBase):
    """Every agent's role values and its action values under every role, from two GRU histories.

    Reads the observations, previous actions, both recurrent states and ``is_init``; writes
    ``(group, "role_value")`` ``[*B, N, R]`` (``-inf`` for the role slots no role fills) and
    ``(group, "role_action_values")`` ``[*B, N, R, A]`` and the next recurrent states. Weights are
    shared by the agents (no agent id), as the other c3f agents'.

    Buffers (in the parameters TensorDict, see the module doc): ``action_repr [A, d]``,
    ``role_latent [R, d]``, ``role_spaces [R, A]`` (0/1), ``role_active [R]`` (0/1). Before the
    roles are clustered they are RODE's start: ``min(3, R)`` roles of every action, every
    representation and latent all ones (so every action has the same value until then: RODE's
    first phase learns the representations, acting uniformly).

    Args:
        observation_size: F.
        n_actions: A.

    Keyword Args:
        hidden_size: GRU size of both histories (RODE: 64).
        last_action: feed the previous action to both encoders.
        max_roles: R, the role slots (at least the clusters, and 3).
        action_latent_dim: d.
        group: the agent group.
    """

    def __init__(
        self,
        observation_size: int,
        n_actions: int,
        *,
        hidden_size: int,
        last_action: bool,
        max_roles: int,
        action_latent_dim: int,
        group: str = "agents",
    ) -> None:
        super().__init__()
        prev = n_actions if last_action else None
        self.encoder = MultiAgentGRUEncoder(
            observation_size, hidden_size=hidden_size, n_actions=prev, group=group
        )
        self.role_encoder = MultiAgentGRUEncoder(
            observation_size,
            hidden_size=hidden_size,
            n_actions=prev,
            group=group,
            hidden_key=(group, "role_rnn_hidden"),
            out_key=(group, "role_history"),
        )
        self.role_query = nn.Sequential(
            nn.Linear(hidden_size, 2 * hidden_size), nn.ReLU(), nn.Linear(2 * hidden_size, action_latent_dim)
        )
        self.role_keys = nn.Linear(hidden_size, max_roles * action_latent_dim)  # every role's W_k, stacked
        self.register_buffer("action_repr", torch.ones(n_actions, action_latent_dim))
        self.register_buffer("role_latent", torch.ones(max_roles, action_latent_dim))
        self.register_buffer("role_spaces", torch.ones(max_roles, n_actions))
        active = torch.zeros(max_roles)
        active[: min(3, max_roles)] = 1.0
        self.register_buffer("role_active", active)
        self.n_actions, self.max_roles, self.group = n_actions, max_roles, group
        self.last_action_key = self.encoder.last_action_key
        self.hidden_key = self.encoder.hidden_key
        self.hidden_keys = (self.encoder.hidden_key, self.role_encoder.hidden_key)
        self.role_value_key = (group, "role_value")
        self.role_action_values_key = (group, "role_action_values")
        self.in_keys = list(dict.fromkeys([*self.encoder.in_keys, *self.role_encoder.in_keys]))
        self.out_keys = [
            self.role_value_key,
            self.role_action_values_key,
            *dict.fromkeys([*self.encoder.out_keys, *self.role_encoder.out_keys]),
        ]

    def make_primer(self, n_agents: int) -> TensorDictPrimer:
        """The env transform that adds, at reset, both zero recurrent states (and the previous
        action), the held role and the role clock ``"role_clock"`` ``[*B, 1]`` (0: choose now)."""
        group, hidden = self.group, self.encoder.hidden_size
        spec = Composite({group: Composite(shape=(n_agents,))})
        for key in self.hidden_keys:
            spec[key] = Unbounded((n_agents, hidden))
        if self.last_action_key is not None:
            spec[self.last_action_key] = Unbounded((n_agents, self.n_actions))
        spec[group, "role"] = Unbounded((n_agents,), dtype=torch.int64)
        spec["role_clock"] = Unbounded((1,), dtype=torch.int64)
        return TensorDictPrimer(spec, reset_key="_reset", expand_specs=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.encoder(tensordict)
        self.role_encoder(tensordict)
        h = tensordict.get(self.encoder.out_key)  # [*B, N, H]
        h_role = tensordict.get(self.role_encoder.out_key)
        role_value = self.role_query(h_role) @ self.role_latent.T  # [*B, N, R]
        role_value = role_value.masked_fill(self.role_active <= 0.5, float("-inf"))
        keys = self.role_keys(h).unflatten(-1, (self.max_roles, -1))  # [*B, N, R, d]
        tensordict.set(self.role_value_key, role_value)
        tensordict.set(self.role_action_values_key, keys @ self.action_repr.T)  # [*B, N, R, A]
        return tensordict


class RoleSelector(TensorDictModuleBase):
    """Writes the role every agent acts under, ``(group, "role")`` ``[*B, N]``, and the root flag
    ``"role_selected"`` ``[*B, 1]`` (a role was chosen at this step): at an episode's first step
    and every ``role_interval`` steps after (when the clock ``"role_clock"`` is 0) the greedy role
    over the existing ones (under the collectors' exploration, a uniformly random existing role
    with probability epsilon), else the role held from the step before. The next step's held
    role and clock go to ``"next"``.

    Args:
        role_interval: c, the steps between role choices (RODE: 5).
        epsilon: the exploration rate, a 0-dim tensor shared with the action exploration (RODE
            anneals the role and action epsilons on the same schedule).
        group: the agent group.
    """

    def __init__(self, role_interval: int, epsilon: torch.Tensor, *, group: str = "agents") -> None:
        super().__init__()
        self.role_interval = role_interval
        self.register_buffer("eps", epsilon)  # the EGreedyModule's own tensor, not a copy
        self.role_value_key, self.role_key = (group, "role_value"), (group, "role")
        self.in_keys = [self.role_value_key, self.role_key, "role_clock"]
        self.out_keys = [self.role_key, "role_selected", ("next", "role_clock"), ("next", group, "role")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = tensordict.get(self.role_value_key)  # [*B, N, R]
        clock = tensordict.get("role_clock")  # [*B, 1]; the primer resets it to 0 with the episode
        select = clock == 0
        role = value.argmax(-1)
        if exploration_type() in (ExplorationType.RANDOM, None):
            existing = torch.isfinite(value).to(value.dtype)
            random_role = torch.multinomial(existing.reshape(-1, existing.shape[-1]), 1).view(role.shape)
            explore = torch.rand(role.shape, device=role.device) < self.eps
            role = torch.where(explore, random_role, role)
        role = torch.where(select, role, tensordict.get(self.role_key))
        tensordict.set(self.role_key, role)
        tensordict.set("role_selected", select)
        tensordict.set(("next", "role_clock"), (clock + 1) % self.role_interval)
        tensordict.set(("next", *self.role_key), role)
        return tensordict


class RoleActionValues(TensorDictModuleBase):
    """Every agent's action values under its role, ``(group, "action_value")`` ``[*B, N, A]``, and
    the actions its greedy choice may take, ``(group, "role_action_mask")``: its role's action
    space within the available actions (all available ones where that leaves none).

    Args:
        agents: the :class:`RODEAgents` (their ``role_spaces`` buffer).
        action_mask_key: the env's available actions, or None.
    """

    def __init__(self, agents: RODEAgents, action_mask_key: NestedKey | None) -> None:
        super().__init__()
        group = agents.group
        self.agents_ref = [agents]  # a reference, not a submodule (its parameters are the agents')
        self.role_key, self.values_key = (group, "role"), agents.role_action_values_key
        self.action_mask_key = action_mask_key
        self.out_key, self.mask_key = (group, "action_value"), (group, "role_action_mask")
        self.in_keys = [self.role_key, self.values_key, *([action_mask_key] if action_mask_key else [])]
        self.out_keys = [self.out_key, self.mask_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        role = tensordict.get(self.role_key)  # [*B, N]
        values = tensordict.get(self.values_key)  # [*B, N, R, A]
        index = role[..., None, None].expand(*role.shape, 1, values.shape[-1])
        tensordict.set(self.out_key, values.gather(-2, index).squeeze(-2))
        in_role = self.agents_ref[0].role_spaces[role] > 0.5  # [*B, N, A]
        available = tensordict.get(self.action_mask_key) if self.action_mask_key else torch.ones_like(in_role)
        allowed = in_role & available
        allowed = torch.where(allowed.any(-1, keepdim=True), allowed, available)
        tensordict.set(self.mask_key, allowed)
        return tensordict
