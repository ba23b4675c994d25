"""Losses: the DCG TD loss as a TorchRL ``LossModule`` and as plain-tensor functions."""

from c3f.objectives.dcg import DCGLoss, dcg_bootstrap_value, dcg_loss, dcg_td_loss

__all__ = ["DCGLoss", "dcg_bootstrap_value", "dcg_loss", "dcg_td_loss"]
