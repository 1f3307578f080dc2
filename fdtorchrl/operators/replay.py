"""Play back a recorded session's corrections: the operator acts, takes over and hands back where it did."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.data.corrections import check_rows, load_corrections
from fdtorchrl.operators.base import Gate, Operator


class ReplayOperator(Operator, Gate):
    """Operator and gate at once: episode ``e`` of the new session replays episode ``e`` of the record.

    Every recorded chunk ``(episode, step, expert_chunk)`` gives the expert's
    actions at steps ``step .. step + H - 1``; the operator takes over at the
    first recorded step of a takeover and hands back after its last (use
    ``takeover_steps=None``). Deployed with the same seeds and settings, it
    reproduces the recorded session's corrections (tested). Takeovers shorter
    than the chunk horizon hold no full chunk and are not recorded, so they are
    not replayed. Episodes are numbered in the order envs start them. Where nothing was recorded
    (the policy acts) it proposes the env's action of no motion (:attr:`ActionBounds.rest
    <fdtorchrl.bounds.ActionBounds.rest>`, zeros where the bounds hold 0; :meth:`set_bounds`).

    Args:
        corrections: rows with ``"episode"``, ``"step"`` and ``"expert_chunk"``.
    """

    def __init__(self, corrections: TensorDictBase):
        check_rows(corrections)
        self.actions: dict[int, dict[int, torch.Tensor]] = {}
        n = corrections.batch_size[0]
        self.action_dim = corrections.get(keys.EXPERT_CHUNK).shape[-1] if n else None
        for i in range(n):
            ep, t = int(corrections.get(keys.EPISODE)[i]), int(corrections.get(keys.STEP)[i])
            for j, a in enumerate(corrections.get(keys.EXPERT_CHUNK)[i]):
                self.actions.setdefault(ep, {})[t + j] = a.clone()
        self.bounds: ActionBounds | None = None
        self._next_episode = 0
        self._episode: torch.Tensor | None = None
        self._step: torch.Tensor | None = None

    @classmethod
    def from_path(cls, path: str | Path) -> ReplayOperator:
        """From a session directory or exported corrections (see :mod:`fdtorchrl.data.corrections`).

        They are read tensors-only and checked (a planted pickle, a missing, truncated or changed
        file raises :class:`~fdtorchrl.io.RunDirError` naming it); nothing under ``path`` is written.
        """
        return cls(load_corrections(path)[0])

    def set_bounds(self, bounds: ActionBounds) -> None:
        if self.action_dim is not None and bounds.dim != self.action_dim:
            raise ValueError(f"the recorded corrections have {self.action_dim}-dim actions, but the env's action has {bounds.dim} ({bounds})")
        self.bounds = bounds

    def reset(self, mask: torch.Tensor) -> None:
        if self._episode is None or self._episode.shape != mask.shape:
            self._episode = torch.full(mask.shape, -1, dtype=torch.long)
            self._step = torch.zeros(mask.shape, dtype=torch.long)
        for b in mask.nonzero().flatten().tolist():
            self._episode[b] = self._next_episode
            self._next_episode += 1
        self._step[mask] = 0

    def _recorded(self, b: int, t: int) -> torch.Tensor | None:
        return self.actions.get(int(self._episode[b]), {}).get(t)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        if self._episode is None:
            raise RuntimeError("ReplayOperator.reset must run before act (InterventionPolicy does this)")
        dim = self.action_dim if self.action_dim is not None else None if self.bounds is None else self.bounds.dim
        if dim is None:
            raise RuntimeError("an empty recording does not know the action's size: set_bounds(the env's bounds) first (the session does)")
        rest = torch.zeros(dim) if self.bounds is None else self.bounds.rest.float()
        out = rest.expand(obs.shape[0], dim).clone()
        for b in range(obs.shape[0]):
            a = self._recorded(b, int(self._step[b]))
            if a is not None:
                out[b] = a
        self._step += 1
        return out

    def _mask(self, td: TensorDictBase) -> torch.Tensor:
        step = td.get(keys.STEP_COUNT).reshape(td.batch_size)
        return torch.tensor([self._recorded(b, int(step[b])) is not None for b in range(step.shape[0])], dtype=torch.bool)

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        return self._mask(td)

    def release(self, td: TensorDictBase) -> torch.Tensor:
        return ~self._mask(td)
