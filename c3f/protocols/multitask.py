"""Multitask + fine-tune (an ablation of C3F without the meta-update): one network trained on all
meta-training sub-tasks at once, for their total budget, then fine-tuned on the meta-testing task."""

from __future__ import annotations

from c3f.meta.learner import MetaLearner
from c3f.meta.population_learner import PopulationMetaLearner
from c3f.protocols.common import Protocol, ProtocolResult

__all__ = ["MultitaskFineTune"]


class MultitaskFineTune(Protocol):
    """Joint training (episodes alternate between the sub-tasks, one replay buffer), then fine-tuning."""

    name = "multitask"
    test_phase = "multitask_test"

    def run(self, learner: MetaLearner) -> ProtocolResult:
        results = learner.meta_train(joint=True)
        start = results[0].params
        return ProtocolResult(self.label, results, start, learner.fine_tune(start, self.test_phase))

    def run_population(self, population: PopulationMetaLearner) -> list[ProtocolResult]:
        results = population.meta_train(joint=True)
        starts = [runs[0].params for runs in results]
        tests = population.fine_tune(starts, self.test_phase)
        return [ProtocolResult(self.label, *member) for member in zip(results, starts, tests, strict=True)]
