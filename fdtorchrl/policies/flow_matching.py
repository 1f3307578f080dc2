"""A flow-matching action head: an observation-conditioned velocity field over action chunks."""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from fdtorchrl.modules.normalizer import Normalizer, mlp
from fdtorchrl.policies.base import GenerativePolicy


@dataclass
class FlowMatchingConfig:
    """Shape and size of a :class:`FlowMatchingPolicy`.

    Attributes:
        obs_dim: observation size.
        action_dim: action size A.
        horizon: chunk length H.
        num_steps: Euler steps K of the sampler.
        cond_dim: size of the observation conditioning ``encode(obs)``.
        hidden: width of the encoder and velocity MLPs.
        depth: hidden layers of the velocity MLP.
        time_features: sinusoidal features of ``t``.
    """

    obs_dim: int
    action_dim: int
    horizon: int = 8
    num_steps: int = 10
    cond_dim: int = 128
    hidden: int = 256
    depth: int = 3
    time_features: int = 16

    def __post_init__(self):
        for name in ("obs_dim", "action_dim", "horizon", "num_steps", "cond_dim", "hidden", "depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"FlowMatchingConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.time_features < 2 or self.time_features % 2:
            raise ValueError(f"FlowMatchingConfig.time_features must be even and >= 2, got {self.time_features}")


def time_frequencies(dim: int, *, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """The ``dim // 2`` frequencies of :func:`time_embedding`, log-spaced from 1 to 100."""
    return torch.exp(torch.linspace(0.0, math.log(100.0), dim // 2, device=device, dtype=dtype))


def time_embedding(t: torch.Tensor, dim: int, freqs: torch.Tensor | None = None) -> torch.Tensor:
    """Sinusoidal features of ``t`` in [0, 1], ``[*B] -> [*B, dim]`` (``freqs``: precomputed :func:`time_frequencies`)."""
    if freqs is None or freqs.dtype != t.dtype:
        freqs = time_frequencies(dim, dtype=t.dtype, device=t.device)
    angles = t[..., None] * freqs * math.pi
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class FlowMatchingPolicy(GenerativePolicy):
    """Velocity network ``v(x, t, cond)`` over an ``(H, A)`` chunk, sampled with K Euler steps.

    Observations are normalised inside the module (:attr:`obs_norm`), so the
    saved policy acts on raw env observations.

    Args:
        config: sizes, see :class:`FlowMatchingConfig`.

    Examples:
        >>> policy = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=39, action_dim=4))
        >>> obs = torch.zeros(2, 39)
        >>> policy.sample(obs, torch.randn(2, *policy.noise_shape)).shape
        torch.Size([2, 8, 4])
    """

    family = "flow_matching"
    config_class: type = FlowMatchingConfig

    _freqs: torch.Tensor  # buffers (register_buffer): their types for the type checker

    def __init__(self, config: FlowMatchingConfig):
        super().__init__()
        self.config = config
        self.noise_shape = (config.horizon, config.action_dim)
        self.num_steps = config.num_steps
        self.obs_norm = Normalizer(config.obs_dim)
        self.encoder = mlp(config.obs_dim, config.cond_dim, config.hidden, 2)
        flat = config.horizon * config.action_dim
        self.net = mlp(flat + config.time_features + config.cond_dim, flat, config.hidden, config.depth)
        self.register_buffer("_freqs", time_frequencies(config.time_features), persistent=False)  # once, not per call

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.encoder(self.obs_norm(obs))

    def velocity(self, x: torch.Tensor, t: torch.Tensor | float, cond: torch.Tensor) -> torch.Tensor:
        batch = x.shape[:-2]
        h = torch.cat([x.flatten(-2), self._time_features(t, x).expand(*batch, -1), cond], dim=-1)
        return self.net(h).view(*batch, *self.noise_shape)

    def _time_features(self, t: torch.Tensor | float, x: torch.Tensor) -> torch.Tensor:
        """:func:`time_embedding` of ``t``: ``[*B, F]`` for per-row times, ``[F]`` for one time, kept per value (the
        sampler's grid: its ten values are asked for at every step of every decision; the same numbers, bit for bit)."""
        value = None
        # a time per row, a time to differentiate through, or one on an accelerator (reading its value would wait for
        # the device) is computed as asked, as is one that torch.func.vmap maps over (it has no single value)
        if not (isinstance(t, torch.Tensor) and (t.ndim > 0 or t.requires_grad or t.device.type != "cpu")):
            with contextlib.suppress(RuntimeError):
                value = float(t)
        if value is None:
            return time_embedding(torch.as_tensor(t, dtype=x.dtype, device=x.device), self.config.time_features, self._freqs)
        cache: dict | None = getattr(self, "_time_cache", None)  # made here, not in __init__: a subclass may build its own networks
        if cache is None:
            cache = self._time_cache = {}
        key = (value, x.dtype, x.device)
        features = cache.get(key)
        if features is None:
            if len(cache) >= 1024:  # times drawn at random (a user's own sampler) do not pile up
                cache.clear()
            features = time_embedding(torch.tensor([key[0]], dtype=x.dtype, device=x.device), self.config.time_features, self._freqs)[0]
            cache[key] = features
        return features

    def flow_matching_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Conditional flow-matching loss on chunks ``actions`` ``[N, H, A]`` at ``obs`` ``[N, obs_dim]``.

        ``x_t = (1 - t) w + t a`` with ``w ~ N(0, I)``, regressed onto ``a - w``.
        """
        noise = torch.randn_like(actions)
        t = torch.rand(actions.shape[0], device=actions.device)
        x_t = (1 - t)[:, None, None] * noise + t[:, None, None] * actions
        pred = self.velocity(x_t, t, self.encode(obs))
        return (pred - (actions - noise)).pow(2).mean()

    def training_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.flow_matching_loss(obs, actions)

    @classmethod
    def build(cls, **sizes) -> FlowMatchingPolicy:
        """A fresh policy of these sizes (``obs_dim``, ``action_dim``, ``horizon``, ``num_steps``, ``hidden``, ``depth``)."""
        return cls(cls.config_class(**sizes))

    # --- persistence --------------------------------------------------------
    def checkpoint(self) -> dict:
        """A dict of plain types and tensors, loadable with ``torch.load(weights_only=True)``."""
        return {"family": self.family, "config": asdict(self.config), "state_dict": self.state_dict()}

    @classmethod
    def shell(cls, ckpt: dict) -> FlowMatchingPolicy:
        """The policy ``ckpt`` describes, before its weights are loaded (built on the meta device, it checks a file's sizes)."""
        return cls(cls.config_class(**ckpt["config"]))

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> FlowMatchingPolicy:
        """The policy :meth:`checkpoint` saved (:func:`fdtorchrl.policies.load_policy` checks a file first)."""
        if ckpt.get("family") != cls.family:
            raise ValueError(f"checkpoint holds a {ckpt.get('family')!r} policy, expected {cls.family!r}")
        policy = cls.shell(ckpt)
        policy.load_state_dict(ckpt["state_dict"])
        return policy

    def save(self, path: str | Path) -> None:
        from fdtorchrl.io import atomic_torch_save

        atomic_torch_save(self.checkpoint(), path)

    @classmethod
    def load(cls, path: str | Path) -> FlowMatchingPolicy:
        from fdtorchrl.checkpoints import load_policy_file

        return load_policy_file(path, cls)
