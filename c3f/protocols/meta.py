"""C3F: meta-training, the meta-update, meta-testing (paper Fig. 2), with MAML, first-order MAML
or Reptile; the meta-training runs are shared by the three (same checkpoints)."""

from __future__ import annotations

from c3f.meta.learner import MetaLearner
from c3f.meta.maml import MetaMode
from c3f.protocols.common import Protocol, ProtocolResult

__all__ = ["MetaLearning"]


class MetaLearning(Protocol):
    """C3F: one run per meta-training sub-task from a common init, the meta-update of ``mode``
    into the meta policy, fine-tuned on the meta-testing task.

    Args:
        mode: ``"maml"`` (C3F), ``"fomaml"`` or ``"reptile"`` (its ablations).
    """

    name = "c3f"

    def __init__(self, mode: MetaMode | str = MetaMode.MAML) -> None:
        self.mode = MetaMode(mode)
        if self.mode is MetaMode.MULTITASK:
            raise ValueError(
                "mode='multitask'; expected 'maml', 'fomaml' or 'reptile' (multitask is its own protocol)"
            )

    @property
    def label(self) -> str:
        return f"c3f-{self.mode.value}"

    def __repr__(self) -> str:
        return f"MetaLearning(mode={self.mode.value!r})"

    def run(self, learner: MetaLearner) -> ProtocolResult:
        learner.check_meta_batches(self.mode)  # before hours of meta-training, not after
        results = learner.meta_train(joint=False)
        theta = learner.meta_update(results, mode=self.mode)
        # MAML's fine-tuning keeps MetaLearner.run's checkpoint name; the ablations get their own.
        name = "meta_test" if self.mode is MetaMode.MAML else f"meta_test_{self.mode.value}"
        return ProtocolResult(self.label, results, theta, learner.fine_tune(theta, name))
