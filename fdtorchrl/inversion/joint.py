"""Joint inversion of a sampler that ends in a strong terminal step (a world-action model's denoise at sigma_min).

Paper appendix A.1. The sampler's last step ``x_K = scale x + gain v(x, t_{K-1})`` is a
terminal denoise whose inverse map ``x <- (x_K - gain v(x)) / scale`` does not contract,
so no explicit reverse step undoes it. :func:`joint_inversion` recovers its input with a
short Adam solve anchored at the base's own pre-terminal state (one network call and
one vector-Jacobian product per Adam step, never through the chained sampler), then
inverts the steps before it with a per-step solver (fixed point, by default).

:func:`action_slice_optimize` is the variant the paper's appendix A.2 replaces: Adam on
the action frames of the noise alone, through the whole chained sampler, with the
other frames held at the reference. It is here to be measured against.
"""

from __future__ import annotations

import torch

from fdtorchrl.inversion.common import InversionResult, check_invertible, max_abs
from fdtorchrl.inversion.per_step import anderson, fixed_point
from fdtorchrl.policies.base import GenerativePolicy

_INNER = {"fixed_point": fixed_point, "anderson": anderson}


def solve_terminal(
    policy: GenerativePolicy, cond: torch.Tensor, target: torch.Tensor, anchor: torch.Tensor, *, num_iters: int, lr: float, tol: float | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Adam on ``||scale x + gain v(x, t_{K-1}) - target||^2`` from ``x = anchor``; per row ``(x, max-abs residual, iterations)``.

    Rows stop once their max-abs residual is at most ``tol`` (each row's loss is its own,
    so Adam's per-element steps keep rows independent); the best iterate of each row is kept.
    """
    k = policy.num_steps - 1
    x = anchor.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([x], lr=lr)
    best = anchor.detach().clone()
    best_r = target.new_full((target.shape[0],), float("inf"))
    iters = torch.zeros(target.shape[0], dtype=torch.long, device=target.device)
    active = torch.ones(target.shape[0], dtype=torch.bool, device=target.device)
    for _ in range(num_iters):
        with torch.enable_grad():
            err = policy.run_steps(cond, x, start=k) - target
            r = max_abs(err.detach())
            better = r < best_r
            best[better], best_r[better] = x.detach()[better], r[better]
            if tol is not None:
                active &= best_r > tol
                if not active.any():
                    break
            iters += active.long()
            loss = (err.pow(2).flatten(1).sum(1) * active).sum()
            opt.zero_grad()
            loss.backward()
        opt.step()
    return best, best_r, iters


@torch.no_grad()
def joint_inversion(
    policy: GenerativePolicy,
    cond: torch.Tensor,
    target: torch.Tensor,
    *,
    terminal_iters: int = 200,
    terminal_lr: float = 0.05,
    terminal_tol: float | None = 1e-3,
    inner: str = "fixed_point",
    **inner_kwargs,
) -> InversionResult:
    """Invert the joint process: Adam for the terminal step, a per-step solver for the rest.

    Args:
        policy: the frozen base (any family; a world-action model's ``inversion_target``
            has built ``target`` from its own clean latent).
        cond: ``policy.encode(obs)``.
        target: the final state ``x_K`` ``[N, *noise_shape]`` to reproduce.

    Keyword Args:
        terminal_iters: most Adam steps of the terminal solve.
        terminal_lr: its learning rate (the state is on the network's unit input scale).
        terminal_tol: stop a row once its terminal residual ``max|x_K(x) - target|`` is at most this.
        inner: per-step solver of the steps before the terminal one, ``"fixed_point"`` or ``"anderson"``.
        **inner_kwargs: passed to it (e.g. ``num_iters=5``).
    """
    check_invertible(policy, target)
    if inner not in _INNER:
        raise ValueError(f"inner must be one of {sorted(_INNER)}, got {inner!r}")
    if terminal_iters < 1 or terminal_lr <= 0:
        raise ValueError(f"need terminal_iters >= 1 and terminal_lr > 0, got {terminal_iters}, {terminal_lr}")
    anchor = policy.run_steps(cond, policy.reference_noise(cond), stop=policy.num_steps - 1)  # the base's own x_{K-1}
    x_pre, terminal_r, iters = solve_terminal(policy, cond, target, anchor, num_iters=terminal_iters, lr=terminal_lr, tol=terminal_tol)
    result = _INNER[inner](policy, cond, x_pre, upto=policy.num_steps - 1, **inner_kwargs)
    result.step_residual[:, -1] = terminal_r
    terminal_ok = terminal_r <= terminal_tol if terminal_tol is not None else torch.ones_like(result.converged)
    return InversionResult(result.noise, result.step_residual, result.contraction, result.nfe + policy.num_steps - 1 + iters, result.converged & terminal_ok)


def action_slice_optimize(policy, cond: torch.Tensor, chunks: torch.Tensor, *, num_iters: int = 100, lr: float = 0.05) -> tuple[torch.Tensor, torch.Tensor]:
    """Appendix A.2's action-only variant: Adam on the action frames of the noise, through the chained sampler.

    The other frames are held at the policy's reference noise; the loss is the action
    reconstruction MSE of ``decode(sample(w))``. Needs ``policy.action_mask()`` (a world-action
    model). Returns ``(noise [N, F, C], action MSE per row [N])`` at the best iterate.
    """
    mask = policy.action_mask().to(cond.device)
    ref = policy.reference_noise(cond).detach()
    w_a = ref.clone().requires_grad_(True)
    opt = torch.optim.Adam([w_a], lr=lr)
    best, best_err = ref.clone(), chunks.new_full((chunks.shape[0],), float("inf"))
    for _ in range(num_iters + 1):
        with torch.enable_grad():
            w = torch.where(mask, w_a, ref)
            err = (policy.decode(policy.sample_from_cond(cond, w), cond) - chunks).pow(2).flatten(1).mean(1)
            better = err.detach() < best_err
            best[better], best_err[better] = w.detach()[better], err.detach()[better]
            opt.zero_grad()
            err.sum().backward()
        opt.step()
    return best, best_err
