"""Sequential transfer (the paper's baselines): the algorithm trained on the meta-training tasks in
turn, each run starting from the last one's parameters, then fine-tuned on the meta-testing task."""

from __future__ import annotations

from c3f.meta.learner import TRANSFER_TEST, MetaLearner
from c3f.meta.population_learner import PopulationMetaLearner
from c3f.protocols.common import Protocol, ProtocolResult

__all__ = ["SequentialTransfer"]


class SequentialTransfer(Protocol):
    """DCG-transfer, QMIX-transfer, ...: :meth:`~c3f.meta.MetaLearner.sequential_transfer`."""

    name = "transfer"
    test_phase = TRANSFER_TEST  # the learner's sequential_transfer names it

    def run(self, learner: MetaLearner) -> ProtocolResult:
        out = learner.sequential_transfer()
        start = out.train_results[-1].params
        return ProtocolResult(self.label, out.train_results, start, out.test)

    def run_population(self, population: PopulationMetaLearner) -> list[ProtocolResult]:
        return [
            ProtocolResult(self.label, out.train_results, out.train_results[-1].params, out.test)
            for out in population.sequential_transfer()
        ]
