"""Reference implementations and fixtures that tests and benchmarks use.

:func:`fake_dcg_batch` builds a replay batch ``[B, T]`` in the layout :class:`~c3f.objectives.DCGLoss`
reads, for tests of losses and meta-updates written against c3f.

:func:`reference_max_plus` is a straightforward port of the max-plus of the DCG reference
implementation (``wendelinboehmer/dcg``, ``DeepCoordinationGraphMAC.greedy``; see
``reference/dcg.md`` section 2): float64 messages of shape ``(2, B, E, A)``, two directions
computed separately from the previous messages, normalisation by the mean over *all* receiver
actions, beliefs rebuilt with ``index_add_``, and the anytime joint action re-scored with the
float32 joint value after every iteration. It is written for clarity of comparison, not speed.

:class:`RecordingDCG` and :func:`params_equal` serve the trainer tests.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from c3f.algorithms.dcg import DCG

__all__ = [
    "RecordingDCG",
    "fake_dcg_batch",
    "fake_episodes",
    "padded_episodes",
    "params_equal",
    "reference_joint_q",
    "reference_max_plus",
    "stepwise_agent_outputs",
]


class RecordingDCG(DCG):
    """A :class:`~c3f.algorithms.DCG` that keeps the components it built last (``parts``) and counts
    the forward calls of their loss (``loss_calls``)."""

    def build(self, env):
        parts = super().build(env)
        self.parts, self.loss_calls = parts, 0

        def count(*_):
            self.loss_calls += 1

        parts.loss.register_forward_hook(count)
        return parts


def params_equal(a: TensorDict, b: TensorDict) -> bool:
    """Same keys and bit-identical tensors."""
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    return all(torch.equal(a[k], b[k]) for k in a.keys(True, True))


def fake_dcg_batch(
    batch: int,
    time: int,
    n_agents: int,
    n_actions: int,
    observation_size: int,
    state_size: int | None = None,
    dtype: torch.dtype = torch.float32,
) -> TensorDict:
    """A random ``[batch, time]`` replay batch with the keys :class:`~c3f.objectives.DCGLoss` reads.

    Random observations (and states), taken actions and rewards; all actions available; every
    sequence starts an episode (``is_init`` at ``t = 0``) and nothing ends.

    Examples:
        >>> td = fake_dcg_batch(4, 6, n_agents=3, n_actions=5, observation_size=2)
        >>> td["agents", "observation"].shape, td["next", "reward"].shape
        (torch.Size([4, 6, 3, 2]), torch.Size([4, 6, 1]))
    """
    b, t, n = batch, time, n_agents

    def step_entries() -> dict:
        agents = TensorDict(
            {
                "observation": torch.randn(b, t, n, observation_size, dtype=dtype),
                "action_mask": torch.ones(b, t, n, n_actions, dtype=torch.bool),
            },
            [b, t, n],
        )
        return {"agents": agents} | (
            {} if state_size is None else {"state": torch.randn(b, t, state_size, dtype=dtype)}
        )

    is_init = torch.zeros(b, t, 1, dtype=torch.bool)
    is_init[:, 0] = True
    done = torch.zeros(b, t, 1, dtype=torch.bool)
    td = TensorDict(
        {
            **step_entries(),
            "is_init": is_init,
            "next": TensorDict(
                {
                    **step_entries(),
                    "reward": torch.randn(b, t, 1, dtype=dtype),
                    "done": done,
                    "terminated": done.clone(),
                    "truncated": done.clone(),
                },
                [b, t],
            ),
        },
        [b, t],
    )
    td["agents", "action"] = torch.randint(n_actions, (b, t, n))
    return td


def reference_joint_q(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    edges_from: torch.Tensor,
    edges_to: torch.Tensor,
    actions: torch.Tensor,
) -> torch.Tensor:
    """The reference's ``q_values``: ``[B, n, A], [B, E, A, A], [B, n] -> [B]``."""
    value = utilities.gather(-1, actions.unsqueeze(-1)).squeeze(-1).mean(-1)
    if edges_from.numel() == 0:
        return value
    a = payoffs.shape[-1]
    rows = actions[:, edges_from].unsqueeze(-1).unsqueeze(-1).expand(-1, -1, 1, a)
    picked_rows = payoffs.gather(-2, rows).squeeze(-2)  # [B, E, A_to]
    picked = picked_rows.gather(-1, actions[:, edges_to].unsqueeze(-1)).squeeze(-1)
    return value + picked.mean(-1)


def reference_max_plus(
    utilities: torch.Tensor,
    payoffs: torch.Tensor,
    edges_from: torch.Tensor,
    edges_to: torch.Tensor,
    action_mask: torch.Tensor | None = None,
    iterations: int = 8,
    normalize: bool = True,
) -> torch.Tensor:
    """The reference's anytime max-plus: ``[B, n, A], [B, E, A, A] -> [B, n]`` int64."""
    b, n, a = utilities.shape
    n_edges = edges_from.numel()
    f_i = utilities.double() / n
    if n_edges == 0 or iterations == 0:
        if action_mask is not None:
            f_i = f_i.masked_fill(~action_mask, float("-inf"))
        return f_i.argmax(-1)
    f_ij = payoffs.double() / n_edges
    if action_mask is not None:
        f_i = f_i.masked_fill(~action_mask, float("-inf"))
    messages = f_i.new_zeros(2, b, n_edges, a)
    beliefs = f_i.clone()
    best_value = utilities.new_full((b,), float("-inf"))
    best_actions = utilities.new_zeros(b, n, dtype=torch.long)
    for _ in range(iterations):
        joint0 = (beliefs[:, edges_from] - messages[1]).unsqueeze(-1) + f_ij
        joint1 = (beliefs[:, edges_to] - messages[0]).unsqueeze(-1) + f_ij.transpose(-1, -2)
        messages = torch.stack([joint0.max(dim=-2)[0], joint1.max(dim=-2)[0]])
        if normalize:
            messages = messages - messages.mean(dim=-1, keepdim=True)
        beliefs = f_i.clone()
        beliefs.index_add_(1, edges_to, messages[0])
        beliefs.index_add_(1, edges_from, messages[1])
        actions = beliefs.argmax(-1)
        value = reference_joint_q(utilities, payoffs, edges_from, edges_to, actions)
        change = value > best_value
        best_value = torch.where(change, value, best_value)
        best_actions[change] = actions[change]
    return best_actions


def fake_episodes(
    batch: int,
    time: int,
    n_agents: int,
    n_actions: int,
    observation_size: int,
    state_size: int,
    *,
    seed: int = 0,
    pad_from: int | None = None,
) -> TensorDict:
    """``[batch, time]`` whole episodes as the trainer stores them, with random available actions.

    Every sequence starts an episode; episode 0 terminates at its last step, the others are cut
    there by the time limit (done, not terminated); action 0 is always available and the taken
    actions are available ones; ``pad_from``: the steps from there on are padding (mask False).

    Examples:
        >>> td = fake_episodes(2, 4, n_agents=3, n_actions=5, observation_size=2, state_size=6, pad_from=3)
        >>> td["collector", "mask"][0].tolist(), bool(td["agents", "action_mask"].gather(-1, td["agents", "action"].unsqueeze(-1)).all())
        ([True, True, True, False], True)
    """
    g = torch.Generator().manual_seed(seed)
    b, t, n, a = batch, time, n_agents, n_actions

    def agents() -> TensorDict:
        mask = torch.rand(b, t, n, a, generator=g) > 0.3
        mask[..., 0] = True
        obs = torch.randn(b, t, n, observation_size, generator=g)
        return TensorDict({"observation": obs, "action_mask": mask}, [b, t, n])

    now, nxt = agents(), agents()
    now["action"] = torch.multinomial(now["action_mask"].float().view(-1, a), 1, generator=g).view(b, t, n)
    done = torch.zeros(b, t, 1, dtype=torch.bool)
    done[:, -1] = True
    terminated = torch.zeros(b, t, 1, dtype=torch.bool)
    terminated[0, -1] = True
    is_init = torch.zeros(b, t, 1, dtype=torch.bool)
    is_init[:, 0] = True
    valid = torch.ones(b, t, dtype=torch.bool)
    if pad_from is not None:
        valid[:, pad_from:] = False
    step = {"agents": nxt, "state": torch.randn(b, t, state_size, generator=g)}
    step |= {"reward": torch.randn(b, t, 1, generator=g), "done": done, "terminated": terminated}
    return TensorDict(
        {
            "agents": now,
            "state": torch.randn(b, t, state_size, generator=g),
            "is_init": is_init,
            "collector": TensorDict({"mask": valid}, [b, t]),
            "next": TensorDict(step, [b, t]),
        },
        [b, t],
    )


def padded_episodes(
    lengths: list[int],
    time: int,
    n_agents: int,
    n_actions: int,
    observation_size: int,
    *,
    seed: int = 0,
) -> TensorDict:
    """Whole episodes of the given ``lengths`` as a replay stores them, ``[len(lengths), time]``.

    One stream per episode (each step's next observation is the following step's observation, as
    a collector writes them), random available actions (action 0 always), the taken actions
    available; episode 0 terminates at its last real step, the others are cut there by the time
    limit (done, not terminated); after the last real step zeros and all-False action masks, as
    ``tensordict.pad`` leaves them, and ``("collector", "mask")`` False.

    Examples:
        >>> td = padded_episodes([3, 1], 4, n_agents=2, n_actions=3, observation_size=2)
        >>> td["collector", "mask"].sum(-1).tolist(), td["next", "done"].squeeze(-1)[1].tolist()
        ([3, 1], [True, False, False, False])
    """
    if not lengths or any(not 1 <= length <= time for length in lengths):
        raise ValueError(f"lengths={lengths!r}; expected a non-empty list of lengths in [1, {time}]")
    g = torch.Generator().manual_seed(seed)
    b, t, n, a = len(lengths), time, n_agents, n_actions
    valid = torch.arange(t) < torch.tensor(lengths).unsqueeze(-1)  # [b, t]
    stream = torch.randn(b, t + 1, n, observation_size, generator=g)
    available = torch.rand(b, t + 1, n, a, generator=g) > 0.3
    available[..., 0] = True
    real = torch.cat([valid, valid[:, -1:]], 1)
    real[torch.arange(b), torch.tensor(lengths)] = True  # the next observation of the last real step
    stream, available = stream * real[..., None, None], available & real[..., None, None]

    def agents(at: slice) -> TensorDict:
        return TensorDict({"observation": stream[:, at], "action_mask": available[:, at]}, [b, t, n])

    now, nxt = agents(slice(0, t)), agents(slice(1, t + 1))
    taken = torch.multinomial(available[:, :t].clamp(min=1e-9).float().view(-1, a), 1, generator=g)
    now["action"] = taken.view(b, t, n) * valid[..., None]
    last = torch.zeros(b, t, 1, dtype=torch.bool)
    last[torch.arange(b), torch.tensor(lengths) - 1] = True
    terminated = last.clone()
    terminated[1:] = False
    is_init = torch.zeros(b, t, 1, dtype=torch.bool)
    is_init[:, 0] = True
    step = {"agents": nxt, "reward": torch.randn(b, t, 1, generator=g) * valid[..., None]}
    step |= {"done": last, "terminated": terminated, "truncated": last & ~terminated}
    return TensorDict(
        {
            "agents": now,
            "is_init": is_init,
            "collector": TensorDict({"mask": valid}, [b, t]),
            "next": TensorDict(step, [b, t]),
        },
        [b, t],
    )


@torch.no_grad()
def stepwise_agent_outputs(agents, td: TensorDict) -> dict[str, torch.Tensor]:
    """An agent network (:class:`~c3f.modules.agents.AgentNetwork`: GRU or UPDeT agents) run one
    acting step at a time over ``td`` ``[B, T]`` (one episode per row, from a zero state): ``q``,
    ``history`` (the encoder's output) at every step and ``next_q``, ``next_history`` at every
    step's next observation (one step further from the state after that step). An oracle for the
    sequence-mode losses, with the network's current parameters."""
    from torchrl.modules import set_recurrent_mode

    b, t, n = td["agents", "observation"].shape[:3]
    hidden_key = agents.encoder.hidden_key
    next_state = (hidden_key,) if isinstance(hidden_key, str) else tuple(hidden_key)
    out: dict[str, list] = {"q": [], "history": [], "next_q": [], "next_history": []}
    h = torch.zeros(b, n, agents.encoder.hidden_size)
    with set_recurrent_mode(False):
        for step in range(t):
            for prefix, source in (("", td), ("next_", td["next"])):
                entry = TensorDict(
                    {
                        "agents": TensorDict(
                            {"observation": source["agents", "observation"][:, step], "rnn_hidden": h}, [b, n]
                        )
                    },
                    [b],
                )
                result = agents(entry)
                out[prefix + "q"].append(result["agents", "action_value"])
                out[prefix + "history"].append(result[agents.encoder.out_key])
                if not prefix:
                    h = result.get(("next", *next_state))
    return {k: torch.stack(v, 1) for k, v in out.items()}
