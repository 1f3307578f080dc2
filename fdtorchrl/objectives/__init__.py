"""Losses (TorchRL ``LossModule``\\ s), their registry by name, and how a learner sums their terms."""

from fdtorchrl.objectives.flowdagger import FlowDAggerLoss
from fdtorchrl.objectives.registry import LOSSES, check_loss_name, register_loss
from fdtorchrl.objectives.supervised import GenerativeLoss, ResidualLoss
from fdtorchrl.objectives.terms import mean_terms, sum_losses

__all__ = ["FlowDAggerLoss", "GenerativeLoss", "LOSSES", "ResidualLoss", "check_loss_name", "mean_terms", "register_loss", "sum_losses"]
