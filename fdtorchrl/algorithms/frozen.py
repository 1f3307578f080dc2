"""The frozen base: no adaptation, the N(0, I) draw at every chunk."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from fdtorchrl.algorithms.base import ALGORITHMS, Adapter
from fdtorchrl.limits import SEED, check_ranges
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import SteeredPolicy


@dataclass
class FrozenConfig:
    """Attributes: seed: seeds the noise draws."""

    seed: int = 0

    def __post_init__(self):
        check_ranges(self, {"seed": SEED})


class FrozenBase(Adapter):
    trained_part = None
    collects = "autonomous"
    reports = ()

    def __init__(self, base: GenerativePolicy, *, seed: int):
        self.actor = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(seed)))

    def stateful(self) -> dict[str, Any]:
        return {"noise": self.actor.noise_source.generator}

    def observe(self, rollout: TensorDictBase) -> dict[str, float]:
        return {}

    def update(self, episodes: int = 1) -> dict[str, float]:
        return {"updates": 0}


@ALGORITHMS.register("frozen", config=FrozenConfig)
def build_frozen(config: FrozenConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None) -> FrozenBase:
    return FrozenBase(base, seed=config.seed)
