"""The baselines' regression losses as TorchRL ``LossModule``\\ s: the base's own training loss (SFT,
LoRA-DAgger) and Residual-DAgger's residual regression.

Each reads its keys through ``tensor_keys`` (rename with ``loss.set_keys(...)``) and returns a
TensorDict of ``loss_*`` terms, summed and trained by the adapter
(:func:`~fdtorchrl.objectives.sum_losses`), like :class:`~fdtorchrl.objectives.FlowDAggerLoss`.
The trained module is held as it is (not in TorchRL's functional form): its parameters are the
adapter's optimiser's, and a checkpoint saves the module.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from fdtorchrl import keys


class _Plain(LossModule):
    """A ``LossModule`` with no value estimator (a regression)."""

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        return [getattr(self.tensor_keys, f) for f in self._AcceptedKeys.__dataclass_fields__]


class GenerativeLoss(_Plain):
    """``policy.training_loss(observation, expert_chunk)``: a base family's own loss on a trained copy of it.

    Examples:
        >>> from fdtorchrl.policies import FlowMatchingConfig, FlowMatchingPolicy
        >>> policy = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, hidden=16, depth=1))
        >>> loss = GenerativeLoss(policy)
        >>> batch = TensorDict({"observation": torch.randn(5, 3), "expert_chunk": torch.rand(5, 4, 2) * 2 - 1}, [5])
        >>> list(loss(batch).keys())
        ['loss_generative']
        >>> loss.set_keys(expert_chunk="target")
        >>> list(loss(batch.rename_key_("expert_chunk", "target")).keys())
        ['loss_generative']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss. Attributes: observation, expert_chunk (the chunk regressed on)."""

        observation: str = keys.OBS
        expert_chunk: str = keys.EXPERT_CHUNK

    default_keys = _AcceptedKeys
    out_keys = [keys.LOSS_GENERATIVE]

    def __init__(self, policy: torch.nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        value = self.policy.training_loss(tensordict[self.tensor_keys.observation], tensordict[self.tensor_keys.expert_chunk])
        return TensorDict({keys.LOSS_GENERATIVE: value}, batch_size=[])


class ResidualLoss(_Plain):
    """``|| residual(observation, base_chunk) - residual_target ||^2``, averaged: Residual-DAgger's regression."""

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss. Attributes: observation, base_chunk (what the residual corrects), residual_target."""

        observation: str = keys.OBS
        base_chunk: str = keys.BASE_CHUNK
        residual_target: str = keys.RESIDUAL_TARGET

    default_keys = _AcceptedKeys
    out_keys = [keys.LOSS_RESIDUAL]

    def __init__(self, residual: torch.nn.Module):
        super().__init__()
        self.residual = residual

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        err = self.residual(tensordict[k.observation], tensordict[k.base_chunk]) - tensordict[k.residual_target]
        return TensorDict({keys.LOSS_RESIDUAL: err.pow(2).mean()}, batch_size=[])
