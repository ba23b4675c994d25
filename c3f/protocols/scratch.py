"""From scratch: the algorithm trained on the meta-testing task alone, from a random init, for the
fine-tuning budget (what the others' prior training is worth)."""

from __future__ import annotations

from c3f.meta.learner import MetaLearner
from c3f.meta.population_learner import PopulationMetaLearner
from c3f.protocols.common import Protocol, ProtocolResult

__all__ = ["FromScratch"]


class FromScratch(Protocol):
    """A random init of the learner's seed (not the meta-training runs' common init), fine-tuned."""

    name = "scratch"
    test_phase = "scratch_test"

    def run(self, learner: MetaLearner) -> ProtocolResult:
        start = learner.initial_params(scratch=True)
        return ProtocolResult(self.label, [], start, learner.fine_tune(start, self.test_phase))

    def run_population(self, population: PopulationMetaLearner) -> list[ProtocolResult]:
        starts = population.initial_params(scratch=True)
        tests = population.fine_tune(starts, self.test_phase)
        return [
            ProtocolResult(self.label, [], start, test) for start, test in zip(starts, tests, strict=True)
        ]
