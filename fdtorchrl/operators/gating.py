"""Gating rules: when a scripted operator takes over."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.operators.base import Gate
from fdtorchrl.randomness import generators


class DisagreementGate(Gate):
    """Take over when ``||(proposed - expert) / scale||_2 > threshold`` (a human's "that is wrong").

    ``scale`` is each dim's half range in the env's action bounds (:meth:`set_bounds`, which the session and
    :class:`~fdtorchrl.operators.intervention.InterventionPolicy` call; 1 in an unbounded dim), so a threshold
    means the same share of the range on a ``[-1, 1]`` benchmark and on a robot in raw units (a gripper in
    ``[0, 255]``, a joint in radians). On a ``[-1, 1]`` box, and before :meth:`set_bounds`, the gap is the plain
    L2 distance between the two actions.

    Keyword Args:
        threshold: the gap above which the operator takes over.
        min_step: never before this step of the episode.
    """

    def __init__(self, *, threshold: float, min_step: int = 0):
        if threshold < 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}")
        self.threshold = threshold
        self.min_step = min_step
        self.scale: torch.Tensor | None = None  # [A]; None: the actions' own units

    def set_bounds(self, bounds: ActionBounds) -> None:
        half = bounds.half_range()
        self.scale = None if bool((half == 1).all()) else half

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        diff = td.get(keys.PROPOSED_ACTION) - td.get(keys.EXPERT_ACTION)
        if self.scale is not None:
            if self.scale.shape[0] != diff.shape[-1]:
                raise ValueError(f"DisagreementGate: actions of {diff.shape[-1]} dims, expected {self.scale.shape[0]} (the env's bounds it was given)")
            diff = diff / self.scale.to(diff)
        gap = diff.norm(dim=-1)
        step = td.get(keys.STEP_COUNT).reshape(gap.shape)
        return (gap > self.threshold) & (step >= self.min_step)


class RandomStepGate(Gate):
    """Take over once per episode at a step drawn uniformly from ``[low, high)``.

    The drawn step is per-env state in the tensordict (``"takeover_at"``), drawn when an
    episode starts (``"step_count" == 0``), so the gate runs unchanged in any worker.

    Keyword Args:
        low, high: range of the takeover step.
        generator: for reproducible draws.
    """

    def __init__(self, *, low: int, high: int, generator: torch.Generator | None = None):
        if not 0 <= low < high:
            raise ValueError(f"need 0 <= low < high, got low={low}, high={high}")
        self.low, self.high = low, high
        self.generator = generator

    def generators(self) -> list[torch.Generator]:
        return [] if self.generator is None else [self.generator]

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        step = td.get(keys.STEP_COUNT).reshape(td.batch_size)
        at = td.get(keys.TAKEOVER_AT, None)
        started = step == 0
        if at is None:
            at, started = torch.full(step.shape, -1, dtype=torch.long), torch.ones_like(started)
        at = at.reshape(step.shape).long()
        if started.any():
            at = torch.where(started, torch.randint(self.low, self.high, step.shape, generator=self.generator), at)
        td.set(keys.TAKEOVER_AT, at.unsqueeze(-1))
        return step == at


class AnyGate(Gate):
    """Take over where any of ``gates`` says so."""

    def __init__(self, *gates: Gate):
        if not gates:
            raise ValueError("AnyGate needs at least one gate")
        self.gates = gates

    def reset(self, mask: torch.Tensor) -> None:
        for g in self.gates:
            g.reset(mask)

    def set_bounds(self, bounds: ActionBounds) -> None:
        for g in self.gates:
            g.set_bounds(bounds)

    def generators(self) -> list[torch.Generator]:
        return generators(*self.gates)

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        out = self.gates[0](td)
        for g in self.gates[1:]:
            out = out | g(td)
        return out
