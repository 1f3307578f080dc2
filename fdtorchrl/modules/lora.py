"""Low-rank adapters for ``nn.Linear`` layers, torch-native.

``peft`` would pull in ``transformers`` and ``accelerate`` for what is, on a
plain MLP velocity network, one wrapper class: ``y = W x + b + (alpha / r) B A x``
with ``A`` random, ``B`` zero (so the wrapped network starts out identical)
and ``W``, ``b`` frozen.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class LoRALinear(nn.Module):
    """A frozen ``nn.Linear`` plus a trainable rank-``rank`` update.

    Args:
        linear: the layer to adapt (its weights are frozen, not copied).
        rank: rank ``r`` of the update.
        alpha: scale numerator; the update is scaled by ``alpha / rank``.
    """

    def __init__(self, linear: nn.Linear, *, rank: int, alpha: float):
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.linear = linear.requires_grad_(False)
        self.lora_a = nn.Parameter(torch.empty(rank, linear.in_features))
        self.lora_b = nn.Parameter(torch.zeros(linear.out_features, rank))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))
        self.scale = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x) + self.scale * (x @ self.lora_a.T) @ self.lora_b.T


def add_lora(module: nn.Module, *, rank: int, alpha: float) -> list[nn.Parameter]:
    """Replace every ``nn.Linear`` inside ``module`` (in place) by a :class:`LoRALinear`; freeze the rest.

    Returns the adapter parameters, the only ones left trainable.
    """
    module.requires_grad_(False)
    params: list[nn.Parameter] = []
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Linear):
            wrapped = LoRALinear(child, rank=rank, alpha=alpha)
            setattr(module, name, wrapped)
            params += [wrapped.lora_a, wrapped.lora_b]
        else:
            params += add_lora(child, rank=rank, alpha=alpha)
    return params
