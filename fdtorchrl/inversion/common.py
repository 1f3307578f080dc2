"""What every inverter returns, and the checks every inverter runs first."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from fdtorchrl.policies.base import GenerativePolicy, NonInvertibleSamplerError

#: ``||w||^2 / d`` above which a target is outside N(0, I)'s typical set: for ``d`` of 16 (the default chunk)
#: the squared norm per entry of a draw concentrates at 1 with a spread of ``sqrt(2 / d)`` = 0.35, so 3 lies ~6 spreads out
TYPICAL_SQ_NORM = 3.0


@dataclass
class InversionResult:
    """Output of an inverter, one row per chunk.

    Attributes:
        noise: ``w*`` ``[N, H, A]``.
        step_residual: ``[N, K]`` last measured max-abs residual ``|g(x) - x|`` of each step's implicit
            equation (per-step solvers; the step returns ``g(x)``, one contraction further). NaN for
            inverters without a per-step solve.
        contraction: ``[N, K]`` ratio of the first two fixed-point residuals of each step, an
            estimate of ``dt * L``; ``>= 1`` flags a step whose fixed point does not contract.
            NaN where undefined (explicit steps, or a step already solved by its first iterate).
        nfe: ``[N]`` velocity evaluations spent on each chunk (forward passes; the optimisation
            inverters spend as many vector-Jacobian products again).
        converged: ``[N]`` True where every step met the solver's residual tolerance; for solvers
            run without a tolerance, True where no step was flagged non-contracting.
        jacobian_evals: ``[N]`` velocity Jacobians ``[d, d]`` (``d``: the noise's size) spent on each
            chunk, for solvers that form them (:func:`~fdtorchrl.inversion.newton.newton`); ``None``
            for the others.
        atypical: ``[N]`` True where the solve gave ``||w||^2 / d`` above the solver's bound and
            ``noise`` holds the best typical target instead (:mod:`fdtorchrl.inversion.typical`):
            the chunk is outside what the base produces from typical noise. ``None`` for solvers
            without such a bound.
    """

    noise: torch.Tensor
    step_residual: torch.Tensor
    contraction: torch.Tensor
    nfe: torch.Tensor
    converged: torch.Tensor
    jacobian_evals: torch.Tensor | None = None
    atypical: torch.Tensor | None = None

    @property
    def mean_nfe(self) -> float:
        return float(self.nfe.double().mean())


def check_invertible(policy: GenerativePolicy, actions: torch.Tensor) -> None:
    """Raise if ``policy`` cannot be inverted or ``actions`` do not fit its noise shape."""
    if not policy.deterministic:
        raise NonInvertibleSamplerError(
            f"{type(policy).__name__} draws fresh noise at each step; its sample is not a function of its initial noise, so it cannot be inverted. Use its deterministic sampler (e.g. DDIM, eta=0)."
        )
    if actions.ndim != 3 or tuple(actions.shape[-2:]) != tuple(policy.noise_shape):
        raise ValueError(f"action chunks have shape {tuple(actions.shape)}, expected [N, {policy.noise_shape[0]}, {policy.noise_shape[1]}]")


def max_abs(x: torch.Tensor) -> torch.Tensor:
    """Row-wise max-abs of ``x`` ``[N, ...] -> [N]``."""
    return x.flatten(1).abs().amax(1)


def undefined(n: int, steps: int, like: torch.Tensor) -> torch.Tensor:
    return like.new_full((n, steps), float("nan"))


def reverse_euler_pass(policy: GenerativePolicy, cond: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``x_k = (x_{k+1} - gain_k v(x_{k+1}, t_{k+1})) / scale_k`` from ``x_K = actions`` down to ``x_0`` (K evaluations).

    The velocity is evaluated at the known end of each step: for an Euler sampler
    ``x_k = x_{k+1} - dt v(x_{k+1}, t_{k+1})``; for DDIM the one-step-lag inverse of
    diffusers' ``DDIMInverseScheduler``.
    """
    grid = policy.time_grid().to(actions)
    scale, gain = policy.step_coefficients(actions.dtype)
    x = actions
    for k in reversed(range(policy.num_steps)):
        x = (x - gain[k] * policy.velocity(x, grid[k + 1], cond)) / scale[k]
    return x
