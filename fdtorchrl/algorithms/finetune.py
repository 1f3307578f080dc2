"""Fine-tuning baselines on the base's own training loss: SFT (full weights) and LoRA-DAgger.

Both train a copy of the base, so the base itself stays bit-for-bit frozen;
both deploy the copy with the N(0, I) draw.

* **SFT** fine-tunes every weight of the copy on offline scripted
  demonstrations, one per adaptation episode (the matched budget is offline
  demos, as in the paper), collected like the base's own demos; with
  ``demos_from``, the episodes of a LeRobotDataset instead, one per adaptation
  episode in the dataset's order (each adaptation episode then deploys the copy).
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
    """SFT's settings (see :class:`SupervisedConfig`); ``lr`` applies to every weight of the copy.

    Attributes:
        demos_from: ``""`` (scripted demos, collected in each adaptation episode) or a local
            LeRobotDataset directory (``observation.state`` of the env's observation size, ``action``;
            :func:`fdtorchrl.data.lerobot.read_demos`): adaptation episode ``k`` trains on its
            episode ``k`` (none once they run out) and deploys the copy. Needs the ``lerobot`` extra.
        demos_fps: the fps ``demos_from`` must record (``0``: the task's control rate).
    """

    lr: float = 3e-4
    capacity: int = 50_000
    demos_from: str = ""
    demos_fps: int = 0

    LIMITS = {"demos_fps": (0, 10**5)}


class SFT(SupervisedAdapter):
    collects = "demonstration"
    counters = ("num_updates", "demos_used")
    reports = ("corrections", "updates")  # demonstrations: no takeovers

    def __init__(self, config: SFTConfig, base: GenerativePolicy, storage_dir: Path | None = None, *, obs_dim: int | None = None):
        self.policy = copy.deepcopy(base).requires_grad_(True).eval()
        super().__init__(list(self.policy.parameters()), config, storage_dir)
        self.horizon = base.action_shape[0]
        self.actor = SteeredPolicy(self.policy, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(config.seed)))
        self.loss = GenerativeLoss(self.policy)
        self.demos: list[TensorDict] | None = None  # a LeRobotDataset's demos, one per adaptation episode
        self.demos_used = 0
        if config.demos_from:
            from fdtorchrl.data.lerobot import expected_features, read_demos

            if obs_dim is None:
                raise ValueError("SFT with demos_from needs the env's observation size (obs_dim)")
            expected = expected_features(state_dim=obs_dim, action_dim=base.action_shape[-1])
            rollout = read_demos(config.demos_from, expected, fps=config.demos_fps or None, what="the SFT baseline")
            self.demos = [demonstration_chunks(rollout[j : j + 1], self.horizon) for j in range(rollout.batch_size[0])]
            self.collects = "autonomous"  # the adaptation episodes deploy the copy; the dataset's episodes are the demos

    def chunks(self, rollout: TensorDictBase) -> TensorDictBase:
        if self.demos is None:
            return demonstration_chunks(rollout, self.horizon)
        self.demos_used += 1
        if self.demos_used <= len(self.demos):
            return self.demos[self.demos_used - 1]
        return self.demos[0][:0]  # every episode of the dataset is used

    def stateful(self) -> dict[str, Any]:
        return {**super().stateful(), "policy": self.policy}

    def checkpoints(self) -> dict[str, dict]:
        return {"sft_policy": self.policy.checkpoint()}


@ALGORITHMS.register("sft", config=SFTConfig, requires={"training_loss": "training_loss(obs, actions), the loss it fine-tunes every weight with", "checkpoint": "how it saves the fine-tuned copy"})
def build_sft(config: SFTConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None) -> SFT:
    return SFT(config, base, storage_dir, obs_dim=obs_dim)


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
