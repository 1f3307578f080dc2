"""The FlowDAgger regression loss (paper eq. 5)."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torchrl.objectives import LossModule

from fdtorchrl import keys
from fdtorchrl.objectives.registry import register_loss


@register_loss("flowdagger")
class FlowDAggerLoss(LossModule):
    """``E ||pi_w(s) - w*||^2`` over a batch of ``(observation, noise_target)`` pairs.

    The squared error is averaged over noise dimensions and batch (the paper's
    sum over dimensions divided by ``H * A``, which keeps learning rates
    independent of the chunk size). Subclasses add terms by overriding
    :meth:`loss_terms`; every ``loss_*`` entry it returns is summed and trained
    by the algorithm (:func:`~fdtorchrl.objectives.sum_losses`).

    The noise policy's parameters live in ``noise_policy_params`` (TorchRL's
    functional form, shared with the module passed in); with
    ``delay_noise_policy=True`` a detached copy lives in
    ``target_noise_policy_params``, for :class:`torchrl.objectives.SoftUpdate`
    to turn into an exponential moving average.

    Args:
        noise_policy: module reading the observation under its first ``in_key``
            (``"observation"``), writing ``"noise"``.

    Keyword Args:
        delay_noise_policy: keep target parameters of the noise policy (default ``False``).

    Examples:
        >>> import torch
        >>> from fdtorchrl.modules.noise_policy import make_noise_policy
        >>> loss = FlowDAggerLoss(make_noise_policy(3, (2, 2)))
        >>> batch = TensorDict({"observation": torch.randn(4, 3), "noise_target": torch.randn(4, 2, 2)}, [4])
        >>> sorted(loss(batch).keys())
        ['loss_noise']
        >>> loss.set_keys(observation="obs")
        >>> sorted(loss(TensorDict({"obs": torch.randn(4, 3), "noise_target": torch.randn(4, 2, 2)}, [4])).keys())
        ['loss_noise']
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss; rename with ``loss.set_keys(...)``.

        Attributes:
            observation: where the batch holds the observation; it is passed to the noise
                policy under the policy's first ``in_key`` (its other ``in_keys`` are read as they are).
            noise_target: the regression target ``w*``.
            noise: the noise policy's prediction ``pi_w(s)`` in its output.
        """

        observation: str = keys.OBS
        noise_target: str = keys.NOISE_TARGET
        noise: str = keys.NOISE

    default_keys = _AcceptedKeys

    noise_policy: TensorDictModule
    noise_policy_params: TensorDictParams
    target_noise_policy_params: TensorDictParams

    def __init__(self, noise_policy: TensorDictModule, *, delay_noise_policy: bool = False):
        super().__init__()
        self.convert_to_functional(noise_policy, "noise_policy", create_target_params=delay_noise_policy)
        self.delay_noise_policy = delay_noise_policy
        self._leaves_cache: tuple[TensorDictParams, list[torch.Tensor | None]] | None = None  # see _leaves
        # (owning submodule, attribute, key in noise_policy_params, is a parameter) for every tensor the policy holds
        self._slots = [
            (noise_policy.get_submodule(name.rpartition(".")[0]), name.rpartition(".")[2], tuple(name.split(".")), is_param)
            for is_param, named in ((True, noise_policy.named_parameters()), (False, noise_policy.named_buffers()))
            for name, _ in named
        ]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        policy_keys = self.noise_policy.in_keys[1:]
        return [self.tensor_keys.observation, self.tensor_keys.noise_target, *policy_keys]

    @property
    def out_keys(self) -> list:
        return [keys.LOSS_NOISE]

    def predict(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The noise policy's prediction ``pi_w(s)`` for a batch, through its trained parameters."""
        policy = self.noise_policy
        inputs = tensordict.select(*policy.in_keys[1:])
        inputs.set(policy.in_keys[0], tensordict.get(self.tensor_keys.observation))
        if self._holds_own_params():  # the usual case: swapping the same tensors in and out would cost ~12% of an update
            return policy(inputs).get(self.tensor_keys.noise)
        with self.noise_policy_params.to_module(policy):
            return policy(inputs).get(self.tensor_keys.noise)

    def _holds_own_params(self) -> bool:
        """True when the noise policy's parameters *are* ``noise_policy_params``' (the same objects) and its
        buffers share their memory, as :meth:`convert_to_functional` leaves them; False after e.g. a module's
        tensor was replaced on the module alone, where :meth:`predict` swaps them in. Checked on every call, one
        attribute read per tensor (a few us); the loss's own leaves are listed once and again after anything that
        can replace them (``loss.to(...)`` and the like, ``load_state_dict``, a copy)."""
        leaves = self._leaves()
        if len(leaves) != len(self._slots):
            return False
        for (owner, attr, _, is_param), theirs in zip(self._slots, leaves):
            mine = getattr(owner, attr, None)
            if mine is None or theirs is None:
                return False
            if is_param:
                if mine is not theirs:
                    return False
            elif mine.data_ptr() != theirs.data_ptr() or mine.shape != theirs.shape or mine.device != theirs.device:
                return False
        return True

    def _leaves(self) -> list[torch.Tensor | None]:
        """``noise_policy_params``' tensor for each of the policy's slots, in slot order (``None`` where it has none)."""
        cached = self._leaves_cache
        if cached is not None and cached[0] is self.noise_policy_params:
            return cached[1]
        params = dict(self.noise_policy_params.items(include_nested=True, leaves_only=True))
        leaves = [params.get(key) for _, _, key, _ in self._slots] if len(params) == len(self._slots) else []
        self._leaves_cache = (self.noise_policy_params, leaves)
        return leaves

    def _apply(self, *args, **kwargs):
        self._leaves_cache = None  # moved or cast: the loss's tensors may be new ones
        return super()._apply(*args, **kwargs)

    def load_state_dict(self, *args, **kwargs):
        self._leaves_cache = None  # with assign=True the loaded tensors replace the loss's own
        return super().load_state_dict(*args, **kwargs)

    def __getstate__(self):
        state = super().__getstate__()
        state["_leaves_cache"] = None  # a copy lists its own leaves
        return state

    def loss_terms(self, tensordict: TensorDictBase, prediction: torch.Tensor) -> TensorDict:
        """The ``loss_*`` terms of a batch given its prediction; override to add terms."""
        loss = (prediction - tensordict.get(self.tensor_keys.noise_target)).pow(2).mean()
        return TensorDict({keys.LOSS_NOISE: loss}, batch_size=[])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        return self.loss_terms(tensordict, self.predict(tensordict))

    def target_policy(self) -> TensorDictModule:
        """A copy of the noise policy whose weights *are* the target parameters (shared storage).

        It follows every in-place update of ``target_noise_policy_params`` (a
        :class:`~torchrl.objectives.SoftUpdate` step), and loading its
        ``state_dict`` writes into them.
        """
        if not self.delay_noise_policy:
            raise RuntimeError("this loss keeps no target parameters; build it with delay_noise_policy=True")
        policy = copy.deepcopy(self.noise_policy)
        self.target_noise_policy_params.to_module(policy)
        return policy.requires_grad_(False)
