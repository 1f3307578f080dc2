"""The FlowDAgger regression loss (paper eq. 5)."""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import LossModule

from fdtorchrl import keys


class FlowDAggerLoss(LossModule):
    """``E ||pi_w(s) - w*||^2`` over a batch of ``(observation, noise_target)`` pairs.

    The squared error is averaged over noise dimensions and batch (the paper's
    sum over dimensions divided by ``H * A``, which keeps learning rates
    independent of the chunk size).

    Args:
        noise_policy: module reading ``"observation"``, writing ``"noise"``.

    Examples:
        >>> import torch
        >>> from fdtorchrl.modules.noise_policy import make_noise_policy
        >>> loss = FlowDAggerLoss(make_noise_policy(3, (2, 2)))
        >>> batch = TensorDict({"observation": torch.randn(4, 3), "noise_target": torch.randn(4, 2, 2)}, [4])
        >>> sorted(loss(batch).keys())
        ['loss_noise']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss; rename with ``loss.set_keys(...)``.

        The observation is whatever the noise policy's ``in_keys`` name; its
        prediction is its first ``out_key``.

        Attributes:
            noise_target: the regression target ``w*``.
        """

        noise_target: str = keys.NOISE_TARGET

    default_keys = _AcceptedKeys

    def __init__(self, noise_policy: TensorDictModule):
        super().__init__()
        self.noise_policy = noise_policy

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        pred = self.noise_policy(tensordict.select(*self.noise_policy.in_keys)).get(self.noise_policy.out_keys[0])
        loss = (pred - tensordict.get(self.tensor_keys.noise_target)).pow(2).mean()
        return TensorDict({keys.LOSS_NOISE: loss}, batch_size=[])
