"""Residual-DAgger (residual / CR-DAgger style): an additive action-space correction on the frozen base.

A residual network on (observation, base chunk) outputs ``delta``; the
deployed chunk is ``base.sample(s, w) + delta(s, base.sample(s, w))`` with
``w ~ N(0, I)``. It is trained on the correction stream: at each correction's
observation a base chunk is drawn (as at deployment) and the network regresses
``expert chunk - base chunk``. The base is never trained.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from fdtorchrl import keys
from fdtorchrl.algorithms.base import ALGORITHMS, vector_only
from fdtorchrl.algorithms.supervised import CorrectionConfig, SupervisedAdapter
from fdtorchrl.data.chunks import correction_chunks
from fdtorchrl.limits import DEPTH, WIDTH
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.modules.normalizer import Normalizer, mlp
from fdtorchrl.objectives.supervised import ResidualLoss
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.randomness import generators

BASE_CHUNK, RESIDUAL_TARGET = keys.BASE_CHUNK, keys.RESIDUAL_TARGET


class ResidualNet(nn.Module):
    """``delta(s, a_base)``: an MLP on the normalised observation and the flattened base chunk (zero at init)."""

    def __init__(self, obs_dim: int, chunk_shape: tuple[int, int], *, hidden: int, depth: int):
        super().__init__()
        self.chunk_shape = tuple(chunk_shape)
        flat = chunk_shape[0] * chunk_shape[1]
        self.obs_norm = Normalizer(obs_dim)
        self.net = mlp(obs_dim + flat, flat, hidden, depth, zero_last=True)

    def forward(self, obs: torch.Tensor, base_chunk: torch.Tensor) -> torch.Tensor:
        h = torch.cat([self.obs_norm(obs), base_chunk.flatten(-2)], dim=-1)
        return self.net(h).view(*base_chunk.shape)


class ResidualPolicy(TensorDictModuleBase):
    """Writes ``"noise"``, ``"base_chunk"`` and ``"action_chunk" = base chunk + delta``."""

    def __init__(self, base: GenerativePolicy, residual: ResidualNet, noise_source: TensorDictModuleBase):
        super().__init__()
        self.base, self.residual, self.noise_source = base, residual, noise_source
        self.in_keys = [keys.OBS]
        self.out_keys = [keys.NOISE, BASE_CHUNK, keys.ACTION_CHUNK]

    def generators(self) -> list[torch.Generator]:
        """The noise source's generators, then the residual's and the base's (:mod:`fdtorchrl.randomness`)."""
        return generators(self.noise_source, self.residual, self.base)

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.noise_source(td)
        obs = td.get(keys.OBS)
        chunk = self.base.sample(obs, td.get(keys.NOISE))
        td.set(BASE_CHUNK, chunk)
        td.set(keys.ACTION_CHUNK, chunk + self.residual(obs, chunk))
        return td


@dataclass
class ResidualDAggerConfig(CorrectionConfig):
    """Residual-DAgger's settings (see :class:`CorrectionConfig`; ``seed`` also seeds the training targets' base chunks).

    Attributes:
        hidden: residual MLP width.
        depth: residual MLP hidden layers.
    """

    hidden: int = 256
    depth: int = 2

    LIMITS = {"hidden": WIDTH, "depth": DEPTH}


class ResidualDAgger(SupervisedAdapter):
    trained_part = "residual"

    def __init__(self, config: ResidualDAggerConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None):
        self.base, self.config = base, config
        self.residual = ResidualNet(obs_dim, base.action_shape, hidden=config.hidden, depth=config.depth)
        self.residual.obs_norm.copy_from(base)
        super().__init__(list(self.residual.parameters()), config, storage_dir)
        self.target_noise = torch.Generator().manual_seed(config.seed + 7919)
        self.actor = ResidualPolicy(base, self.residual, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(config.seed)))
        self.loss = ResidualLoss(self.residual)

    @torch.no_grad()
    def chunks(self, rollout: TensorDictBase) -> TensorDictBase:
        c = correction_chunks(rollout, self.base.action_shape[0], stride=self.config.chunk_stride).select(keys.OBS, keys.EXPERT_CHUNK)
        if c.batch_size[0]:
            noise = torch.randn(c.batch_size[0], *self.base.noise_shape, generator=self.target_noise)  # drawn on the CPU, any device
            base_chunk = self.base.sample(c.get(keys.OBS).to(self.device), noise.to(self.device)).cpu()
            c.set(BASE_CHUNK, base_chunk)
            c.set(RESIDUAL_TARGET, c.get(keys.EXPERT_CHUNK) - base_chunk)
        return c

    def stateful(self) -> dict[str, Any]:
        return {**super().stateful(), "residual": self.residual, "target_noise": self.target_noise}

    def checkpoints(self) -> dict[str, dict]:
        return {"residual": {"state_dict": self.residual.state_dict(), "hidden": self.config.hidden, "depth": self.config.depth}}


@ALGORITHMS.register("residual_dagger", config=ResidualDAggerConfig)
def build_residual_dagger(config: ResidualDAggerConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None) -> ResidualDAgger:
    return ResidualDAgger(config, base, obs_dim=vector_only("residual_dagger", obs_dim, base), storage_dir=storage_dir)
