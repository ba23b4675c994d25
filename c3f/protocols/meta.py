"""C3F: meta-training, the meta-update, meta-testing (paper Fig. 2), with MAML, first-order MAML
or Reptile, or none (the mean of the sub-task policies); the meta-training runs are shared by the
four (same checkpoints)."""

from __future__ import annotations

from c3f.meta.learner import META_TEST, MetaLearner
from c3f.meta.maml import MetaMode
from c3f.meta.population_learner import PopulationMetaLearner
from c3f.protocols.common import Protocol, ProtocolResult

__all__ = ["MetaLearning"]


class MetaLearning(Protocol):
    """C3F: one run per meta-training sub-task from a common init, the meta-update of ``mode``
    into the meta policy, fine-tuned on the meta-testing task.

    Args:
        mode: ``"maml"`` (C3F), ``"fomaml"``, ``"reptile"`` or ``"mean"`` (its ablations; ``"mean"``
            fine-tunes the element-wise mean of the sub-task policies, with no meta-update).
    """

    name = "c3f"

    def __init__(self, mode: MetaMode | str = MetaMode.MAML) -> None:
        self.mode = MetaMode(mode)
        if self.mode is MetaMode.MULTITASK:
            raise ValueError(
                "mode='multitask'; expected 'maml', 'fomaml', 'reptile' or 'mean' (multitask is its own protocol)"
            )

    @property
    def label(self) -> str:
        return f"c3f-{self.mode.value}"

    def __repr__(self) -> str:
        return f"MetaLearning(mode={self.mode.value!r})"

    @property
    def test_phase(self) -> str:
        # MAML's fine-tuning keeps MetaLearner.run's checkpoint name; the ablations get their own.
        return META_TEST if self.mode is MetaMode.MAML else f"{META_TEST}_{self.mode.value}"

    def run(self, learner: MetaLearner) -> ProtocolResult:
        learner.check_meta_batches(self.mode)  # before hours of meta-training, not after
        results = learner.meta_train(joint=False)
        theta = learner.meta_update(results, mode=self.mode)
        return ProtocolResult(self.label, results, theta, learner.fine_tune(theta, self.test_phase))

    def run_population(self, population: PopulationMetaLearner) -> list[ProtocolResult]:
        population.check_meta_batches(self.mode)
        results = population.meta_train(joint=False)
        thetas = population.meta_update(results, mode=self.mode)  # each member's own meta-update
        tests = population.fine_tune(thetas, self.test_phase)
        return [ProtocolResult(self.label, *member) for member in zip(results, thetas, tests, strict=True)]
