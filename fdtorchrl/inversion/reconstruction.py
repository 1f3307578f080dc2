"""Least squares on the whole sampler: the reconstruction error ``||sample(s, w) - a*||`` as a function of ``w``.

Two solves for chunks the per-step equations do not settle, both second order
(the sampler's Jacobian ``d x_K / d w`` is the product of the K steps' Jacobians
``scale_k I + gain_k dv/dx``, ``[d, d]`` per chunk, ``d = H * A``):

* :func:`refine_reconstruction`: Levenberg-Marquardt on the reconstruction error,
  for a chunk whose per-step solve stalled (a step with no root near its start): the
  error is then spread over every step instead of left at the one that failed.
* :func:`typical_target`: the best *typical* target,

      minimise ||sample(s, w) - a*||^2   subject to   ||w||^2 / d <= c,

  for a chunk whose exact inverse is far from typical noise (the chunk is outside what
  the base produces from typical noise: a fact about the base, not the solver).
  Gauss-Newton on the ball from the radial projection of the given noise: each
  iteration solves the linearised least squares restricted to the ball exactly (an
  SVD and a one-dimensional search for the multiplier) and keeps the update, halved
  until it does, only where it lowers the error. Never worse than the radial
  projection, and ``||w||^2 / d <= c`` holds exactly in the result's dtype.

Both count forward velocity evaluations (``nfe``) and ``[d, d]`` velocity Jacobians
(``jacobian_evals``; reverse mode, about ``d`` vector-Jacobian products each).
"""

from __future__ import annotations

import torch

from fdtorchrl.inversion.common import InversionResult, undefined
from fdtorchrl.policies.base import GenerativePolicy


def velocity_jacobian(policy: GenerativePolicy, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dv/dx, v)`` of every chunk: ``[N, d, d]`` and ``[N, H, A]``, one reverse-mode Jacobian per chunk.

    Args:
        policy: the frozen base (its :meth:`velocity` must run under ``torch.func.vmap``).
        x: states ``[N, H, A]``.
        t: the step's time (a scalar).
        cond: conditioning ``[N, ...]`` of the same rows.
    """

    def one(xi: torch.Tensor, ci: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v = policy.velocity(xi[None], t, ci[None])[0]
        return v, v

    jac, v = torch.func.vmap(torch.func.jacrev(one, has_aux=True))(x, cond)
    return jac.reshape(x.shape[0], x[0].numel(), x[0].numel()), v


def sampler_jacobian(policy: GenerativePolicy, cond: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x_K, d x_K / d w)`` of the sampler from ``w``: ``[N, *noise_shape]`` and ``[N, d, d]`` (float64); K Jacobians."""
    grid = policy.time_grid().to(w)
    scale, gain = policy.step_coefficients(w.dtype)
    x, d = w, w[0].numel()
    eye = torch.eye(d, dtype=torch.float64, device=w.device)
    prod = eye.expand(w.shape[0], d, d)
    for k in range(policy.num_steps):
        jv, v = velocity_jacobian(policy, x, grid[k], cond)
        prod = (scale[k].double() * eye + gain[k].double() * jv.double()) @ prod
        x = scale[k] * x + gain[k] * v
    return x, prod


def sq_norm(w: torch.Tensor) -> torch.Tensor:
    """``||w||^2 / d`` of every row ``[N, ...] -> [N]``."""
    return w.flatten(1).pow(2).mean(1)


def into_ball(w: torch.Tensor, c: float) -> torch.Tensor:
    """``w`` scaled radially so that ``||w||^2 / d <= c`` holds exactly (rows already inside are kept)."""
    w = w.clone()
    for _ in range(50):  # the first pass lands within rounding of the sphere; each further one shrinks by a few ulps
        over = sq_norm(w) > c
        if not over.any():
            return w
        factor = (c / sq_norm(w[over]).double()).sqrt() * (1 - 4 * torch.finfo(w.dtype).eps)
        w[over] = w[over] * factor.to(w.dtype).view(-1, *[1] * (w.ndim - 1))
    raise RuntimeError(f"could not scale {int((sq_norm(w) > c).sum())} rows into ||w||^2/d <= {c}")


def _error(policy: GenerativePolicy, cond: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (policy.run_steps(cond, w) - target).flatten(1).double().norm(dim=1)


def _ball_least_squares(p: torch.Tensor, y: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """``argmin ||p u - y||`` over ``||u|| <= radius``, batched: ``p`` ``[N, d, d]``, ``y`` ``[N, d]``, float64."""
    u_mat, s, vh = torch.linalg.svd(p)
    beta = (u_mat.transpose(1, 2) @ y[..., None])[..., 0]
    keep = s > s.amax(1, keepdim=True) * s.shape[1] * torch.finfo(s.dtype).eps  # pseudo-inverse on a singular sampler
    coef = lambda lam: torch.where(keep, s * beta / (s.pow(2) + lam[:, None]).clamp_min(1e-300), 0.0)  # noqa: E731  coordinates in V
    lo = torch.zeros(p.shape[0], dtype=p.dtype, device=p.device)
    inside = coef(lo).norm(dim=1) <= radius
    hi = (s * beta).norm(dim=1) / radius  # ||coef(hi)|| <= radius
    for _ in range(200):  # bisection on the multiplier: ||coef(lam)|| decreases in lam
        mid = (lo + hi) / 2
        big = coef(mid).norm(dim=1) > radius
        lo, hi = torch.where(big, mid, lo), torch.where(big, hi, mid)
    lam = torch.where(inside, torch.zeros_like(hi), hi)
    return (vh.transpose(1, 2) @ coef(lam)[..., None])[..., 0]


def _linearise(policy, cond, target, w, rows, nfe, jac) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole sampler's Jacobian ``p`` and residual ``r`` (float64, flat) at ``w[rows]``; counts the evaluations."""
    x_k, p = sampler_jacobian(policy, cond[rows], w[rows])
    nfe[rows] += policy.num_steps
    jac[rows] += policy.num_steps
    return p, (x_k - target[rows]).flatten(1).double()


def _check_iters(num_iters: int, max_trials: int) -> None:
    if num_iters < 1:
        raise ValueError(f"num_iters must be >= 1, got {num_iters}")
    if max_trials < 1:
        raise ValueError(f"max_trials must be >= 1, got {max_trials}")


@torch.no_grad()
def refine_reconstruction(
    policy: GenerativePolicy,
    cond: torch.Tensor,
    target: torch.Tensor,
    noise: torch.Tensor,
    *,
    num_iters: int = 20,
    max_trials: int = 6,
    rtol: float = 1e-6,
) -> InversionResult:
    """Levenberg-Marquardt on ``||sample(s, w) - target||`` from ``w = noise``.

    Each iteration linearises the sampler (K velocity Jacobians) and tries the damped
    Gauss-Newton update ``-(P^T P + lam s_max^2 I)^{-1} P^T r``; an update that lowers the
    error is kept and ``lam`` shrunk, one that does not is retried with a larger ``lam``
    (at most ``max_trials`` times). The error never rises.

    Args:
        policy: the frozen base.
        cond: ``policy.encode(obs)`` ``[N, ...]``.
        target: the sampler's final states to reconstruct ``[N, *noise_shape]``.
        noise: the start ``[N, *noise_shape]``.

    Keyword Args:
        num_iters: most linearisations.
        max_trials: most damped updates tried per linearisation.
        rtol: a chunk stops once an iteration lowers its error by under ``rtol`` of itself.

    Returns:
        An :class:`InversionResult` (no per-step diagnostics: NaN) with ``jacobian_evals``;
        ``converged`` is True where the error stopped falling (by ``rtol``) before ``num_iters``.
    """
    _check_iters(num_iters, max_trials)
    n, steps = noise.shape[0], policy.num_steps
    w, dev = noise.clone(), noise.device
    nfe, jac = torch.zeros(n, dtype=torch.long, device=dev), torch.zeros(n, dtype=torch.long, device=dev)
    lam = torch.full((n,), 1e-2, dtype=torch.float64, device=dev)
    converged = torch.zeros(n, dtype=torch.bool, device=dev)
    rows = torch.arange(n, device=dev)
    for _ in range(num_iters):
        p, r = _linearise(policy, cond, target, w, rows, nfe, jac)
        start = r.norm(dim=1)
        err = start.clone()
        u_mat, s, vh = torch.linalg.svd(p)
        beta = (u_mat.transpose(1, 2) @ r[..., None])[..., 0]
        improved = torch.zeros(rows.numel(), dtype=torch.bool, device=dev)
        for _ in range(max_trials):
            pending = (~improved).nonzero().squeeze(1)
            if pending.numel() == 0:
                break
            s_p = s[pending]
            coef = -s_p * beta[pending] / (s_p.pow(2) + lam[rows[pending], None] * s_p[:, :1].pow(2)).clamp_min(1e-300)
            delta = (vh[pending].transpose(1, 2) @ coef[..., None])[..., 0]
            w_try = w[rows[pending]] + delta.to(w.dtype).view(-1, *w.shape[1:])
            e_try = _error(policy, cond[rows[pending]], target[rows[pending]], w_try)
            nfe[rows[pending]] += steps
            good = e_try < err[pending]
            idx = pending[good]
            w[rows[idx]], err[idx], improved[idx] = w_try[good], e_try[good], True
            lam[rows[pending]] = torch.where(good, lam[rows[pending]] / 3, lam[rows[pending]] * 4)
        done = (start - err) <= rtol * start
        converged[rows[done]] = True
        rows = rows[~done]
        if rows.numel() == 0:
            break
    nan = undefined(n, steps, noise)
    return InversionResult(w, nan, nan.clone(), nfe, converged, jacobian_evals=jac)


@torch.no_grad()
def typical_target(
    policy: GenerativePolicy,
    cond: torch.Tensor,
    target: torch.Tensor,
    noise: torch.Tensor,
    *,
    max_noise_sq_norm: float,
    num_iters: int = 10,
    max_trials: int = 8,
    rtol: float = 1e-6,
) -> InversionResult:
    """The noise with ``||w||^2 / d <= max_noise_sq_norm`` whose sample is closest to ``target``.

    Args:
        policy: the frozen base.
        cond: ``policy.encode(obs)`` ``[N, ...]``.
        target: the sampler's final states to reconstruct ``[N, *noise_shape]``.
        noise: a start ``[N, *noise_shape]``, e.g. the exact (atypical) inverse; its radial
            projection onto the ball is the first iterate.

    Keyword Args:
        max_noise_sq_norm: ``c``, the bound on ``||w||^2 / d``.
        num_iters: most Gauss-Newton iterations (each: K velocity Jacobians and K evaluations).
        max_trials: most updates tried per iteration (each one half the last).
        rtol: a chunk stops once an iteration lowers its error by under ``rtol`` of itself.

    Returns:
        An :class:`InversionResult` (no per-step diagnostics: NaN) with ``jacobian_evals``;
        ``converged`` is True where the error stopped falling (by ``rtol``) before ``num_iters``.

    Examples:
        >>> import torch
        >>> from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
        >>> base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, hidden=32, cond_dim=8, depth=2))
        >>> obs, noise = torch.randn(5, 3), 4 * torch.randn(5, 4, 2)
        >>> cond = base.encode(obs)
        >>> result = typical_target(base, cond, base.sample(obs, noise), noise, max_noise_sq_norm=2.0)
        >>> bool((result.noise.flatten(1).pow(2).mean(1) <= 2.0).all())
        True
    """
    if not max_noise_sq_norm > 0:
        raise ValueError(f"max_noise_sq_norm must be > 0, got {max_noise_sq_norm}")
    _check_iters(num_iters, max_trials)
    n, steps, d = noise.shape[0], policy.num_steps, noise[0].numel()
    dev = noise.device
    radius = torch.full((n,), (max_noise_sq_norm * d) ** 0.5, dtype=torch.float64, device=dev)
    w = into_ball(noise, max_noise_sq_norm)
    nfe, jac = torch.zeros(n, dtype=torch.long, device=dev), torch.zeros(n, dtype=torch.long, device=dev)
    converged = torch.zeros(n, dtype=torch.bool, device=dev)
    rows = torch.arange(n, device=dev)
    for _ in range(num_iters):
        p, r = _linearise(policy, cond, target, w, rows, nfe, jac)
        start = r.norm(dim=1)
        err = start.clone()
        w_flat = w[rows].flatten(1).double()
        delta = _ball_least_squares(p, (p @ w_flat[..., None])[..., 0] - r, radius[rows]) - w_flat
        alpha = torch.ones(rows.numel(), dtype=torch.float64, device=dev)
        improved = torch.zeros(rows.numel(), dtype=torch.bool, device=dev)
        for _ in range(max_trials):
            pending = (~improved).nonzero().squeeze(1)
            if pending.numel() == 0:
                break
            step = (w_flat[pending] + alpha[pending, None] * delta[pending]).to(w.dtype).view(-1, *w.shape[1:])
            w_try = into_ball(step, max_noise_sq_norm)  # inside already, up to rounding
            e_try = _error(policy, cond[rows[pending]], target[rows[pending]], w_try)
            nfe[rows[pending]] += steps
            good = e_try < err[pending]
            idx = pending[good]
            w[rows[idx]], err[idx], improved[idx] = w_try[good], e_try[good], True
            alpha[pending] /= 2
        done = (start - err) <= rtol * start
        converged[rows[done]] = True
        rows = rows[~done]
        if rows.numel() == 0:
            break
    nan = undefined(n, steps, noise)
    return InversionResult(w, nan, nan.clone(), nfe, converged, jacobian_evals=jac, atypical=torch.ones(n, dtype=torch.bool, device=dev))
