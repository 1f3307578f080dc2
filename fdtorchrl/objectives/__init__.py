"""Losses (TorchRL ``LossModule``): FlowDAgger's noise regression."""
from fdtorchrl.objectives.flowdagger import FlowDAggerLoss

__all__ = ["FlowDAggerLoss"]
