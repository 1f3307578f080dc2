"""What an operator is: who acts when the policy is taken over, and when they take over.

An :class:`Operator` proposes an expert action for every env of a batch (a
scripted expert, a teleop device, a replayed log). A :class:`Gate` decides,
step by step, whether the operator takes control. A teleop device is both: its
own takeover signal is its gate.

The env's action bounds (:class:`~fdtorchrl.bounds.ActionBounds`, from its action spec) reach an
operator through :meth:`Operator.set_bounds`, called by the session before the first episode.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from tensordict import TensorDictBase

from fdtorchrl.bounds import ActionBounds


class Operator(ABC):
    """Produces the expert action ``[B, A]`` for a batch of observations ``[B, obs_dim]``.

    An operator that draws from a :class:`torch.Generator` of its own declares it: override
    :meth:`generators` to return it, and the session reseeds it in each collector worker after
    the first (worker ``i`` from ``seed + 1000 * i``). An undeclared one is never reseeded, so every
    worker replays the same draws; :class:`~fdtorchrl.session.Session` warns of a generator it finds
    in the operator's attributes but not in :meth:`generators` (see :mod:`fdtorchrl.randomness`).
    """

    @abstractmethod
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The action the operator would execute now, for each env."""

    def reset(self, mask: torch.Tensor) -> None:  # noqa: B027 - an optional hook, not abstract: a stateless operator has nothing to reset
        """Called with the envs that just started an episode (override if the operator has state)."""

    def set_bounds(self, bounds: ActionBounds) -> None:  # noqa: B027 - an optional hook, not abstract: most operators need no bounds
        """Called once, before the first episode, with the env's action bounds (its action spec's).

        Default: nothing; an action outside them is refused where it enters
        (:class:`~fdtorchrl.operators.intervention.InterventionPolicy`). Override to clamp or scale
        to them (a scripted expert, a keyboard), or to refuse an env of another action size (one
        line, before anything is written); a wrapper passes them on to the operator it wraps.
        """

    def generators(self) -> list[torch.Generator]:
        """The generators this operator draws from (default: none; override if it has one)."""
        return []


class Gate(ABC):
    """Decides where the operator takes over: ``gate(td) -> bool [B]``.

    ``td`` holds ``"observation"``, ``"step_count"``, ``"proposed_action"``
    (the policy's next action) and ``"expert_action"`` for every env of the
    batch; the answer is ignored where the operator already has control.
    """

    @abstractmethod
    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        """True where the operator should take control now."""

    def release(self, td: TensorDictBase) -> torch.Tensor:
        """True where the operator hands control back now (default: never; control then lasts
        ``takeover_steps``). A device's hand-back signal or a deadman rule overrides this."""
        return torch.zeros(td.batch_size, dtype=torch.bool)

    def reset(self, mask: torch.Tensor) -> None:  # noqa: B027 - an optional hook, not abstract: a stateless gate has nothing to reset
        """Called with the envs that just started an episode (override if the gate has state)."""

    def set_bounds(self, bounds: ActionBounds) -> None:  # noqa: B027 - an optional hook, not abstract: most gates read no action scale
        """Called before the first episode with the env's action bounds, as :meth:`Operator.set_bounds` (default: nothing;
        :class:`~fdtorchrl.operators.gating.DisagreementGate` measures its gap in units of each dim's half range)."""

    def generators(self) -> list[torch.Generator]:
        """The generators this gate draws from (default: none; override if it has one, as :class:`Operator`)."""
        return []
