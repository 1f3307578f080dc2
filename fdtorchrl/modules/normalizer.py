"""Observation normalisation stored inside the module that uses it."""
from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """``(x - mean) / std`` with statistics kept as buffers, so a saved module acts on raw inputs.

    Args:
        dim: feature size.

    Keyword Args:
        eps: floor on the standard deviation (constant features stay finite).
    """

    def __init__(self, dim: int, *, eps: float = 1e-3):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> "Normalizer":
        """Set the statistics from ``data`` ``[N, dim]``."""
        flat = data.reshape(-1, self.mean.numel()).float()
        self.mean.copy_(flat.mean(0))
        self.std.copy_(flat.std(0).clamp_min(self.eps))
        return self

    @torch.no_grad()
    def copy_from(self, module: nn.Module) -> "Normalizer":
        """Take the statistics of ``module.obs_norm`` (e.g. a base policy's) when it has one; returns ``self``."""
        other = getattr(module, "obs_norm", None)
        if other is not None:
            self.load_state_dict(other.state_dict())
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def mlp(in_dim: int, out_dim: int, hidden: int, depth: int, *, zero_last: bool = False) -> nn.Sequential:
    """``depth`` hidden layers of width ``hidden`` with SiLU; optionally a zero-initialised output layer."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.SiLU()]
        d = hidden
    last = nn.Linear(d, out_dim)
    if zero_last:
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)
