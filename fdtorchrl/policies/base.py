"""The base-policy contract every generative family implements.

Time convention (the paper's): ``x(0)`` is the noise ``w``, ``x(1)`` is the
action chunk. A sampler is the explicit recurrence

    x_{k+1} = scale_k * x_k + gain_k * velocity(x_k, t_k, cond),   k = 0..K-1,

on the grid ``t_0 = 0 < t_1 < ... < t_K = 1`` returned by :meth:`time_grid`,
with the step coefficients of :meth:`step_coefficients`: ``(1, dt_k)`` for an
Euler sampler (flow matching). Families whose native sampler runs another way
(DDIM from t=1 to 0, EDM over sigma) express it in this form, so that every
inverter applies unchanged: the per-step inverse solves
``x_k = (x_{k+1} - gain_k * velocity(x_k, t_k)) / scale_k``.

The sampler's final state ``x_K`` is the action chunk for an action head. A
family whose generative variable is larger than the chunk (a world-action
model: one joint latent with action, future-state and value slices) declares
:attr:`action_shape` apart from :attr:`noise_shape`, reads the chunk out of
``x_K`` in :meth:`decode`, and says in :meth:`inversion_target` which final
state an expert chunk should be inverted from.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn


class NonInvertibleSamplerError(RuntimeError):
    """Raised when inversion is asked of a sampler that is not deterministic given its noise."""


class GenerativePolicy(nn.Module, ABC):
    """A frozen noise-to-action map ``a = sample(obs, w)``.

    Subclasses define :attr:`noise_shape` ``(H, A)``, :attr:`num_steps` ``K``,
    :meth:`encode`, and :meth:`velocity`. :meth:`sample` then runs the K-step
    explicit sampler; :attr:`deterministic` is ``False`` for samplers that
    draw fresh noise per step (DDPM), which inversion refuses. The fine-tuning
    baselines (SFT, LoRA-DAgger) also need :meth:`training_loss`, checked when a
    session is created (:func:`fdtorchrl.algorithms.base.check_base`).
    """

    noise_shape: tuple[int, int]
    num_steps: int
    deterministic: bool = True
    #: the family's name in checkpoints and cache files (``fdtorchrl.policies.FAMILIES``)
    family: str = "custom"
    #: the inverter FlowDAgger should use for this family (see ``fdtorchrl.inversion.solvers``)
    default_inverter: str = "fixed_point"

    @property
    def action_shape(self) -> tuple[int, int]:
        """``(H, A)`` of the action chunk :meth:`sample` returns (the noise shape, for an action head)."""
        return tuple(self.noise_shape)

    def decode(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The action chunk ``[*B, H, A]`` in the sampler's final state ``x_K`` (itself, for an action head)."""
        return x

    def inversion_target(self, cond: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
        """The final state ``x_K`` ``[N, *noise_shape]`` to invert so that the sample decodes to ``chunks``.

        The chunk itself for an action head; a world-action model builds a whole joint latent.
        """
        return chunks

    @abstractmethod
    def encode(self, obs) -> torch.Tensor:
        """Conditioning for ``obs`` (a vector ``[*B, obs_dim]`` or a TensorDict of batch ``[*B]``,
        :mod:`fdtorchrl.observations`), computed once and reused by every velocity call."""

    def features(self, cond) -> torch.Tensor:
        """``[*B, F]`` features of the conditioning :meth:`encode` returned: what the noise policy's default
        encoder for multi-modal observations reads (``"base_features"``), computed once per decision and
        shared with the sampler. The conditioning itself by default; a family whose conditioning is not
        one vector per sample (a VLA's prefix) pools it."""
        if not isinstance(cond, torch.Tensor):
            raise NotImplementedError(f"{type(self).__name__}.encode returns a {type(cond).__name__}; define features(cond) -> [*B, F] to use the base's features")
        return cond

    @property
    def feature_dim(self) -> int:
        """``F`` of :meth:`features`."""
        return int(self.features(self.encode(self.observation_spec.zero((1,)))).shape[-1])

    @property
    def observation_spec(self):
        """The (unbatched) TorchRL spec of the observation the base reads: ``Unbounded((obs_dim,))`` for a
        vector base (from ``config.obs_dim``), a ``Composite`` for a multi-modal one (override)."""
        from torchrl.data import Unbounded

        dim = getattr(getattr(self, "config", None), "obs_dim", None)
        if dim is None:
            raise NotImplementedError(f"{type(self).__name__} declares no observation_spec (and has no config.obs_dim)")
        return Unbounded((int(dim),), dtype=torch.float32)

    @abstractmethod
    def velocity(self, x: torch.Tensor, t: torch.Tensor | float, cond: torch.Tensor) -> torch.Tensor:
        """``dx/dt`` at ``x`` ``[*B, H, A]``, time ``t`` (scalar or ``[*B]``), conditioning ``cond``."""

    def time_grid(self) -> torch.Tensor:
        """``[K + 1]`` increasing times from 0 (noise) to 1 (action); uniform by default."""
        return torch.linspace(0.0, 1.0, self.num_steps + 1, dtype=torch.float64)

    def step_coefficients(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
        """``(scale, gain)``, each ``[K]`` in ``dtype``, of the steps ``x_{k+1} = scale_k x_k + gain_k v(x_k, t_k)``.

        ``(1, t_{k+1} - t_k)`` by default: the Euler sampler of a velocity field.
        """
        grid = self.time_grid().to(dtype)
        return torch.ones(self.num_steps, dtype=dtype), grid.diff()

    def run_steps(self, cond: torch.Tensor, x: torch.Tensor, start: int = 0, stop: int | None = None) -> torch.Tensor:
        """``x_stop`` from ``x = x_start``: the explicit sampler's steps ``start .. stop - 1`` (``stop``: K by default)."""
        grid = self.time_grid().to(x)
        scale, gain = self.step_coefficients(x.dtype)
        for k in range(start, self.num_steps if stop is None else stop):
            x = scale[k] * x + gain[k] * self.velocity(x, grid[k], cond)
        return x

    def sample_from_cond(self, cond: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Integrate from ``x(0) = noise`` to ``x(1)`` with the explicit sampler."""
        return self.run_steps(cond, noise)

    def reference_noise(self, cond: torch.Tensor) -> torch.Tensor:
        """The noise whose sample anchors a joint inversion (:mod:`fdtorchrl.inversion.joint`) and a
        world-action model's target: 0, the mean of N(0, I), one per row of ``cond``."""
        return cond.new_zeros(cond.shape[0], *self.noise_shape)

    def sample(self, obs, noise: torch.Tensor) -> torch.Tensor:
        """The action chunk ``[*B, H, A]`` that ``noise`` produces at ``obs``; deterministic."""
        from fdtorchrl.observations import batch_shape

        self.check_noise(noise, batch_shape(obs))
        cond = self.encode(obs)
        return self.decode(self.sample_from_cond(cond, noise), cond)

    @torch.no_grad()
    def check_deterministic(self, obs_dim: int | None = None, *, batch: int = 4, seed: int = 0) -> None:
        """Sample twice from the same noise and observations; raise if the chunks differ.

        Catches a sampler that draws fresh noise per step even when :attr:`deterministic`
        says otherwise (inversion assumes ``a = sample(s, w)`` is a function of ``w``).
        Observations: ``obs_dim`` Gaussian vectors, or (``None``) random draws of :attr:`observation_spec`.
        """
        gen = torch.Generator().manual_seed(seed)
        if obs_dim is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                obs = self.observation_spec.rand((batch,))
        else:
            obs = torch.randn(batch, obs_dim, generator=gen)
        noise = torch.randn(batch, *self.noise_shape, generator=gen)
        gap = (self.sample(obs, noise) - self.sample(obs, noise)).abs().max().item()
        if not self.deterministic or gap != 0:
            raise NonInvertibleSamplerError(
                f"{type(self).__name__}.sample is not deterministic given its noise (deterministic={self.deterministic}, "
                f"two samples from the same noise differ by up to {gap:.3g}); inversion needs a deterministic sampler (e.g. DDIM, eta=0)"
            )

    @property
    def device(self) -> torch.device:
        """Where the policy's weights are (the CPU for a policy without any)."""
        from fdtorchrl.devices import module_device

        return module_device(self)

    def fingerprint(self) -> str:
        """A hash of the class, noise shape, step count and every weight: which base a checkpoint belongs to."""
        import hashlib

        h = hashlib.sha256(f"{type(self).__qualname__}|{tuple(self.noise_shape)}|{self.num_steps}".encode())
        for name, t in sorted(self.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()[:16]

    def demo_loss(self, batch) -> torch.Tensor:
        """The pretraining loss on a batch of demonstration data (a TensorDict with ``"observation"``,
        ``"expert_chunk"`` and, for families that need them, ``"future_observation"`` and ``"value"``)."""
        from fdtorchrl import keys

        return self.training_loss(batch.get(keys.OBS), batch.get(keys.EXPERT_CHUNK))

    def training_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The family's own training loss on chunks ``actions`` at ``obs`` (fine-tuning baselines use it)."""
        raise NotImplementedError(f"{type(self).__name__} defines no training_loss; SFT and LoRA-DAgger need one")

    def check_noise(self, noise: torch.Tensor, batch_shape: torch.Size) -> None:
        expected = (*batch_shape, *self.noise_shape)
        if tuple(noise.shape) != expected:
            raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {expected} (batch + noise_shape)")

    def freeze(self) -> GenerativePolicy:
        """Set eval mode and ``requires_grad=False`` on every parameter; returns ``self``."""
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        return self
