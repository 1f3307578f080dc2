"""A world-action model at toy scale: one joint latent for the action chunk, a future state and a value.

The paper's Cosmos-Policy (section 4.2, appendix A) generates an action chunk
jointly with predicted future states and a value estimate, as frames of a single
latent decoded by one shared denoiser, under an EDM schedule that stops at a
non-zero ``sigma_min``. :class:`WorldActionModel` is that structure with an MLP:

Latent layout. ``noise_shape = (F, C)``: ``F`` frames of ``C`` channels. The first
``ceil(H * A / C)`` frames hold the flattened action chunk, the next
``ceil(S / C)`` the future state ``s'`` (the observation ``H`` steps later,
z-scored with the observation normaliser), the last frame the value (broadcast
over its channels, mapped from ``[0, 1]`` to ``[-1, 1]``); unused channels are 0.
Everything is multiplied by ``latent_scale``, so the latent's spread (about
``sigma_data``) is of the order of ``sigma_min``: as in Cosmos-Policy, the
terminal denoise at ``sigma_min`` is a strong transform, not near-identity.

Sampler (EDM, Karras et al. 2022, first-order). Noise levels
``sigma_0 = sigma_max > ... > sigma_{K-1} = sigma_min`` (Karras' rho = 7
spacing), K - 1 Euler steps of the probability-flow ODE
``dX/dsigma = (X - D(X, sigma)) / sigma`` between them, then the terminal denoise
``X_K = D(X_{K-1}, sigma_min)``. The denoiser is EDM-preconditioned,
``D(X, sigma) = c_skip X + c_out F(c_in X, sigma)``. fdtorchrl's recurrence runs on
the network's input scale, ``y_k = c_in(sigma_k) X_k = X_k / sqrt(sigma_k^2 + sigma_data^2)``
(and ``y_K = X_K / sigma_data``), so ``x(0) = y_0 ~ N(0, I)`` is the noise (EDM's initial
``X_0`` then has the data-plus-noise std ``sqrt(sigma_max^2 + sigma_data^2)`` instead of
``sigma_max``, a 0.1% difference). Every step, the terminal denoise included, is then
``y_{k+1} = scale_k y_k + gain_k F(y_k, t_k)``:

* Euler step, ``r = sigma_{k+1} / sigma_k``:
  ``scale_k = (r + (1 - r) c_skip_k) n_k / n_{k+1}``, ``gain_k = (1 - r) c_out_k / n_{k+1}``
  with ``n_k = sqrt(sigma_k^2 + sigma_data^2)``;
* terminal denoise: ``scale = c_skip n_{K-1} / sigma_data``, ``gain = c_out / sigma_data``.

so the per-step inverters apply to the Euler part unchanged. The terminal step's
inverse map ``y <- (y_K - gain F(y)) / scale`` does not contract (``scale`` is
small): :func:`~fdtorchrl.inversion.joint.joint_inversion` solves it with a short Adam
solve instead, anchored at the base's own pre-terminal state (paper appendix A.1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from fdtorchrl import keys
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy


@dataclass
class WorldActionConfig:
    """Shape, schedule and size of a :class:`WorldActionModel`.

    Attributes:
        obs_dim: observation size (also the predicted future state's).
        action_dim: action size A.
        horizon: chunk length H.
        num_steps: network evaluations K of the sampler: K - 1 Euler steps and the terminal denoise.
        channels: channels C per latent frame.
        sigma_max: noise level the sampler starts from (the paper's 80).
        sigma_min: noise level of the terminal denoise (the paper's 4).
        sigma_data: EDM's data scale in the preconditioning.
        latent_scale: factor from actions, z-scored states and values to latent units.
        rho: Karras' spacing exponent of the noise levels.
        cond_dim: size of the observation conditioning.
        hidden: width of the encoder and denoiser MLPs.
        depth: hidden layers of the denoiser MLP.
        time_features: sinusoidal features of the step time.
    """

    obs_dim: int
    action_dim: int
    horizon: int = 4
    num_steps: int = 10
    channels: int = 32
    sigma_max: float = 80.0
    sigma_min: float = 4.0
    sigma_data: float = 4.0
    latent_scale: float = 5.0
    rho: float = 7.0
    cond_dim: int = 128
    hidden: int = 256
    depth: int = 3
    time_features: int = 16

    def __post_init__(self):
        if self.num_steps < 2:
            raise ValueError(f"WorldActionConfig.num_steps must be >= 2 (Euler steps and a terminal denoise), got {self.num_steps}")
        if not 0 < self.sigma_min < self.sigma_max:
            raise ValueError(f"need 0 < sigma_min < sigma_max, got sigma_min={self.sigma_min}, sigma_max={self.sigma_max}")
        for name in ("obs_dim", "action_dim", "horizon", "channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"WorldActionConfig.{name} must be >= 1, got {getattr(self, name)}")

    def frames(self) -> tuple[int, int, int]:
        """``(action frames, state frames, value frames)``."""
        c = self.channels
        return math.ceil(self.horizon * self.action_dim / c), math.ceil(self.obs_dim / c), 1


class WorldActionModel(FlowMatchingPolicy):
    """A joint world-action latent ``[F, C]`` denoised by one shared network under an EDM schedule.

    :meth:`sample` returns the action chunk; :meth:`predict` also the future state and
    value. The networks are :class:`FlowMatchingPolicy`'s (observation encoder, an MLP
    on ``[y, time features, cond]``), here the EDM denoiser's ``F``. Pretraining
    (:meth:`demo_loss`) needs ``"future_observation"`` and ``"value"`` in the demos
    (:func:`fdtorchrl.pretrain.demo_chunks` writes them).

    Args:
        config: see :class:`WorldActionConfig`.
    """

    family = "wam"
    default_inverter = "joint"
    config_class = WorldActionConfig  # checkpoints and build() (FlowMatchingPolicy's) use it

    def __init__(self, config: WorldActionConfig):
        fa, fs, fv = config.frames()
        super().__init__(
            FlowMatchingConfig(
                obs_dim=config.obs_dim,
                action_dim=config.channels,
                horizon=fa + fs + fv,
                num_steps=config.num_steps,
                cond_dim=config.cond_dim,
                hidden=config.hidden,
                depth=config.depth,
                time_features=config.time_features,
            )
        )
        self.config = config
        self.frame_split = (fa, fs, fv)

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.config.horizon, self.config.action_dim)

    # --- schedule ------------------------------------------------------------
    def sigma(self, t: torch.Tensor) -> torch.Tensor:
        """Noise level at fdtorchrl time ``t`` (``0 -> sigma_max``, ``(K-1)/K -> sigma_min``; Karras spacing)."""
        c = self.config
        u = (torch.as_tensor(t, dtype=torch.float64) * c.num_steps / (c.num_steps - 1)).clamp(0.0, 1.0)
        lo, hi = c.sigma_min ** (1 / c.rho), c.sigma_max ** (1 / c.rho)
        return (hi + u * (lo - hi)) ** c.rho

    def preconditioning(self, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """EDM's ``(c_skip, c_out, c_in)`` at ``sigma``."""
        sd = self.config.sigma_data
        n = (sigma**2 + sd**2).sqrt()
        return sd**2 / n**2, sigma * sd / n, 1 / n

    def step_coefficients(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
        k_total, sd = self.num_steps, self.config.sigma_data
        sig = self.sigma(self.time_grid()[:k_total])  # sigma_0 .. sigma_{K-1}
        c_skip, c_out, _ = self.preconditioning(sig)
        n = (sig**2 + sd**2).sqrt()
        r = sig[1:] / sig[:-1]
        scale = torch.cat([(r + (1 - r) * c_skip[:-1]) * n[:-1] / n[1:], (c_skip[-1:] * n[-1:] / sd)])
        gain = torch.cat([(1 - r) * c_out[:-1] / n[1:], c_out[-1:] / sd])
        return scale.to(dtype), gain.to(dtype)

    # --- latent layout -------------------------------------------------------
    def pack(self, chunks: torch.Tensor, future_obs: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """The clean latent ``x0`` ``[N, F, C]`` in latent units of chunks, future observations and values."""
        c = self.config
        fa, fs, _ = self.frame_split
        n = chunks.shape[0]
        parts = [
            _pad(chunks.reshape(n, -1), fa * c.channels),
            _pad(self.obs_norm(future_obs), fs * c.channels),
            (2 * value.reshape(n, 1) - 1).expand(n, c.channels),
        ]
        return c.latent_scale * torch.cat(parts, dim=-1).view(n, *self.noise_shape)

    def unpack(self, x0: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"action_chunk", "future_observation", "value"}`` of a clean latent ``[*B, F, C]``."""
        c = self.config
        fa, fs, _ = self.frame_split
        flat = x0.flatten(-2) / c.latent_scale
        a = flat[..., : c.horizon * c.action_dim].reshape(*x0.shape[:-2], c.horizon, c.action_dim)
        z = flat[..., fa * c.channels : fa * c.channels + c.obs_dim]
        v = flat[..., (fa + fs) * c.channels :].mean(-1)
        return {keys.ACTION_CHUNK: a, keys.FUTURE_OBS: z * self.obs_norm.std + self.obs_norm.mean, keys.VALUE: (v + 1) / 2}

    def clean_latent(self, y: torch.Tensor) -> torch.Tensor:
        """The clean latent ``X_K`` (latent units) of the sampler's final state ``y_K``."""
        return y * self.config.sigma_data

    def decode(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.unpack(self.clean_latent(x))[keys.ACTION_CHUNK]

    def predict(self, obs: torch.Tensor, noise: torch.Tensor) -> dict[str, torch.Tensor]:
        """Action chunk, future observation and value that ``noise`` produces at ``obs``."""
        self.check_noise(noise, obs.shape[:-1])
        return self.unpack(self.clean_latent(self.sample_from_cond(self.encode(obs), noise)))

    # --- inversion -----------------------------------------------------------
    def inversion_target(self, cond: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
        """The base's own clean latent with only the action slice moved by the expert-minus-base delta.

        Paper section 4.2: the future-state and value frames stay at the base's outputs,
        a minimal-delta swap that stays on the base's manifold. The base's latent is its
        sample from :meth:`reference_noise` (0, the mean of N(0, I)).
        """
        y_base = self.sample_from_cond(cond, self.reference_noise(cond))
        delta = chunks - self.decode(y_base, cond)
        c = self.config
        fa = self.frame_split[0]
        shift = _pad(delta.reshape(delta.shape[0], -1), fa * c.channels) * c.latent_scale / c.sigma_data
        y = y_base.flatten(1).clone()
        y[:, : fa * c.channels] += shift
        return y.view_as(y_base)

    def action_mask(self) -> torch.Tensor:
        """``[F, C]`` True on the action frames."""
        mask = torch.zeros(self.noise_shape, dtype=torch.bool, device=self.device)
        mask[: self.frame_split[0]] = True
        return mask

    # --- training ------------------------------------------------------------
    def demo_loss(self, batch) -> torch.Tensor:
        """EDM denoising loss on the demos' joint latents, at noise levels drawn from the sampler's schedule.

        ``t ~ U(0, (K-1)/K)``, ``sigma = sigma(t)``; the loss is EDM's weighted
        ``||D(x0 + sigma n) - x0||^2 / c_out^2`` written on ``F``'s own target.
        """
        x0 = self.pack(batch.get(keys.EXPERT_CHUNK), batch.get(keys.FUTURE_OBS), batch.get(keys.VALUE))
        n = x0.shape[0]
        t = torch.rand(n, dtype=torch.float64) * (self.num_steps - 1) / self.num_steps
        sigma = self.sigma(t).to(x0.dtype)[:, None, None]
        c_skip, c_out, c_in = self.preconditioning(sigma)
        x_noisy = x0 + sigma * torch.randn_like(x0)
        pred = self.velocity(c_in * x_noisy, t.to(x0.dtype), self.encode(batch.get(keys.OBS)))
        return (pred - (x0 - c_skip * x_noisy) / c_out).pow(2).mean()

    #: none: a world-action model trains on joint latents (:meth:`demo_loss`: chunks, future observations
    #: and values), and action-only fine-tuning (SFT, LoRA-DAgger) has no targets for its state and value
    #: frames; ``None`` removes the inherited one, so a session refuses those algorithms before any work
    training_loss = None


def _pad(x: torch.Tensor, size: int) -> torch.Tensor:
    return torch.nn.functional.pad(x, (0, size - x.shape[-1]))
