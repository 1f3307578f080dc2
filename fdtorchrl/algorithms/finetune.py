"""Fine-tuning baselines on the base's own training loss: SFT (full weights) and LoRA-DAgger.

Both train a copy of the base, so the base itself stays bit-for-bit frozen;
both deploy the copy with the N(0, I) draw.

* **SFT** fine-tunes every weight of the copy on offline scripted
  demonstrations, one per adaptation episode (the matched budget is offline
  demos, as in the paper), collected like the base's own demos.
* **LoRA-DAgger** trains low-rank adapters on the copy's velocity network
  (its original weights frozen) on the same human-gated correction chunks
  FlowDAgger inverts.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys
from fdtorchrl.algorithms.base import ALGORITHMS
from fdtorchrl.algorithms.supervised import CorrectionConfig, SupervisedAdapter, SupervisedConfig
from fdtorchrl.data.chunks import correction_chunks, episode_segments
from fdtorchrl.modules.lora import add_lora
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.objectives.supervised import GenerativeLoss
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import SteeredPolicy


def demonstration_chunks(rollout: TensorDictBase, horizon: int) -> TensorDict:
    """``(observation, chunk of executed actions)`` at every step of each successful episode."""
    obs, chunks = [], []
    for b, start, stop, success in episode_segments(rollout):
        if success and stop - start >= horizon:
            t = torch.arange(start, stop - horizon + 1)
            obs.append(rollout.get(keys.OBS)[b, t])
            chunks.append(rollout.get(keys.ACTION)[b, t[:, None] + torch.arange(horizon)])
    if not obs:
        act_dim = rollout.get(keys.ACTION).shape[-1]
        return TensorDict({keys.OBS: rollout.get(keys.OBS)[0, :0].clone(), keys.EXPERT_CHUNK: torch.zeros(0, horizon, act_dim)}, [0])
    o, c = torch.cat(obs), torch.cat(chunks)
    return TensorDict({keys.OBS: o, keys.EXPERT_CHUNK: c}, [o.shape[0]])


@dataclass
class SFTConfig(SupervisedConfig):
    """SFT's settings (see :class:`SupervisedConfig`); ``lr`` applies to every weight of the copy."""

    lr: float = 3e-4
    capacity: int = 50_000


class SFT(SupervisedAdapter):
    collects = "demonstration"
    reports = ("corrections", "updates")  # demonstrations: no takeovers

    def __init__(self, config: SFTConfig, base: GenerativePolicy, storage_dir: Path | None = None):
        self.policy = copy.deepcopy(base).requires_grad_(True).eval()
        super().__init__(list(self.policy.parameters()), config, storage_dir)
        self.horizon = base.action_shape[0]
        self.actor = SteeredPolicy(self.policy, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(config.seed)))
        self.loss = GenerativeLoss(self.policy)

    def chunks(self, rollout: TensorDictBase) -> TensorDictBase:
        return demonstration_chunks(rollout, self.horizon)

    def stateful(self) -> dict[str, Any]:
        return {**super().stateful(), "policy": self.policy}

    def checkpoints(self) -> dict[str, dict]:
        return {"sft_policy": self.policy.checkpoint()}


@ALGORITHMS.register("sft", config=SFTConfig, requires={"training_loss": "training_loss(obs, actions), the loss it fine-tunes every weight with", "checkpoint": "how it saves the fine-tuned copy"})
def build_sft(config: SFTConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None) -> SFT:
    return SFT(config, base, storage_dir)


@dataclass
class LoRADAggerConfig(CorrectionConfig):
    """LoRA-DAgger's settings (see :class:`CorrectionConfig`).

    Attributes:
        rank: adapter rank on every linear layer of the velocity network.
        alpha: adapter scale numerator (update scaled by ``alpha / rank``).
    """

    rank: int = 8
    alpha: float = 16.0

    LIMITS = {"rank": (1, 1024), "alpha": (0, 1e6, "open")}


class LoRADAgger(SupervisedAdapter):
    def __init__(self, config: LoRADAggerConfig, base: GenerativePolicy, storage_dir: Path | None = None):
        self.policy = copy.deepcopy(base).eval()
        velocity_net = getattr(self.policy, "net", None)
        if velocity_net is None:
            raise TypeError(f"LoRA-DAgger adapts the velocity network `net` of the base; {type(base).__name__} has none")
        params = add_lora(velocity_net, rank=config.rank, alpha=config.alpha)
        self.policy.requires_grad_(False)
        for p in params:
            p.requires_grad_(True)
        super().__init__(params, config, storage_dir)
        self.config = config
        self.horizon = base.action_shape[0]
        self.actor = SteeredPolicy(self.policy, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(config.seed)))
        self.loss = GenerativeLoss(self.policy)

    def chunks(self, rollout: TensorDictBase) -> TensorDictBase:
        c = correction_chunks(rollout, self.horizon, stride=self.config.chunk_stride)
        return c.select(keys.OBS, keys.EXPERT_CHUNK)

    def stateful(self) -> dict[str, Any]:
        return {**super().stateful(), "policy": self.policy}

    def checkpoints(self) -> dict[str, dict]:
        state = {k: v for k, v in self.policy.state_dict().items() if "lora_" in k}
        return {"lora": {"state_dict": state, "rank": self.config.rank, "alpha": self.config.alpha}}


@ALGORITHMS.register(
    "lora_dagger", config=LoRADAggerConfig, requires={"training_loss": "training_loss(obs, actions), the loss it trains the adapters with", "net": "the velocity network it adds LoRA adapters to"}
)
def build_lora_dagger(config: LoRADAggerConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None) -> LoRADAgger:
    return LoRADAgger(config, base, storage_dir)
