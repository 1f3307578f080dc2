"""Action bounds: the box an env's ``"action"`` lives in, read from its TorchRL action spec.

An env states its actions' range in its spec: a ``Bounded`` spec gives ``low`` and ``high`` per dim
(any size, any box: ``[-0.05, 0.05]`` for an arm's deltas beside ``[0, 255]`` for a gripper), an
``Unbounded`` one none. :class:`ActionBounds` is that box, read once (:meth:`ActionBounds.from_spec`),
and everything that checks, clamps or scales an action uses it: the operator wrapper refuses an
operator's action outside it, the correction screen drops a recorded chunk outside it, scripted
experts and imperfect operator models clamp to it, the keyboard and the console map a key to a
fraction of each dim's range. Nothing assumes a size or a range of its own.

Examples:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> b = ActionBounds.from_spec(Bounded(torch.tensor([-0.05] * 3 + [0.0]), torch.tensor([0.05] * 3 + [255.0]), (4,)))
    >>> str(b)
    '[-0.05, 0.05] in dims 0-2, [0, 255] in dim 3'
    >>> b.contains(torch.tensor([[0.05, 0.0, -0.05, 255.0], [0.0, 0.0, 0.0, 256.0]])).tolist()
    [True, False]
    >>> b.problem(torch.tensor([0.0, 0.0, 0.0, 256.0]))
    'dim 3 = 256 is outside [0, 255]'
    >>> b.clamp(torch.tensor([1.0, -1.0, 0.0, -3.0])).tolist()
    [0.05000000074505806, -0.05000000074505806, 0.0, 0.0]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from fdtorchrl import keys


class ActionBounds:
    """Per-dim ``low`` and ``high`` of an action (``-inf`` / ``inf`` where a side is unbounded).

    Args:
        low: ``[A]`` lower bounds (a tensor or a sequence of numbers).
        high: ``[A]`` upper bounds, each ``>= low``.

    Raises:
        ValueError: one line naming the values, for bounds of different shapes, not one-dimensional,
            NaN, or a ``low`` above its ``high``.
    """

    def __init__(self, low: torch.Tensor | Sequence[float], high: torch.Tensor | Sequence[float]):
        low, high = torch.as_tensor(low, dtype=torch.float64).clone(), torch.as_tensor(high, dtype=torch.float64).clone()
        if low.ndim != 1 or low.shape != high.shape or low.numel() == 0:
            raise ValueError(f"action bounds must be two vectors of one size, got low {list(low.shape)} and high {list(high.shape)}")
        bad = torch.isnan(low) | torch.isnan(high) | (low > high)
        if bad.any():
            d = int(bad.nonzero()[0, 0])
            raise ValueError(f"action bounds must have low <= high in every dim, got [{_num(low[d])}, {_num(high[d])}] in dim {d}")
        self.low, self.high = low, high

    # --- building -------------------------------------------------------------------
    @classmethod
    def from_spec(cls, spec) -> ActionBounds:
        """The bounds of a TorchRL action spec: ``Bounded`` (its ``space.low`` / ``space.high``),
        ``Unbounded`` (none), or a ``Composite`` holding ``"action"`` (an env's ``full_action_spec``).
        Leading batch dims must bound every env alike."""
        from torchrl.data import Bounded, Composite, Unbounded

        if isinstance(spec, Composite):
            if keys.ACTION not in spec.keys():
                raise ValueError(f"the action spec has no {keys.ACTION!r} entry (keys: {sorted(map(str, spec.keys()))})")
            spec = spec[keys.ACTION]
        if isinstance(spec, Bounded):
            low, high = spec.low, spec.high  # its space's (ContinuousBox) low and high
        elif isinstance(spec, Unbounded):
            low = torch.full(tuple(spec.shape)[-1:], -torch.inf, dtype=torch.float64)  # a batched spec's shape may hold -1
            high = -low
        else:
            raise TypeError(f"the {keys.ACTION!r} spec must be Bounded or Unbounded (a continuous action), got {type(spec).__name__}")
        if low.ndim == 0:
            raise ValueError(f"the {keys.ACTION!r} spec must be a vector, got shape {list(low.shape)}")
        low, high = low.reshape(-1, low.shape[-1]), high.reshape(-1, high.shape[-1])
        if low.shape[0] > 1 and not (torch.equal(low, low[:1].expand_as(low)) and torch.equal(high, high[:1].expand_as(high))):
            raise ValueError(f"the {keys.ACTION!r} spec bounds its batched envs differently; expected one box for every env")
        return cls(low[0], high[0])

    @classmethod
    def of_env(cls, env) -> ActionBounds:
        """The bounds of ``env``'s ``"action"`` (:meth:`from_spec` of its ``full_action_spec``)."""
        return cls.from_spec(env.full_action_spec)

    @classmethod
    def box(cls, low: float, high: float, dim: int) -> ActionBounds:
        """``[low, high]`` in each of ``dim`` dims."""
        return cls(torch.full((dim,), float(low)), torch.full((dim,), float(high)))

    @classmethod
    def unbounded(cls, dim: int) -> ActionBounds:
        """No bounds, in each of ``dim`` dims (finite values are all that is checked)."""
        return cls.box(-torch.inf, torch.inf, dim)

    def narrowed(self, limit: float) -> ActionBounds:
        """These bounds, also within ``[-limit, limit]`` in every dim (an extra, tighter screen)."""
        return ActionBounds(self.low.clamp(-limit, limit), self.high.clamp(-limit, limit))

    # --- reading ---------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """The action's size ``A``."""
        return self.low.shape[0]

    @property
    def bounded(self) -> bool:
        """Whether any side of any dim is finite."""
        return bool(torch.isfinite(self.low).any() or torch.isfinite(self.high).any())

    @property
    def rest(self) -> torch.Tensor:
        """``[A]`` the action of no motion: 0 where the range holds it, else its nearest bound."""
        return torch.zeros(self.dim, dtype=torch.float64).clamp(self.low, self.high)

    def reach(self, unbounded: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """``([A], [A])``: how far each dim goes below and above :attr:`rest` (``unbounded`` on an open side)."""
        rest = self.rest
        down, up = rest - self.low, self.high - rest
        return torch.where(torch.isfinite(down), down, unbounded), torch.where(torch.isfinite(up), up, unbounded)

    def half_range(self) -> torch.Tensor:
        """``[A]`` half of each dim's range, ``(high - low) / 2`` (1 where a side is unbounded): the action's scale,
        1 in every dim of a ``[-1, 1]`` box."""
        half = (self.high - self.low) / 2
        return torch.where(torch.isfinite(half) & (half > 0), half, 1.0)

    def clamp(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` ``[..., A]`` clamped into the bounds (in ``x``'s dtype; a NaN stays NaN)."""
        self._check_size(x)
        return x.clamp(self.low.to(x), self.high.to(x))

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """``[...]`` bool: each action of ``x`` ``[..., A]`` finite and within the bounds (compared in ``x``'s dtype)."""
        self._check_size(x)
        low, high = self.low.to(dtype=x.dtype, device=x.device), self.high.to(dtype=x.dtype, device=x.device)
        return (torch.isfinite(x) & (x >= low) & (x <= high)).all(-1)

    def problem(self, action: torch.Tensor) -> str | None:
        """What is wrong with one action ``[A]``: its size, its first NaN / inf or out-of-range dim; ``None`` when it fits."""
        if tuple(action.shape) != (self.dim,):
            return f"shape {list(action.shape)} is not [{self.dim}]"
        low, high = self.low.to(action.dtype), self.high.to(action.dtype)
        for d in range(self.dim):
            v = action[d]
            if not torch.isfinite(v):
                return f"dim {d} is {float(v)}"
            if v < low[d] or v > high[d]:
                return f"dim {d} = {_num(v)} is outside [{_num(self.low[d])}, {_num(self.high[d])}]"
        return None

    def _check_size(self, x: torch.Tensor) -> None:
        if x.ndim == 0 or x.shape[-1] != self.dim:
            raise ValueError(f"an action of shape {list(x.shape)} does not fit bounds of {self.dim} dims ({self})")

    def __str__(self) -> str:
        """One line: ``"[-1, 1] in each of its 4 dims"``, ``"[-0.05, 0.05] in dims 0-5, [0, 255] in dim 6"``."""
        if not self.bounded:
            return f"any finite value in each of its {self.dim} dims"
        pairs = [(float(lo), float(hi)) for lo, hi in zip(self.low, self.high)]
        if len(set(pairs)) == 1:
            return f"{_range(*pairs[0])} in each of its {self.dim} dims"
        runs: list[list[int]] = []
        for d in range(self.dim):
            if runs and pairs[runs[-1][0]] == pairs[d]:
                runs[-1][1] = d
            else:
                runs.append([d, d])
        return ", ".join(f"{_range(*pairs[a])} in dim{'s' if b > a else ''} {a}{f'-{b}' if b > a else ''}" for a, b in runs)

    def __repr__(self) -> str:
        return f"ActionBounds({self})"

    def __eq__(self, other) -> bool:
        return isinstance(other, ActionBounds) and torch.equal(self.low, other.low) and torch.equal(self.high, other.high)

    __hash__ = None  # type: ignore[assignment] - mutable tensors inside


def _num(v) -> str:
    return f"{float(v):.6g}"


def _range(low: float, high: float) -> str:
    return f"[{_num(low)}, {_num(high)}]"
