"""Cooperative matrix games as one-step TorchRL envs: known-outcome tests for coordination.

The climbing game (Claus & Boutilier, 1998) is the classic case where value factorisation
without pairwise terms fails: under uniformly random joint actions a VDN-like sum of
per-agent utilities prefers the safe joint action (2, 2) (value 5), while the optimum (0, 0)
(value 11) needs a payoff term between the two agents.

The env follows c3f's env conventions (see :mod:`c3f.envs`): one group ``"agents"`` with
``observation`` and ``action_mask``, a root ``state`` and a root team ``reward``. Every episode
is one step long and ends ``terminated``.

Examples:
    >>> import torch
    >>> from c3f.envs.matrix_games import MatrixGameEnv, CLIMBING_PAYOFF
    >>> env = MatrixGameEnv(CLIMBING_PAYOFF, batch_size=[4])
    >>> td = env.reset()
    >>> td["agents", "action"] = torch.zeros(4, 2, dtype=torch.long)
    >>> env.step(td)["next", "reward"].squeeze(-1)
    tensor([11., 11., 11., 11.])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = [
    "CLIMBING_PAYOFF",
    "PENALTY_PAYOFF",
    "MatrixGame",
    "MatrixGameEnv",
    "SEQUENCES",
    "TASKS",
    "make_env",
]

#: Claus & Boutilier (1998) climbing game; row = agent 0's action, column = agent 1's.
CLIMBING_PAYOFF = ((11.0, -30.0, 0.0), (-30.0, 7.0, 6.0), (0.0, 0.0, 5.0))
#: Claus & Boutilier (1998) penalty game with k = -10.
PENALTY_PAYOFF = ((10.0, 0.0, -10.0), (0.0, 2.0, 0.0), (-10.0, 0.0, 10.0))


@dataclass(frozen=True)
class MatrixGame:
    """A two-agent cooperative matrix game: ``payoff[a_0][a_1]`` is the team reward."""

    payoff: tuple[tuple[float, ...], ...]


TASKS = {"climbing": MatrixGame(CLIMBING_PAYOFF), "penalty": MatrixGame(PENALTY_PAYOFF)}
SEQUENCES = {"climbing": (("climbing",), "climbing"), "penalty": (("penalty",), "penalty")}


def make_env(config: MatrixGame, **kwargs) -> MatrixGameEnv:
    """Registry hook: the env of a :class:`MatrixGame` config."""
    return MatrixGameEnv(config.payoff, **kwargs)


class MatrixGameEnv(EnvBase):
    """A one-step, two-agent cooperative matrix game with a shared team reward.

    Args:
        payoff: ``A x A`` team rewards, ``payoff[a_0][a_1]``.

    Keyword Args:
        batch_size: batch of independent games (default: unbatched).
        device: torch device of the env's tensors.
    """

    group = "agents"
    #: every game is one step long
    max_steps = 1

    def __init__(
        self,
        payoff: Sequence[Sequence[float]] | torch.Tensor,
        *,
        batch_size: Sequence[int] | int | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        super().__init__(device=device, batch_size=torch.Size(batch_size or ()))
        payoff = torch.as_tensor(payoff, dtype=torch.float32, device=self.device)
        if payoff.ndim != 2 or payoff.shape[0] != payoff.shape[1] or payoff.shape[0] < 1:
            raise ValueError(
                f"payoff has shape {tuple(payoff.shape)}; expected a square (A, A) matrix with A >= 1"
            )
        self.payoff = payoff
        self.n_agents, self.n_actions = 2, payoff.shape[0]
        self._make_specs()

    def _make_specs(self) -> None:
        b, n, a = self.batch_size, self.n_agents, self.n_actions
        self.observation_spec = Composite(
            {
                self.group: Composite(
                    observation=Unbounded((*b, n, 1), device=self.device),
                    action_mask=Categorical(2, (*b, n, a), dtype=torch.bool, device=self.device),
                    shape=(*b, n),
                ),
                "state": Unbounded((*b, 1), device=self.device),
            },
            shape=b,
        )
        self.action_spec = Composite(
            {self.group: Composite(action=Categorical(a, (*b, n), device=self.device), shape=(*b, n))},
            shape=b,
        )
        self.reward_spec = Composite(reward=Unbounded((*b, 1), device=self.device), shape=b)
        self.done_spec = Composite(
            {
                k: Categorical(2, (*b, 1), dtype=torch.bool, device=self.device)
                for k in ("done", "terminated", "truncated")
            },
            shape=b,
        )

    def _observation(self) -> TensorDict:
        b, n, a = self.batch_size, self.n_agents, self.n_actions
        return TensorDict(
            {
                self.group: TensorDict(
                    observation=torch.ones(*b, n, 1, device=self.device),
                    action_mask=torch.ones(*b, n, a, dtype=torch.bool, device=self.device),
                    batch_size=(*b, n),
                ),
                "state": torch.ones(*b, 1, device=self.device),
            },
            batch_size=b,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # The game is stateless: a partial reset (``"_reset"``) and a full one give the same output.
        out = self._observation()
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((self.group, "action"))
        if action.shape != (*self.batch_size, self.n_agents):
            raise ValueError(
                f"('{self.group}', 'action') has shape {tuple(action.shape)}; expected {(*self.batch_size, self.n_agents)}"
            )
        if ((action < 0) | (action >= self.n_actions)).any():
            raise ValueError(
                f"('{self.group}', 'action') has values outside [0, {self.n_actions}): {action.tolist()}"
            )
        out = self._observation()
        true = torch.ones(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        out.update(
            {
                "reward": self.payoff[action[..., 0], action[..., 1]].unsqueeze(-1),
                "done": true,
                "terminated": true.clone(),
                "truncated": ~true,
            }
        )
        return out

    def _set_seed(self, seed: int | None) -> None:
        # Deterministic game: nothing to seed.
        return None

    def set_world_seeds(self, seeds: list[int]) -> None:
        """Nothing to seed (see :func:`c3f.envs.conventions.seed_worlds`)."""
        return None
