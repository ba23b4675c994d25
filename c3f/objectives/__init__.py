"""Losses: the DCG TD loss, the value-decomposition (IQL / VDN / QMIX) TD loss, QTRAN-base's and RODE's
as TorchRL ``LossModule`` s, and the DCG loss as plain-tensor functions."""

from c3f.objectives.common import EpisodeTDLoss, masked_td_loss, n_step_target
from c3f.objectives.dcg import DCGLoss, dcg_bootstrap_value, dcg_loss, dcg_td_loss
from c3f.objectives.qtran import QTranLoss, QTranNetwork
from c3f.objectives.rode import RODELoss, RODENetwork
from c3f.objectives.value_decomposition import ValueDecompositionLoss, ValueDecompositionNetwork

__all__ = [
    "DCGLoss",
    "EpisodeTDLoss",
    "QTranLoss",
    "QTranNetwork",
    "RODELoss",
    "RODENetwork",
    "ValueDecompositionLoss",
    "ValueDecompositionNetwork",
    "dcg_bootstrap_value",
    "dcg_loss",
    "dcg_td_loss",
    "masked_td_loss",
    "n_step_target",
]
