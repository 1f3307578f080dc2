"""A diffusion action head: epsilon-prediction over action chunks, sampled with DDIM.

Convention. Diffusion runs its noise level down, from ``alpha_bar ~ 0`` (pure
noise) to ``alpha_bar = 1`` (the clean chunk). fdtorchrl's time runs up, so
``t`` here is ``1 - `` the diffusion time: ``alpha_bar(t)`` grows from
``alpha_bar(0) = alpha_min`` to ``alpha_bar(1) = 1`` (a cosine schedule), and
``x(0)`` is the ``N(0, I)`` noise DDIM starts from. One deterministic DDIM
step (eta = 0) from ``t_k`` to ``t_{k+1}``,

    x_{k+1} = sqrt(ab_{k+1}) * x0_hat + sqrt(1 - ab_{k+1}) * eps(x_k, t_k),
    x0_hat  = (x_k - sqrt(1 - ab_k) * eps(x_k, t_k)) / sqrt(ab_k),

is ``x_{k+1} = scale_k x_k + gain_k eps(x_k, t_k)`` with
``scale_k = sqrt(ab_{k+1} / ab_k)`` and
``gain_k = sqrt(1 - ab_{k+1}) - scale_k sqrt(1 - ab_k)``: the probability-flow
ODE's exact DDIM discretisation, in the step form of
:class:`~fdtorchrl.policies.base.GenerativePolicy`, so every inverter applies.
The per-step inverse ``x_k = (x_{k+1} - gain_k eps(x_k, t_k)) / scale_k`` is the
fixed point that exact-inversion methods solve; evaluating ``eps`` at
``(x_{k+1}, t_{k+1})`` instead is the one-step-lag inverse of diffusers'
``DDIMInverseScheduler`` (:func:`~fdtorchrl.inversion.per_step.euler_reverse`).

With ``eta > 0`` the sampler adds fresh noise at every step (DDPM-like): its
chunk is not a function of its initial noise, ``deterministic`` is False and
inversion refuses it. No clamping of ``x0_hat`` is offered, so no step leaves
the invertible form.
"""

from __future__ import annotations

import math

import torch

from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy


def cosine_alpha_bar(t: torch.Tensor, *, alpha_min: float = 5e-3, offset: float = 0.008) -> torch.Tensor:
    """``alpha_bar`` at fdtorchrl time ``t`` (0: noise, 1: clean), the cosine schedule clipped at ``alpha_min``."""
    u = 1.0 - t  # diffusion time
    f = torch.cos((u + offset) / (1 + offset) * math.pi / 2) ** 2 / math.cos(offset / (1 + offset) * math.pi / 2) ** 2
    return f.clamp(alpha_min, 1.0)


class DDIMPolicy(FlowMatchingPolicy):
    """Epsilon network ``eps(x, t, cond)`` over an ``(H, A)`` chunk, sampled with K DDIM steps.

    The networks are :class:`FlowMatchingPolicy`'s (an observation encoder and
    an MLP on ``[x, time features, cond]``); :meth:`velocity` returns the
    predicted noise, and :meth:`step_coefficients` the DDIM steps.

    Args:
        config: sizes, see :class:`~fdtorchrl.policies.flow_matching.FlowMatchingConfig`.
        eta: DDIM's stochasticity; 0 (the default) is deterministic and invertible.
        alpha_min: ``alpha_bar`` at the noise end (5e-3, about Stable Diffusion's; at 1e-4 the
            first step's inverse map stops contracting on our trained bases).
    """

    family = "ddim"
    #: Newton per step (its first steps need not contract), and where the chunk needs atypical noise the
    #: best typical target instead (on the Lift base 79% of scripted-expert corrections do: benchmarks/README.md)
    default_inverter = "newton_typical"

    def __init__(self, config: FlowMatchingConfig, *, eta: float = 0.0, alpha_min: float = 5e-3):
        super().__init__(config)
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        if not 0 < alpha_min < 1:
            raise ValueError(f"alpha_min must be in (0, 1), got {alpha_min}")
        self.eta, self.alpha_min = eta, alpha_min
        self.deterministic = eta == 0

    def alpha_bar(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """``[K + 1]`` ``alpha_bar`` on the time grid (increasing to 1)."""
        return cosine_alpha_bar(self.time_grid(), alpha_min=self.alpha_min).to(dtype)

    def step_coefficients(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
        ab = cosine_alpha_bar(self.time_grid(), alpha_min=self.alpha_min)  # float64, then cast: the same coefficients at every dtype
        scale = (ab[1:] / ab[:-1]).sqrt()
        gain = (1 - ab[1:]).sqrt() - scale * (1 - ab[:-1]).sqrt()
        return scale.to(dtype), gain.to(dtype)

    def sample_from_cond(self, cond: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        if self.eta == 0:
            return super().sample_from_cond(cond, noise)
        grid, ab = self.time_grid().to(noise), self.alpha_bar(noise.dtype)
        x = noise
        for k in range(self.num_steps):  # DDIM with eta > 0: fresh noise every step
            eps = self.velocity(x, grid[k], cond)
            x0 = (x - (1 - ab[k]).sqrt() * eps) / ab[k].sqrt()
            sigma = self.eta * ((1 - ab[k + 1]) / (1 - ab[k]) * (1 - ab[k] / ab[k + 1])).clamp_min(0).sqrt()
            x = ab[k + 1].sqrt() * x0 + (1 - ab[k + 1] - sigma**2).clamp_min(0).sqrt() * eps + sigma * torch.randn_like(x)
        return x

    def training_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Epsilon-prediction loss: ``x_t = sqrt(ab) a + sqrt(1 - ab) eps``, ``t ~ U(0, 1)``."""
        noise = torch.randn_like(actions)
        t = torch.rand(actions.shape[0], device=actions.device, dtype=actions.dtype)
        ab = cosine_alpha_bar(t, alpha_min=self.alpha_min)[:, None, None]
        x_t = ab.sqrt() * actions + (1 - ab).sqrt() * noise
        return (self.velocity(x_t, t, self.encode(obs)) - noise).pow(2).mean()

    def checkpoint(self) -> dict:
        return {**super().checkpoint(), "eta": self.eta, "alpha_min": self.alpha_min}

    @classmethod
    def shell(cls, ckpt: dict) -> DDIMPolicy:
        return cls(FlowMatchingConfig(**ckpt["config"]), eta=ckpt["eta"], alpha_min=ckpt["alpha_min"])
