"""Noise-policy losses by name, so the loss FlowDAgger trains is a (JSON-serialisable) config choice."""
from __future__ import annotations

from typing import Callable

from torchrl.objectives import LossModule

#: loss classes by name; each is built as ``cls(noise_policy, *, delay_noise_policy=bool)``.
LOSSES: dict[str, type[LossModule]] = {}


def register_loss(name: str) -> Callable[[type[LossModule]], type[LossModule]]:
    """Class decorator: make a noise-policy loss selectable as ``FlowDAggerConfig(loss=name)``.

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
        >>> del LOSSES["doc_example"]
    """

    def deco(cls: type[LossModule]) -> type[LossModule]:
        if not (isinstance(cls, type) and issubclass(cls, LossModule)):
            raise TypeError(f"register_loss({name!r}) expects a torchrl LossModule subclass, got {cls!r}")
        if name in LOSSES:
            raise ValueError(f"loss {name!r} is already registered (by {LOSSES[name].__qualname__})")
        LOSSES[name] = cls
        return cls

    return deco


def check_loss_name(name: str) -> None:
    """Raise a one-line error unless ``name`` is a registered loss."""
    if name not in LOSSES:
        raise ValueError(f"unknown loss {name!r}; known losses: {sorted(LOSSES)} (register one with fdtorchrl.objectives.register_loss before building the config)")
