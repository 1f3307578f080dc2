"""Inverters that correct the whole trajectory's reconstruction residual at once.

These are the image-diffusion standards the paper compares against (appendix
B.1): they see only the global residual ``a* - sample(s, w)``, which they cannot
attribute to any single step.

* :func:`trajectory_fixed_point`: residual correction of the reverse pass's
  target (``k`` outer iterations of one forward and one reverse pass each).
* :func:`optimize`: Adam on the reconstruction loss back-propagated through the
  frozen sampler, from an Euler-reverse (or per-step fixed-point, or zero) start,
  with an optional Gaussian prior term ``prior_weight * ||w||^2 / d``: the
  prior-regularised (MAP) variant that trades reconstruction for typical noise.
"""

from __future__ import annotations

import torch

from fdtorchrl.inversion.common import InversionResult, check_invertible, reverse_euler_pass, undefined
from fdtorchrl.policies.base import GenerativePolicy


def _result(noise: torch.Tensor, steps: int, nfe: int) -> InversionResult:
    n = noise.shape[0]
    nan = undefined(n, steps, noise)
    return InversionResult(noise, nan, nan.clone(), torch.full((n,), nfe, device=noise.device), torch.ones(n, dtype=torch.bool, device=noise.device))


@torch.no_grad()
def trajectory_fixed_point(policy: GenerativePolicy, cond: torch.Tensor, actions: torch.Tensor, *, num_iters: int = 5) -> InversionResult:
    """Trajectory-level fixed point: ``y <- y + (a* - sample(ER(y)))``, ``w = ER(y)``, from ``y = a*``.

    ``ER`` is the explicit Euler reverse pass. Each outer iteration costs one
    forward and one reverse pass (``2K`` evaluations), plus ``K`` for the start.
    """
    if num_iters < 1:
        raise ValueError(f"num_iters must be >= 1, got {num_iters}")
    check_invertible(policy, actions)
    y = actions
    w = reverse_euler_pass(policy, cond, y)
    for _ in range(num_iters):
        y = y + (actions - policy.sample_from_cond(cond, w))
        w = reverse_euler_pass(policy, cond, y)
    return _result(w, policy.num_steps, policy.num_steps * (1 + 2 * num_iters))


INITS = ("euler_reverse", "fixed_point", "zeros")


def optimize(
    policy: GenerativePolicy,
    cond: torch.Tensor,
    actions: torch.Tensor,
    *,
    num_iters: int = 20,
    lr: float = 1e-2,
    init: str = "euler_reverse",
    prior_weight: float = 0.0,
) -> InversionResult:
    """Adam on ``mean((sample(s, w) - a*)^2) + prior_weight * mean(w^2)`` per chunk.

    Gradients reach ``w`` only (``torch.autograd.grad``): the base's parameters
    are never touched. ``prior_weight`` is the action-noise variance of a MAP
    reading (Gaussian prior on ``w``, Gaussian error on ``a*``); 0 is plain
    reconstruction.

    Args:
        num_iters: Adam steps.
        lr: Adam learning rate.
        init: ``"euler_reverse"``, ``"fixed_point"`` (per-step FP, M = 5) or ``"zeros"``.
        prior_weight: weight of the Gaussian prior term (>= 0).
    """
    from fdtorchrl.inversion.per_step import fixed_point

    if num_iters < 1 or lr <= 0 or prior_weight < 0:
        raise ValueError(f"need num_iters >= 1, lr > 0, prior_weight >= 0; got {num_iters}, {lr}, {prior_weight}")
    if init not in INITS:
        raise ValueError(f"init must be one of {INITS}, got {init!r}")
    check_invertible(policy, actions)
    cond, actions = cond.detach(), actions.detach()
    k = policy.num_steps
    with torch.no_grad():
        if init == "euler_reverse":
            w0, nfe = reverse_euler_pass(policy, cond, actions), k
        elif init == "fixed_point":
            w0, nfe = fixed_point(policy, cond, actions).noise, 5 * k
        else:
            w0, nfe = torch.zeros_like(actions), 0
    w = w0.clone().requires_grad_(True)
    opt = torch.optim.Adam([w], lr=lr)
    with torch.enable_grad():
        for _ in range(num_iters):
            loss = (policy.sample_from_cond(cond, w) - actions).pow(2).flatten(1).mean(1)
            if prior_weight:
                loss = loss + prior_weight * w.pow(2).flatten(1).mean(1)
            (grad,) = torch.autograd.grad(loss.sum(), [w])
            w.grad = grad
            opt.step()
    return _result(w.detach(), k, nfe + k * num_iters)
