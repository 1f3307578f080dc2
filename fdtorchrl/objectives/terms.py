"""What every learner does with a loss's output: sum its ``loss_*`` terms, log each one."""

from __future__ import annotations

import operator
from functools import reduce

import torch
from tensordict import TensorDictBase

LOSS_PREFIX = "loss_"


def sum_losses(losses: TensorDictBase) -> tuple[torch.Tensor, dict[str, float]]:
    """The sum of every ``loss_*`` entry of a loss's output, and every scalar entry as a float.

    A subclass's new term is therefore trained and logged without touching the
    learner. Scalar entries that are not losses (SAC's ``"alpha"``, ``"entropy"``)
    are reported, not summed; other entries are ignored.

    Args:
        losses: what a :class:`~torchrl.objectives.LossModule` returns.

    Returns:
        ``(total, terms)``: the scalar to back-propagate and ``{key: float}`` for logging.

    Examples:
        >>> from tensordict import TensorDict
        >>> total, terms = sum_losses(TensorDict({"loss_a": torch.tensor(1.0), "loss_b": torch.tensor(2.0), "alpha": torch.tensor(0.5)}, []))
        >>> float(total), terms
        (3.0, {'loss_a': 1.0, 'loss_b': 2.0, 'alpha': 0.5})
    """
    terms, logged = [], {}
    for key, value in losses.items():
        if not isinstance(value, torch.Tensor):  # a nested TensorDict
            continue
        if key.startswith(LOSS_PREFIX):
            if value.numel() != 1:
                raise ValueError(f"loss term {key!r} must be a scalar, got shape {tuple(value.shape)}")
            terms.append(value.reshape(()))
        elif value.numel() != 1:
            continue
        logged[key] = float(value.detach())
    if not terms:
        raise ValueError(f"the loss returned no {LOSS_PREFIX}* entry; got {sorted(map(str, losses.keys()))}")
    return reduce(operator.add, terms), logged


def mean_terms(rounds: list[dict[str, float]]) -> dict[str, float]:
    """Each key's mean over a round of :func:`sum_losses` terms (keys missing from a step count over the steps that have them)."""
    sums: dict[str, list[float]] = {}
    for terms in rounds:
        for key, value in terms.items():
            sums.setdefault(key, []).append(value)
    return {key: sum(values) / len(values) for key, values in sums.items()}
