"""Per-step Newton inversion: solve each step's equation where Picard iteration does not converge.

The per-step inverse of the sampler ``x_{k+1} = scale_k x_k + gain_k v(x_k, t_k)``
is the root of

    F_k(x) = scale_k x + gain_k v(x, t_k) - x_{k+1},

which :func:`~fdtorchrl.inversion.per_step.fixed_point` finds only while
``g_k(x) = (x_{k+1} - gain_k v(x, t_k)) / scale_k`` contracts
(``|gain_k / scale_k| * L < 1``; ``dt * L < 1`` for an Euler sampler). The root
exists beyond that wherever the step's Jacobian ``scale_k I + gain_k dv/dx`` is
invertible near it, and Newton's method finds it: the Jacobian of one chunk's
step is ``[H*A, H*A]`` (16 x 16 for H = 4, A = 4), computed exactly for every
chunk at once with ``torch.func.vmap(torch.func.jacrev(...))``, and each update
is damped by backtracking on ``||F_k||`` so that an update that does not reduce
the residual is halved until it does.

Where a step has no root near its start (its residual stalls: on the 5-demo DDIM
bases the first step, for chunks the base does not produce from typical noise),
the chunk is flagged not converged; ``refine_iters`` then spreads its error over
the whole sampler by Levenberg-Marquardt (:mod:`fdtorchrl.inversion.reconstruction`).
Where the solve gives an atypical noise, ``max_noise_sq_norm`` records it in
``atypical`` (``converged & atypical``: the chunk inverts, but only from noise the
base never sees) and returns the best typical target instead.

Cost is counted honestly in :class:`~fdtorchrl.inversion.common.InversionResult`:
``nfe`` counts every forward velocity evaluation (one inside each Jacobian), and
``jacobian_evals`` every per-chunk ``[H*A, H*A]`` velocity Jacobian (reverse mode:
about ``H*A`` vector-Jacobian products each).
"""

from __future__ import annotations

import torch

from fdtorchrl.inversion.common import InversionResult, check_invertible, reverse_euler_pass, undefined
from fdtorchrl.inversion.per_step import _extrapolate
from fdtorchrl.inversion.reconstruction import refine_reconstruction, typical_target, velocity_jacobian
from fdtorchrl.policies.base import GenerativePolicy


class _Counts:
    """Per-chunk evaluations of one solve: forward velocity calls and Jacobians."""

    def __init__(self, n: int, device: torch.device | str = "cpu"):
        self.nfe = torch.zeros(n, dtype=torch.long, device=device)
        self.jac = torch.zeros(n, dtype=torch.long, device=device)


def _newton_step(policy, cond, x_next, x0, a, b, t, counts: _Counts, *, tol: float, max_iters: int, max_backtracks: int):
    """Damped Newton on ``F(x) = a x + b v(x, t) - x_next`` for every chunk; returns ``(x, residual, contraction)``."""
    n, shape = x0.shape[0], x0.shape[1:]
    flat_next = x_next.flatten(1)
    eye = torch.eye(flat_next.shape[1], dtype=torch.float64, device=x_next.device)

    def jac_at(x_flat, rows):
        jv, v = velocity_jacobian(policy, x_flat.view(-1, *shape), t, cond[rows])
        counts.nfe[rows] += 1
        counts.jac[rows] += 1
        return jv, a * x_flat + b * v.flatten(1) - flat_next[rows]

    def residual_at(x_flat, rows):
        counts.nfe[rows] += 1
        return a * x_flat + b * policy.velocity(x_flat.view(-1, *shape), t, cond[rows]).flatten(1) - flat_next[rows]

    def contract(rows_done, jv_done):  # ||dg/dx||_2 at the chunk's last Jacobian: the local |gain / scale| * L
        if rows_done.numel():
            contraction[rows_done] = torch.linalg.matrix_norm((b / a) * jv_done.double(), ord=2).to(x.dtype)

    x = x0.flatten(1).clone()
    residual = x.new_full((n,), float("inf"))
    contraction = x.new_full((n,), float("nan"))
    rows = torch.arange(n, device=x.device)
    jv, f = jac_at(x, rows)
    for it in range(max_iters + 1):
        residual[rows] = f.abs().amax(1) / abs(float(a))  # max|g(x) - x|, as the fixed-point solvers report it
        go = residual[rows] > tol
        if it == max_iters:
            go[:] = False
        contract(rows[~go], jv[~go])
        rows, jv, f = rows[go], jv[go], f[go]
        if rows.numel() == 0:
            break
        delta = _newton_update(a * eye + b * jv.double(), f.double()).to(x.dtype)
        start, merit = x[rows], f.norm(dim=1)
        trial = start + delta
        jv_new, f_new = jac_at(trial, rows)  # the full update's Jacobian is the next iteration's, if accepted
        ok = f_new.norm(dim=1) <= (1 - 1e-4) * merit
        alpha, halved = torch.ones(rows.numel(), dtype=x.dtype, device=x.device), torch.zeros(rows.numel(), dtype=torch.bool, device=x.device)
        for _ in range(max_backtracks):
            pending = (~ok).nonzero().squeeze(1)
            if pending.numel() == 0:
                break
            alpha[pending] /= 2
            x_try = start[pending] + alpha[pending, None] * delta[pending]
            f_try = residual_at(x_try, rows[pending])
            good = f_try.norm(dim=1) <= (1 - 1e-4 * alpha[pending]) * merit[pending]
            accepted = pending[good]
            trial[accepted], f_new[accepted] = x_try[good], f_try[good]
            ok[accepted] = halved[accepted] = True
        redo = halved.nonzero().squeeze(1)
        if redo.numel():  # a damped update: the Jacobian at the accepted point
            jv_new[redo], f_new[redo] = jac_at(trial[redo], rows[redo])
        contract(rows[~ok], jv[~ok])  # no update reduces these chunks' residual: they stop here, not converged
        x[rows[ok]] = trial[ok]
        rows, jv, f = rows[ok], jv_new[ok], f_new[ok]
    return x.view(n, *shape), residual, contraction


def _newton_update(jf: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """``-jf^{-1} f`` per chunk (float64); the least-squares update where ``jf`` is singular."""
    delta, info = torch.linalg.solve_ex(jf, -f)
    bad = info != 0
    if bad.any():
        delta[bad] = torch.linalg.lstsq(jf[bad], -f[bad][..., None], driver="gelsd").solution[..., 0]
    return delta


def _refine(policy, cond, actions, noise, rows, counts: _Counts, *, num_iters: int) -> torch.Tensor:
    """LM on the reconstruction of stalled chunks, from the per-step result or the one-step-lag inverse, whichever is closer."""
    lag = reverse_euler_pass(policy, cond, actions)
    error = lambda w: (policy.run_steps(cond, w) - actions).flatten(1).norm(dim=1)  # noqa: E731
    start = torch.where((error(lag) < error(noise)).view(-1, *[1] * (noise.ndim - 1)), lag, noise)
    ref = refine_reconstruction(policy, cond, actions, start, num_iters=num_iters)
    counts.nfe[rows] += 3 * policy.num_steps + ref.nfe
    counts.jac[rows] += ref.jacobian_evals
    return ref.noise


def _check(num_iters: int, tol: float, warm_start: int, max_backtracks: int, refine_iters: int, max_noise_sq_norm: float | None) -> None:
    if num_iters < 1:
        raise ValueError(f"num_iters must be >= 1, got {num_iters}")
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if warm_start not in (0, 1, 2, 3):
        raise ValueError(f"warm_start is an extrapolation order in 0..3, got {warm_start}")
    if max_backtracks < 0:
        raise ValueError(f"max_backtracks must be >= 0, got {max_backtracks}")
    if refine_iters < 0:
        raise ValueError(f"refine_iters must be >= 0, got {refine_iters}")
    if max_noise_sq_norm is not None and not max_noise_sq_norm > 0:
        raise ValueError(f"max_noise_sq_norm must be > 0 or None, got {max_noise_sq_norm}")


@torch.no_grad()
def newton(
    policy: GenerativePolicy,
    cond: torch.Tensor,
    actions: torch.Tensor,
    *,
    tol: float = 1e-5,
    num_iters: int = 10,
    max_backtracks: int = 8,
    warm_start: int = 1,
    refine_iters: int = 0,
    max_noise_sq_norm: float | None = None,
    typical_iters: int = 10,
) -> InversionResult:
    """Per-step inversion by damped Newton: each step's root, contracting or not.

    For ``k = K-1 .. 0`` solve ``scale_k x_k + gain_k v(x_k, t_k) = x_{k+1}`` by Newton's method
    with exact per-chunk Jacobians and backtracking on the residual norm, stopping each chunk
    once ``max|g_k(x) - x| = max|F_k(x)| / |scale_k|`` is at most ``tol`` (the fixed-point
    solvers' residual). Where the step contracts it agrees with :func:`fixed_point`; where it
    does not (``dt * L >= 1``) it still converges to the step's root.

    Args:
        policy: the frozen base (its :meth:`velocity` must run under ``torch.func.vmap``).
        cond: ``policy.encode(obs)`` ``[N, ...]``.
        actions: the sampler's final states ``x_K`` ``[N, H, A]``.

    Keyword Args:
        tol: per-chunk residual tolerance of each step.
        num_iters: most Newton updates per step.
        max_backtracks: most halvings of an update that does not reduce ``||F_k||``; a chunk
            whose residual no halving reduces stops there, not converged.
        warm_start: order (0-3) of the polynomial extrapolation of the solved steps each step
            starts from (0: ``x_{k+1}``).
        refine_iters: where a chunk's per-step solve stalls (a step with no root near its start:
            the residual no damped update reduces), run this many Levenberg-Marquardt iterations of
            :func:`~fdtorchrl.inversion.reconstruction.refine_reconstruction` on its whole-sampler
            reconstruction error, from the per-step result or the one-step-lag inverse, whichever
            reconstructs better (3 K evaluations to choose; 0: no refinement). Its ``converged``
            stays False.
        max_noise_sq_norm: ``c``; where the solve gives ``||w||^2 / d > c`` (the chunk is outside
            what the base produces from typical noise), return instead the typical target of
            :func:`~fdtorchrl.inversion.reconstruction.typical_target`: the least reconstruction error
            with ``||w||^2 / d <= c`` exactly, and flag the chunk in ``atypical``.
        typical_iters: Gauss-Newton iterations of that constrained solve.

    Returns:
        An :class:`InversionResult` with ``jacobian_evals`` and ``atypical`` set; its step
        residuals and ``converged`` describe the per-step solve (for an atypical chunk, the
        solution its typical target replaced).

    Examples:
        >>> import torch
        >>> from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
        >>> base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, hidden=32, cond_dim=8, depth=2)).double()
        >>> obs, noise = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 4, 2, dtype=torch.float64)
        >>> result = newton(base, base.encode(obs), base.sample(obs, noise), tol=1e-12)
        >>> bool(result.converged.all()), bool(torch.allclose(result.noise, noise, atol=1e-9))
        (True, True)
    """
    _check(num_iters, tol, warm_start, max_backtracks, refine_iters, max_noise_sq_norm)
    check_invertible(policy, actions)
    grid = policy.time_grid().to(actions)
    scale, gain = policy.step_coefficients(actions.dtype)
    n, steps = actions.shape[0], policy.num_steps
    residual, contraction = undefined(n, steps, actions), undefined(n, steps, actions)
    counts = _Counts(n, actions.device)
    solved = [actions]  # x_{k+1}, x_{k+2}, ... newest first
    for k in reversed(range(steps)):
        x0 = _extrapolate(grid, k, solved[: warm_start + 1]) if warm_start else solved[0]
        x, residual[:, k], contraction[:, k] = _newton_step(policy, cond, solved[0], x0, scale[k], gain[k], grid[k], counts, tol=tol, max_iters=num_iters, max_backtracks=max_backtracks)
        solved = [x, *solved[:3]]
    noise, converged = solved[0], (residual <= tol).all(1)
    if refine_iters and not converged.all():
        stalled = ~converged
        noise = noise.clone()
        noise[stalled] = _refine(policy, cond[stalled], actions[stalled], noise[stalled], stalled, counts, num_iters=refine_iters)
    atypical = torch.zeros(n, dtype=torch.bool, device=noise.device)
    if max_noise_sq_norm is not None:
        atypical = noise.flatten(1).pow(2).mean(1) > max_noise_sq_norm
        if atypical.any():
            typ = typical_target(policy, cond[atypical], actions[atypical], noise[atypical], max_noise_sq_norm=max_noise_sq_norm, num_iters=typical_iters)
            noise = noise.clone()
            noise[atypical] = typ.noise
            counts.nfe[atypical] += typ.nfe
            counts.jac[atypical] += typ.jacobian_evals
    return InversionResult(noise, residual, contraction, counts.nfe, converged, jacobian_evals=counts.jac, atypical=atypical)
