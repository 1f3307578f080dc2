"""Noise sources for the frozen base: the N(0, I) draw and the learned noise policy."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from fdtorchrl import keys
from fdtorchrl.modules.normalizer import Normalizer, mlp


class StandardNormalNoise(TensorDictModuleBase):
    """Writes ``"noise"`` ``~ N(0, I)`` of ``noise_shape`` for every observation in the batch.

    Args:
        noise_shape: ``(H, A)`` of the base policy.

    Keyword Args:
        generator: a :class:`torch.Generator` for reproducible draws (default: global RNG).
    """

    def __init__(self, noise_shape: tuple[int, int], *, generator: torch.Generator | None = None):
        super().__init__()
        self.noise_shape = tuple(noise_shape)
        self.generator = generator
        self.in_keys = [keys.OBS]
        self.out_keys = [keys.NOISE]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(keys.OBS)
        noise = torch.randn(*obs.shape[:-1], *self.noise_shape, generator=self.generator, dtype=obs.dtype)
        td.set(keys.NOISE, noise)
        return td


class NoisePolicyNet(nn.Module):
    """Observation encoder + MLP, ``obs [*B, obs_dim] -> w [*B, H, A]`` (paper §4.3, eq. 4).

    Deterministic. The last layer starts at zero, so an untrained net outputs
    ``w = 0``; deployment uses the N(0, I) draw until the net has been trained.

    Args:
        obs_dim: observation size.
        noise_shape: ``(H, A)`` of the base policy.

    Keyword Args:
        hidden: MLP width.
        depth: hidden layers.
    """

    def __init__(self, obs_dim: int, noise_shape: tuple[int, int], *, hidden: int = 256, depth: int = 2):
        super().__init__()
        self.noise_shape = tuple(noise_shape)
        self.obs_norm = Normalizer(obs_dim)
        self.mlp = mlp(obs_dim, noise_shape[0] * noise_shape[1], hidden, depth, zero_last=True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.obs_norm(obs)).view(*obs.shape[:-1], *self.noise_shape)


def make_noise_policy(obs_dim: int, noise_shape: tuple[int, int], **kwargs) -> TensorDictModule:
    """:class:`NoisePolicyNet` as a ``TensorDictModule`` reading ``"observation"``, writing ``"noise"``."""
    return TensorDictModule(NoisePolicyNet(obs_dim, noise_shape, **kwargs), in_keys=[keys.OBS], out_keys=[keys.NOISE])
