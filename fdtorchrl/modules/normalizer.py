"""Observation normalisation stored inside the module that uses it, and the networks' MLP.

:class:`Normalizer` is not TorchRL's ``ObservationNorm`` / ``VecNorm`` because those are env
transforms: a base or noise policy is saved and deployed on its own, on the env's raw observations
(a LeRobot-style checkpoint), so its statistics travel inside the module.
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules import MLP


class Normalizer(nn.Module):
    """``(x - mean) / std`` with statistics kept as buffers, so a saved module acts on raw inputs.

    Args:
        dim: feature size.

    Keyword Args:
        eps: floor on the standard deviation (constant features stay finite).
    """

    mean: torch.Tensor  # buffers (register_buffer): their types for the type checker
    std: torch.Tensor

    def __init__(self, dim: int, *, eps: float = 1e-3):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> Normalizer:
        """Set the statistics from ``data`` ``[N, dim]``."""
        flat = data.reshape(-1, self.mean.numel()).float()
        self.mean.copy_(flat.mean(0))
        self.std.copy_(flat.std(0).clamp_min(self.eps))
        return self

    @torch.no_grad()
    def copy_from(self, module: nn.Module) -> Normalizer:
        """Take the statistics of ``module.obs_norm`` (e.g. a base policy's) when it has one; returns ``self``."""
        other = getattr(module, "obs_norm", None)
        if other is not None:
            self.load_state_dict(other.state_dict())
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def mlp(in_dim: int, out_dim: int, hidden: int, depth: int, *, zero_last: bool = False) -> nn.Sequential:
    """TorchRL's :class:`~torchrl.modules.MLP`: ``depth`` hidden layers of width ``hidden`` with SiLU;
    optionally a zero-initialised output layer. (Its layers, their names and their initial draws are
    those of the hand-made ``nn.Sequential`` it replaced, so saved and cached networks load unchanged.)"""
    net = MLP(in_features=in_dim, out_features=out_dim, depth=depth, num_cells=hidden, activation_class=nn.SiLU)
    if zero_last:
        nn.init.zeros_(net[-1].weight)
        nn.init.zeros_(net[-1].bias)
    return net
