"""Action inversion as pure tensor functions: find ``w`` with ``sample(s, w) ≈ a*``.

Every inverter takes the frozen policy, the conditioning ``cond = policy.encode(obs)``
(computed once by the caller) and the target chunks ``actions`` ``[N, H, A]``,
and returns an :class:`InversionResult`. They run backward over the policy's
time grid from ``x_K = a*`` to ``x_0 = w*`` (convention: ``x(0)`` noise,
``x(1)`` action). No inverter backpropagates through the base policy.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from fdtorchrl.policies.base import GenerativePolicy, NonInvertibleSamplerError


@dataclass
class InversionResult:
    """Output of an inverter.

    Attributes:
        noise: ``w*`` ``[N, H, A]``.
        step_residual: ``[N, K]`` max-abs change of the last iterate at each step (0 for explicit steps).
        contraction: ``[N, K]`` ratio of the last two residuals at each step; >= 1 means
            the step's fixed point does not contract (``dt * L >= 1``). NaN where undefined.
        nfe: velocity evaluations per chunk.
    """

    noise: torch.Tensor
    step_residual: torch.Tensor
    contraction: torch.Tensor
    nfe: int


def _check(policy: GenerativePolicy, actions: torch.Tensor) -> None:
    if not policy.deterministic:
        raise NonInvertibleSamplerError(
            f"{type(policy).__name__} draws fresh noise at each step; its sample is not a function of its "
            "initial noise, so it cannot be inverted. Use its deterministic sampler (e.g. DDIM, eta=0)."
        )
    if tuple(actions.shape[-2:]) != tuple(policy.noise_shape):
        raise ValueError(f"action chunks have shape {tuple(actions.shape)}, expected [N, {policy.noise_shape[0]}, {policy.noise_shape[1]}]")


def _max_abs(x: torch.Tensor) -> torch.Tensor:
    return x.flatten(1).abs().amax(1)


@torch.no_grad()
def euler_reverse(policy: GenerativePolicy, cond: torch.Tensor, actions: torch.Tensor) -> InversionResult:
    """One explicit reverse pass: ``x_k = x_{k+1} - dt v(x_{k+1}, t_{k+1})``.

    Evaluates the velocity at the known end of each step instead of its start,
    an O(dt) error per step; the baseline per-step fixed point removes.
    """
    _check(policy, actions)
    grid = policy.time_grid().to(actions)
    x = actions
    for k in reversed(range(policy.num_steps)):
        x = x - (grid[k + 1] - grid[k]) * policy.velocity(x, grid[k + 1], cond)
    n, steps = actions.shape[0], policy.num_steps
    return InversionResult(x, actions.new_zeros(n, steps), actions.new_full((n, steps), float("nan")), steps)


@torch.no_grad()
def fixed_point(policy: GenerativePolicy, cond: torch.Tensor, actions: torch.Tensor, *, num_iters: int = 5) -> InversionResult:
    """Per-step fixed-point inversion (paper eq. 3), the default.

    For ``k = K-1 .. 0`` solve the implicit step ``x_k = x_{k+1} - dt v(x_k, t_k)`` by
    ``x_k^{(m+1)} = x_{k+1} - dt v(x_k^{(m)}, t_k)`` from ``x_k^{(0)} = x_{k+1}``, ``num_iters`` times.
    The map contracts when ``dt * L < 1`` (L: Lipschitz constant of v in x).
    """
    if num_iters < 1:
        raise ValueError(f"num_iters must be >= 1, got {num_iters}")
    _check(policy, actions)
    grid = policy.time_grid().to(actions)
    n, steps = actions.shape[0], policy.num_steps
    residual = actions.new_zeros(n, steps)
    contraction = actions.new_full((n, steps), float("nan"))
    x_next = actions
    for k in reversed(range(steps)):
        dt, t = grid[k + 1] - grid[k], grid[k]
        x, prev = x_next, None
        for _ in range(num_iters):
            x_new = x_next - dt * policy.velocity(x, t, cond)
            r = _max_abs(x_new - x)
            if prev is not None:
                contraction[:, k] = r / prev.clamp_min(1e-30)
            prev, x = r, x_new
        residual[:, k] = prev
        x_next = x
    return InversionResult(x_next, residual, contraction, steps * num_iters)


Inverter = Callable[..., InversionResult]

INVERTERS: dict[str, Inverter] = {"fixed_point": fixed_point, "euler_reverse": euler_reverse}


def get_inverter(name: str) -> Inverter:
    """The inverter registered as ``name``; unknown names list the known ones."""
    if name not in INVERTERS:
        raise KeyError(f"unknown inverter {name!r}; known inverters: {sorted(INVERTERS)}")
    return INVERTERS[name]
