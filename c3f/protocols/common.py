"""What a protocol is: phases of the meta-learner composed into one comparison arm of Table I.

The phases are :class:`~c3f.meta.MetaLearner`'s (train on a sub-task, meta-train, meta-update,
fine-tune and evaluate on the meta-testing task); a protocol says which of them run, in which
order, from which parameters, and returns a typed :class:`ProtocolResult`; :meth:`Protocol.run_population`
composes the same phases of a :class:`~c3f.meta.PopulationMetaLearner`, one result per seed. Every protocol
fine-tunes with the learner's ``fine_tune_algorithm`` and fine-tuning seed, on the same
evaluation worlds, so their curves compare one start against another and nothing else. Adding a
protocol is one new file and one registry entry.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from tensordict import TensorDict

from c3f.meta.learner import FineTuneResult, MetaLearner
from c3f.meta.training import RunResult

if TYPE_CHECKING:
    from c3f.meta.population_learner import PopulationMetaLearner

__all__ = ["Method", "Protocol", "ProtocolResult"]


@dataclass
class ProtocolResult:
    """What a protocol produced.

    Attributes:
        protocol: the protocol's label (e.g. ``"c3f-maml"``, ``"transfer"``).
        train_results: the training runs before fine-tuning (meta-training sub-tasks, the
            transfer chain, the joint run; empty from scratch).
        start_params: the parameters fine-tuning starts from.
        test: the fine-tuning and its greedy evaluations on the meta-testing task.
    """

    protocol: str
    train_results: list[RunResult]
    start_params: TensorDict
    test: FineTuneResult


class Protocol(abc.ABC):
    """Base of every protocol: :meth:`run` on a :class:`~c3f.meta.MetaLearner` (which holds the
    task sequence, the algorithm, the budgets, the seed and the checkpoint directory)."""

    #: The registry name.
    name: ClassVar[str]

    @property
    def label(self) -> str:
        """The name of this configuration of the protocol (its result's ``protocol``)."""
        return self.name

    @property
    @abc.abstractmethod
    def test_phase(self) -> str:
        """The checkpoint name of this protocol's fine-tuning (``<test_phase>.pt`` and
        ``<test_phase>_evals.pt`` under the learner's ``checkpoints/``; see
        :func:`~c3f.meta.learner.saved_evaluations`)."""

    @abc.abstractmethod
    def run(self, learner: MetaLearner) -> ProtocolResult:
        """Runs the protocol (resuming what ``learner.workdir`` holds)."""

    @abc.abstractmethod
    def run_population(self, population: PopulationMetaLearner) -> list[ProtocolResult]:
        """Runs the protocol for every seed of ``population`` at once (resuming what its
        ``workdir`` holds); one result per seed, each what :meth:`run` composes for one seed."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


@dataclass(frozen=True)
class Method:
    """One arm of a comparison (a row of Table I, a line of Fig. 6): an algorithm trained by a
    protocol.

    Attributes:
        algorithm: a :data:`c3f.algorithms.ALGORITHMS` name.
        protocol: a :data:`c3f.protocols.PROTOCOLS` name.
        mode: the meta-update of the ``"c3f"`` protocol (``"maml"``, ``"fomaml"``, ``"reptile"``,
            ``"mean"``); None for the other protocols.

    Examples:
        >>> Method("dcg", "c3f", "reptile").make_protocol().label
        'c3f-reptile'
    """

    algorithm: str
    protocol: str
    mode: str | None = None

    def make_protocol(self) -> Protocol:
        """The protocol of this arm."""
        from c3f.protocols import make_protocol  # the registry imports this module

        return (
            make_protocol(self.protocol)
            if self.mode is None
            else make_protocol(self.protocol, mode=self.mode)
        )
