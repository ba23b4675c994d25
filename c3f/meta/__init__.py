"""Meta-learning over DCG parameters: the C3F meta-update (MAML, first-order MAML, Reptile).

:mod:`c3f.meta.maml` holds pure functions over TensorDict parameters (eqs. 4-5 of the paper, with
separate outer rates for the utility and payoff modules); the meta-training / meta-testing
orchestration builds on them.
"""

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

__all__ = [
    "GROUPS",
    "MetaMode",
    "MetaRates",
    "MetaTask",
    "maml_meta_gradient",
    "meta_step",
    "meta_update",
    "parameter_group_map",
    "reptile_update",
]
