"""The protocols of the paper's comparisons, as modules composed from the meta-learner's phases.

:data:`PROTOCOLS` names them: ``c3f`` (:class:`MetaLearning`, with ``mode`` ``maml`` / ``fomaml``
/ ``reptile`` / ``mean``), ``transfer`` (:class:`SequentialTransfer`), ``multitask``
(:class:`MultitaskFineTune`) and ``scratch`` (:class:`FromScratch`). Every one runs with any
algorithm of :mod:`c3f.algorithms`: "C3F with QMIX" is ``MetaLearning().run(learner)`` on a
learner built with QMIX.

Examples:
    >>> from c3f.algorithms import DCG, DCGConfig
    >>> from c3f.envs import task_sequence
    >>> from c3f.meta import MetaLearner, MetaRates, TrainerConfig
    >>> learner = MetaLearner(task_sequence("matrix", "climbing"), DCG(DCGConfig(hidden_size=8)),
    ...                       trainer=TrainerConfig(batch_episodes=2, buffer_episodes=8),
    ...                       rates=MetaRates(alpha=0.1, beta=0.5), meta_train_episodes=4,
    ...                       support_batch_episodes=2, query_batch_episodes=2,
    ...                       meta_test_episodes=2, eval_every=1, eval_episodes=1, seed=0)
    >>> [make_protocol(name).run(learner).test.eval_at for name in ("c3f", "scratch")]
    [[0, 1, 2], [0, 1, 2]]
"""

from c3f.protocols.common import Method, Protocol, ProtocolResult
from c3f.protocols.meta import MetaLearning
from c3f.protocols.multitask import MultitaskFineTune
from c3f.protocols.scratch import FromScratch
from c3f.protocols.transfer import SequentialTransfer

__all__ = [
    "PROTOCOLS",
    "FromScratch",
    "Method",
    "MetaLearning",
    "MultitaskFineTune",
    "Protocol",
    "ProtocolResult",
    "SequentialTransfer",
    "make_protocol",
]

#: Every protocol by its name.
PROTOCOLS: dict[str, type[Protocol]] = {
    cls.name: cls for cls in (MetaLearning, SequentialTransfer, MultitaskFineTune, FromScratch)
}


def make_protocol(name: str, **kwargs: object) -> Protocol:
    """The protocol ``name`` (e.g. ``make_protocol("c3f", mode="reptile")``)."""
    if name not in PROTOCOLS:
        raise ValueError(f"name={name!r}; expected one of {list(PROTOCOLS)}")
    return PROTOCOLS[name](**kwargs)
