"""Meta-learning over an algorithm's parameters: the C3F meta-update (MAML, first-order MAML, Reptile).

:mod:`c3f.meta.maml` holds pure functions over TensorDict parameters (eqs. 4-5 of the paper, with
an outer rate per module group, e.g. DCG's utility and payoff modules); the meta-training /
meta-testing orchestration builds on them. :mod:`c3f.meta.training` runs one training run per
sub-task (:class:`SubTaskTrainer`, with resumable checkpoints) of an algorithm of
:mod:`c3f.algorithms` under a :class:`TrainerConfig`.
:mod:`c3f.meta.learner`'s :class:`MetaLearner` runs meta-training, the meta-update and
meta-testing (and the sequential-transfer baseline) over a task sequence. :mod:`c3f.meta.population`'s
:class:`PopulationTrainer` trains S seeds of one run as one batched run, and
:mod:`c3f.meta.population_learner`'s :class:`PopulationMetaLearner` runs the meta-learner's phases
(and so every protocol) for S seeds that way. :mod:`c3f.meta.starts` reads a finished run's
networks back (the ones fine-tuning starts from), for the recipes' ``*_starts.py`` scripts.
"""

from c3f.meta.learner import FineTuneResult, MetaLearner, MetaResult, TransferResult
from c3f.meta.maml import (
    MetaMode,
    MetaRates,
    MetaTask,
    distance_by_group,
    maml_meta_gradient,
    meta_step,
    meta_update,
    parameter_group_map,
    reptile_update,
)
from c3f.meta.population import PopulationTrainer
from c3f.meta.population_learner import PopulationMetaLearner
from c3f.meta.training import (
    RunResult,
    SubTaskTrainer,
    TrainerConfig,
    derive_seed,
    episode_collector,
    episode_seed,
    greedy_episodes,
    greedy_returns,
)

__all__ = [
    "PopulationMetaLearner",
    "PopulationTrainer",
    "FineTuneResult",
    "RunResult",
    "TransferResult",
    "SubTaskTrainer",
    "TrainerConfig",
    "episode_collector",
    "episode_seed",
    "greedy_episodes",
    "greedy_returns",
    "MetaLearner",
    "MetaMode",
    "MetaResult",
    "derive_seed",
    "MetaRates",
    "MetaTask",
    "distance_by_group",
    "maml_meta_gradient",
    "meta_step",
    "meta_update",
    "parameter_group_map",
    "reptile_update",
]
