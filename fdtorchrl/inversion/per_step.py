"""Per-step inverters: walk the time grid backward and solve each step's implicit equation.

The forward sampler's step ``x_{k+1} = x_k + dt v(x_k, t_k)`` is undone by
finding the fixed point of ``g_k(x) = x_{k+1} - dt v(x, t_k)`` for ``k = K-1 .. 0``
(paper eq. 3). The map contracts when ``dt * L < 1`` (``L``: Lipschitz
constant of ``v`` in ``x``). For a sampler with step coefficients
``x_{k+1} = scale_k x_k + gain_k v(x_k, t_k)`` (DDIM) the map is
``g_k(x) = (x_{k+1} - gain_k v(x, t_k)) / scale_k``, contracting when
``|gain_k / scale_k| * L < 1``. Two solvers of that equation:

* :func:`fixed_point`: Picard iteration ``x <- g_k(x)``: by default until the residual is at most
  :data:`DEFAULT_TOL` (at most :data:`DEFAULT_MAX_ITERS` iterations per step), or a fixed M
  iterations when ``num_iters`` is given alone (the paper's M = 5).
* :func:`anderson`: Anderson acceleration of the same map, started from a
  free linear extrapolation of the already-solved steps; for a smooth field it
  reaches a given residual in far fewer velocity evaluations (on our bases,
  FP M = 10's accuracy with under half its evaluations).

Both stop each chunk once its residual ``max|g_k(x) - x|`` is at most ``tol``
(when given), evaluate the velocity only on chunks still iterating, and flag
chunks that never met ``tol`` in :attr:`InversionResult.converged`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from fdtorchrl.inversion.common import InversionResult, check_invertible, reverse_euler_pass, undefined
from fdtorchrl.policies.base import GenerativePolicy

StepMap = Callable[[torch.Tensor, "torch.Tensor | None"], torch.Tensor]

#: :func:`fixed_point`'s default stop: a step's residual ``max|g(x) - x|`` at most this (a few float32
#: ulps of a unit-scale chunk), so a coarse grid (4 Euler or 7 DDIM steps) iterates until it converges
#: instead of stopping at a fixed 5 (noise MSE 1e-9 there); a 10-step flow-matching base meets it in
#: 3 iterations per step (today's M = 5 result to 2e-7).
DEFAULT_TOL = 1e-6
#: the most iterations per step under the default tolerance
DEFAULT_MAX_ITERS = 50
#: a chunk whose residual grows past this multiple of its first one stops iterating (a step that does
#: not contract, dt * L >= 1, only grows further; it is flagged not converged)
DIVERGED = 1e3


@torch.no_grad()
def euler_reverse(policy: GenerativePolicy, cond: torch.Tensor, actions: torch.Tensor) -> InversionResult:
    """One explicit reverse pass: ``x_k = x_{k+1} - dt v(x_{k+1}, t_{k+1})``.

    Evaluates the velocity at the known end of each step instead of its start:
    an O(dt) error per step that the per-step solvers remove.
    """
    check_invertible(policy, actions)
    n, steps = actions.shape[0], policy.num_steps
    nan = undefined(n, steps, actions)
    return InversionResult(reverse_euler_pass(policy, cond, actions), nan, nan.clone(), torch.full((n,), steps, device=actions.device), torch.ones(n, dtype=torch.bool, device=actions.device))


class _StepStats:
    """Per-chunk bookkeeping of one step's solve: residual, contraction estimate, evaluations."""

    def __init__(self, n: int, like: torch.Tensor):
        self.residual = like.new_full((n,), float("inf"))
        self.first = like.new_full((n,), float("nan"))
        self.contraction = like.new_full((n,), float("nan"))
        self.nfe = torch.zeros(n, dtype=torch.long, device=like.device)
        self.floor = 1e3 * torch.finfo(like.dtype).eps  # residuals below this are rounding, not contraction

    def record(self, rows: torch.Tensor | None, r: torch.Tensor, iteration: int) -> None:
        sel = slice(None) if rows is None else rows
        self.residual[sel] = r
        self.nfe[sel] += 1
        if iteration == 0:
            self.first[sel] = r
        elif iteration == 1:
            prev = self.first[sel]
            self.contraction[sel] = torch.where(prev > self.floor, r / prev.clamp_min(self.floor), torch.nan)


def _finish(out: torch.Tensor, rows: torch.Tensor | None, done: torch.Tensor, value: torch.Tensor) -> tuple[bool, torch.Tensor | None, torch.Tensor | None]:
    """Write the rows that met the tolerance into ``out``; returns (all done, active rows, keep mask or None)."""
    n_done = int(done.sum())
    if n_done == 0:
        return False, rows, None
    idx = torch.arange(out.shape[0], device=out.device) if rows is None else rows
    if n_done == done.numel():
        out[idx] = value.view(-1, *out.shape[1:])
        return True, None, None
    out[idx[done]] = value[done].view(-1, *out.shape[1:])
    return False, idx[~done], ~done


def _picard(g: StepMap, x0: torch.Tensor, stats: _StepStats, *, max_iters: int, tol: float | None, safeguard: bool = False) -> torch.Tensor:
    out, x, rows = x0.clone(), x0, None
    if safeguard:  # the lowest-residual update of each chunk, in case its iterates diverge
        best, best_r = x0.clone(), x0.new_full((x0.shape[0],), float("inf"))
    for i in range(max_iters):
        gx = g(x, rows)
        r = (gx - x).flatten(1).abs().amax(1)
        stats.record(rows, r, i)
        if safeguard:
            idx = torch.arange(x0.shape[0], device=x0.device) if rows is None else rows
            better = r < best_r[idx]
            best[idx[better]], best_r[idx[better]] = gx[better], r[better]
        x = gx
        if tol is not None:
            stop = (r <= tol) | ~torch.isfinite(r) | (r > DIVERGED * stats.first[slice(None) if rows is None else rows])
            finished, rows, keep = _finish(out, rows, stop, gx)
            if finished:
                return out
            if keep is not None:
                x = gx[keep]
    out[slice(None) if rows is None else rows] = x
    if safeguard:
        stats.residual.copy_(best_r)
        return best
    return out


def _anderson(g: StepMap, x0: torch.Tensor, stats: _StepStats, *, max_iters: int, tol: float | None, memory: int, reg: float) -> torch.Tensor:
    """Type-II Anderson acceleration of ``x <- g(x)``, batched with an independent least squares per chunk."""
    n, shape = x0.shape[0], x0.shape[1:]
    out, x, rows = x0.clone(), x0.flatten(1), None
    d_f = x.new_zeros(n, x.shape[1], memory)
    d_g = torch.zeros_like(d_f)
    f_prev = g_prev = None
    for i in range(max_iters):
        gx = g(x.view(-1, *shape), rows).flatten(1)
        f = gx - x
        r = f.abs().amax(1)
        stats.record(rows, r, i)
        if tol is not None:
            finished, rows, keep = _finish(out, rows, r <= tol, gx)
            if finished:
                return out
            if keep is not None:
                f, gx, d_f, d_g = f[keep], gx[keep], d_f[keep], d_g[keep]
                if f_prev is not None:
                    f_prev, g_prev = f_prev[keep], g_prev[keep]
        if i == max_iters - 1:
            x = gx
            break
        if f_prev is None:
            x = gx  # the first update is a plain fixed-point step
        else:
            col = (i - 1) % memory
            d_f[:, :, col], d_g[:, :, col] = f - f_prev, gx - g_prev
            used = min(i, memory)
            a = d_f[:, :, :used].double()
            normal = a.transpose(1, 2) @ torch.cat([a, f.double()[..., None]], 2)  # [A^T A | A^T f]
            gram, rhs = normal[..., :used], normal[..., used:]
            gram.diagonal(dim1=1, dim2=2).add_(reg * gram.diagonal(dim1=1, dim2=2).mean(1, keepdim=True) + 1e-300)
            gamma = torch.linalg.solve(gram, rhs).to(gx.dtype)
            x = gx - (d_g[:, :, :used] @ gamma).squeeze(-1)
        f_prev, g_prev = f, gx
    out[slice(None) if rows is None else rows] = x.view(-1, *shape)
    return out


def _extrapolate(grid: torch.Tensor, k: int, solved: list[torch.Tensor]) -> torch.Tensor:
    """Polynomial extrapolation to ``t_k`` of the solved states at ``t_{k+1}, t_{k+2}, ...`` (Lagrange form)."""
    times = grid[k + 1 : k + 1 + len(solved)]
    x0 = torch.zeros_like(solved[0])
    for j, xj in enumerate(solved):
        others = torch.cat([times[:j], times[j + 1 :]])
        x0 = x0 + torch.prod((grid[k] - others) / (times[j] - others)) * xj
    return x0


def _solve_steps(policy: GenerativePolicy, cond: torch.Tensor, actions: torch.Tensor, solve, *, warm_start: int, tol: float | None, upto: int | None = None) -> InversionResult:
    check_invertible(policy, actions)
    grid = policy.time_grid().to(actions)
    scale, gain = policy.step_coefficients(actions.dtype)
    n, steps = actions.shape[0], policy.num_steps
    upto = steps if upto is None else upto
    if not 1 <= upto <= steps:
        raise ValueError(f"upto must be in 1..{steps} (the sampler's steps), got {upto}")
    residual, contraction = undefined(n, steps, actions), undefined(n, steps, actions)
    nfe = torch.zeros(n, dtype=torch.long, device=actions.device)
    solved = [actions]  # x_{k+1}, x_{k+2}, ... newest first
    for k in reversed(range(upto)):
        a, b, t, x_next = scale[k], gain[k], grid[k], solved[0]

        def g(x: torch.Tensor, rows: torch.Tensor | None, x_next=x_next, a=a, b=b, t=t) -> torch.Tensor:
            if rows is None:
                return (x_next - b * policy.velocity(x, t, cond)) / a
            return (x_next[rows] - b * policy.velocity(x, t, cond[rows])) / a

        # warm start: extrapolate the solved trajectory (free; order 0 is the paper's x_k = x_{k+1})
        x0 = _extrapolate(grid, k, solved[: warm_start + 1]) if warm_start else x_next
        stats = _StepStats(n, actions)
        x = solve(g, x0, stats)
        residual[:, k], contraction[:, k] = stats.residual, stats.contraction
        nfe += stats.nfe
        solved = [x, *solved[:3]]
    if tol is None:
        converged = ~(contraction >= 1).any(1)
    else:
        converged = (residual[:, :upto] <= tol).all(1)
    return InversionResult(solved[0], residual, contraction, nfe, converged)


def _check_warm(order: int) -> None:
    if order not in (0, 1, 2, 3):
        raise ValueError(f"warm_start is an extrapolation order in 0..3, got {order}")


def _check_iters(num_iters: int, tol: float | None) -> None:
    if num_iters < 1:
        raise ValueError(f"num_iters must be >= 1, got {num_iters}")
    if tol is not None and not tol > 0:
        raise ValueError(f"tol must be > 0 or None, got {tol}")


@torch.no_grad()
def fixed_point(
    policy: GenerativePolicy,
    cond: torch.Tensor,
    actions: torch.Tensor,
    *,
    num_iters: int | None = None,
    tol: float | None | str = "auto",
    warm_start: int = 0,
    upto: int | None = None,
    safeguard: bool = False,
) -> InversionResult:
    """Per-step fixed-point inversion (paper eq. 3), the default.

    For ``k = K-1 .. 0`` iterate ``x_k <- x_{k+1} - dt v(x_k, t_k)`` from ``x_k = x_{k+1}``,
    by default until the step's residual is at most :data:`DEFAULT_TOL` (at most
    :data:`DEFAULT_MAX_ITERS` iterations; a chunk whose residual grows :data:`DIVERGED`-fold
    stops early). ``result.nfe`` counts the iterations spent, ``result.converged`` flags the
    chunks whose every step met the tolerance.

    Args:
        num_iters: iterations M per step: exactly M when given without ``tol`` (``num_iters=5``:
            the paper's fixed M = 5), the most when a tolerance applies (``None``: :data:`DEFAULT_MAX_ITERS`).
        tol: stop a chunk's step once its residual ``max|g(x) - x|`` is at most ``tol``; ``"auto"``:
            :data:`DEFAULT_TOL` unless ``num_iters`` is given, ``None``: no tolerance (fixed M).
        warm_start: start each step from a polynomial extrapolation of this order (1-3) of the
            solved steps instead of ``x_{k+1}`` (0, the paper's start).
        upto: invert only the first ``upto`` steps; ``actions`` is then the state ``x_upto``
            (``None``: every step, ``actions = x_K``).
        safeguard: return each step's lowest-residual update instead of the last one, so a
            step whose map does not contract (``dt * L >= 1``: its iterates grow) is left near
            its first, one-step-lag-like update instead of diverging. Where the map contracts
            the residuals fall and the result is the unguarded one.
    """
    if isinstance(tol, str):
        if tol != "auto":
            raise ValueError(f"tol must be a float > 0, None or 'auto', got {tol!r}")
        tol = DEFAULT_TOL if num_iters is None else None
    num_iters = DEFAULT_MAX_ITERS if num_iters is None else num_iters
    _check_iters(num_iters, tol)
    _check_warm(warm_start)
    return _solve_steps(policy, cond, actions, lambda g, x0, s: _picard(g, x0, s, max_iters=num_iters, tol=tol, safeguard=safeguard), warm_start=warm_start, tol=tol, upto=upto)


@torch.no_grad()
def anderson(
    policy: GenerativePolicy,
    cond: torch.Tensor,
    actions: torch.Tensor,
    *,
    tol: float | None = 1e-4,
    num_iters: int = 10,
    memory: int = 3,
    reg: float = 1e-10,
    warm_start: int = 1,
    upto: int | None = None,
) -> InversionResult:
    """Per-step inversion with Anderson-accelerated fixed point (type II, ``memory`` past residuals).

    Each step mixes the last ``memory`` fixed-point updates with the weights that
    minimise the linearised residual (a small ridge-regularised least squares
    per chunk). On an affine step it is exact once ``memory`` reaches the
    step's effective dimension; on a smooth field it converges superlinearly.

    Args:
        tol: stop a chunk's step once its residual ``max|g(x) - x|`` is at most ``tol``.
        num_iters: most velocity evaluations per step.
        memory: past residuals mixed per update.
        reg: ridge on the least squares, relative to its mean diagonal.
        warm_start: order (0-3) of the polynomial extrapolation of the solved steps each step starts from.
        upto: invert only the first ``upto`` steps (see :func:`fixed_point`).
    """
    _check_iters(num_iters, tol)
    _check_warm(warm_start)
    if memory < 1:
        raise ValueError(f"memory must be >= 1, got {memory}")
    return _solve_steps(policy, cond, actions, lambda g, x0, s: _anderson(g, x0, s, max_iters=num_iters, tol=tol, memory=memory, reg=reg), warm_start=warm_start, tol=tol, upto=upto)
