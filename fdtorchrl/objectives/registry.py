"""Noise-policy losses by name, so the loss FlowDAgger trains is a (JSON-serialisable) config choice."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torchrl.objectives import LossModule

from fdtorchrl.registry import Registry


def _check_loss(name: str, cls: Any) -> None:
    if not (isinstance(cls, type) and issubclass(cls, LossModule)):
        raise TypeError(f"loss {name!r} must be a torchrl LossModule subclass, got {cls!r}")


#: loss classes by name (``@LOSSES.register("mine")``); each is built as ``cls(noise_policy, *, delay_noise_policy=bool)``.
LOSSES: Registry[type[LossModule]] = Registry("loss", check=_check_loss, name="LOSSES")


def register_loss(name: str) -> Callable[[type[LossModule]], type[LossModule]]:
    """Class decorator: make a noise-policy loss selectable as ``FlowDAggerConfig(loss=name)``
    (the same as ``@LOSSES.register(name)``).

    The class is built as ``cls(noise_policy, *, delay_noise_policy=...)`` and its
    ``forward`` returns a TensorDict whose ``loss_*`` entries are summed and trained;
    subclassing :class:`~fdtorchrl.objectives.FlowDAggerLoss` gives all of that.

    Args:
        name: the config value that selects the class.

    Examples:
        >>> from fdtorchrl.objectives import FlowDAggerLoss
        >>> @register_loss("doc_example")
        ... class Mine(FlowDAggerLoss):
        ...     pass
        >>> LOSSES["doc_example"] is Mine
        True
        >>> LOSSES.unregister("doc_example")
    """
    return LOSSES.register(name)


def check_loss_name(name: str) -> None:
    """Raise a one-line error unless ``name`` is a registered loss."""
    if name not in LOSSES:
        raise ValueError(LOSSES.unknown(name))
