"""Meta-learning over DCG parameters: the C3F meta-update (MAML, first-order MAML, Reptile).

:mod:`c3f.meta.maml` holds pure functions over TensorDict parameters (eqs. 4-5 of the paper, with
separate outer rates for the utility and payoff modules); the meta-training / meta-testing
orchestration builds on them. :mod:`c3f.meta.training` runs one DCG training run per sub-task
(:class:`SubTaskTrainer`, with resumable checkpoints) for a method such as :class:`DCGMethod`.
:mod:`c3f.meta.learner`'s :class:`MetaLearner` runs meta-training, the meta-update and
meta-testing (and the sequential-transfer baseline) over a task sequence.
"""

from c3f.meta.learner import MetaLearner, MetaResult
from c3f.meta.maml import (
    GROUPS,
    MetaMode,
    MetaRates,
    MetaTask,
    maml_meta_gradient,
    meta_step,
    meta_update,
    parameter_group_map,
    reptile_update,
)
from c3f.meta.training import (
    Components,
    DCGConfig,
    DCGMethod,
    RunResult,
    SubTaskTrainer,
    derive_seed,
    episode_collector,
    episode_seed,
    greedy_returns,
)

__all__ = [
    "GROUPS",
    "Components",
    "DCGConfig",
    "DCGMethod",
    "RunResult",
    "SubTaskTrainer",
    "episode_collector",
    "episode_seed",
    "greedy_returns",
    "MetaLearner",
    "MetaMode",
    "MetaResult",
    "derive_seed",
    "MetaRates",
    "MetaTask",
    "maml_meta_gradient",
    "meta_step",
    "meta_update",
    "parameter_group_map",
    "reptile_update",
]
