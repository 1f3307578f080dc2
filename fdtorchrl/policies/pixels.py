"""An image-conditioned flow-matching head: a small conv encoder per camera plus proprioception.

The observation is a TensorDict (``fdtorchrl.keys``): ``"state"`` float32 ``[*B, S]`` and
``("images", camera)`` uint8 ``[*B, 3, H, W]`` for each camera of the config. Each camera's
image, scaled to [0, 1], goes through its own 4-layer stride-2 conv (TorchRL's ``ConvNet``,
32-64-64-64 channels) and a linear layer to ``image_features``; the normalised state joins
them and a one-layer MLP gives the conditioning ``cond`` ``[*B, cond_dim]``. The velocity
network and the sampler are :class:`~fdtorchrl.policies.flow_matching.FlowMatchingPolicy`'s.
Training shifts each image by up to ``shift`` pixels (DrQ's pad-and-crop, edges replicated).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.modules import ConvNet

from fdtorchrl import keys
from fdtorchrl.modules.normalizer import Normalizer, mlp
from fdtorchrl.policies.base import GenerativePolicy, NonInvertibleSamplerError
from fdtorchrl.policies.flow_matching import FlowMatchingPolicy, time_frequencies

#: channels of the conv layers (kernel 3, stride 2, padding 1): a 64x64 image ends as 64 x 4 x 4
CHANNELS = (32, 64, 64, 64)


@dataclass
class PixelFlowMatchingConfig:
    """Shape and size of a :class:`PixelFlowMatchingPolicy`.

    Attributes:
        state_dim: proprioception size S of ``("observation", "state")``.
        action_dim: action size A.
        cameras: the cameras read, comma-separated (``"corner"``, ``"corner,gripperPOV"``).
        image_size: the images' height and width.
        horizon: chunk length H.
        num_steps: Euler steps K of the sampler.
        cond_dim: size of the conditioning ``encode(obs)`` (and of :meth:`~PixelFlowMatchingPolicy.features`).
        hidden: width of the fusion and velocity MLPs.
        depth: hidden layers of the velocity MLP.
        time_features: sinusoidal features of ``t``.
        image_features: features per camera after its conv.
        shift: the training augmentation's largest shift, in pixels (0: none).
    """

    state_dim: int
    action_dim: int
    cameras: str = "corner"
    image_size: int = 64
    horizon: int = 8
    num_steps: int = 10
    cond_dim: int = 128
    hidden: int = 256
    depth: int = 3
    time_features: int = 16
    image_features: int = 128
    shift: int = 4

    def __post_init__(self):
        for name in ("state_dim", "action_dim", "horizon", "num_steps", "cond_dim", "hidden", "depth", "image_features"):
            if getattr(self, name) < 1:
                raise ValueError(f"PixelFlowMatchingConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 8 <= self.image_size <= 1024:
            raise ValueError(f"PixelFlowMatchingConfig.image_size must be in [8, 1024], got {self.image_size}")
        if not 0 <= self.shift < self.image_size // 2:
            raise ValueError(f"PixelFlowMatchingConfig.shift must be in [0, image_size // 2), got {self.shift}")
        if self.time_features < 2 or self.time_features % 2:
            raise ValueError(f"PixelFlowMatchingConfig.time_features must be even and >= 2, got {self.time_features}")
        names = self.camera_names
        if not names or any(not n for n in names) or len(set(names)) != len(names):
            raise ValueError(f"PixelFlowMatchingConfig.cameras must be distinct comma-separated camera names, got {self.cameras!r}")

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(n.strip() for n in self.cameras.split(","))


def conv_output(size: int) -> int:
    """Height (= width) of a ``size`` image after the :data:`CHANNELS` convs."""
    for _ in CHANNELS:
        size = (size - 1) // 2 + 1
    return size


def shift_images(images: torch.Tensor, shift: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Each image of ``images`` ``[N, C, H, W]`` translated by its own random ``(dy, dx)`` in ``[-shift, shift]``.

    DrQ's augmentation (pad by ``shift`` replicating the edges, then a random crop of the original
    size) in one gather: the crop's rows and columns are clamped indices into the image. Any dtype.
    """
    if shift == 0:
        return images
    n, _, h, w = images.shape
    dy = torch.randint(-shift, shift + 1, (n, 1), generator=generator).to(images.device)
    dx = torch.randint(-shift, shift + 1, (n, 1), generator=generator).to(images.device)
    rows = (torch.arange(h, device=images.device) + dy).clamp(0, h - 1)
    cols = (torch.arange(w, device=images.device) + dx).clamp(0, w - 1)
    out = images[torch.arange(n, device=images.device)[:, None, None], :, rows[:, :, None], cols[:, None, :]]  # [N, H, W, C]
    return out.permute(0, 3, 1, 2).contiguous()


class PixelFlowMatchingPolicy(FlowMatchingPolicy):
    """Flow matching on camera images plus proprioception (see the module's docstring).

    Args:
        config: sizes, see :class:`PixelFlowMatchingConfig`.

    Examples:
        >>> policy = PixelFlowMatchingPolicy(PixelFlowMatchingConfig(state_dim=4, action_dim=4, image_size=32, horizon=4))
        >>> obs = policy.random_observation(2)
        >>> policy.sample(obs, torch.randn(2, *policy.noise_shape)).shape
        torch.Size([2, 4, 4])
    """

    family = "pixel_flow_matching"
    config_class: type = PixelFlowMatchingConfig

    _freqs: torch.Tensor  # buffers (register_buffer): their types for the type checker

    def __init__(self, config: PixelFlowMatchingConfig):
        GenerativePolicy.__init__(self)  # FlowMatchingPolicy's own networks read a vector; these read the dict
        self.config = config
        self.cameras = config.camera_names
        self.noise_shape = (config.horizon, config.action_dim)
        self.num_steps = config.num_steps
        self.state_norm = Normalizer(config.state_dim)
        flat_conv = CHANNELS[-1] * conv_output(config.image_size) ** 2
        self.convs = nn.ModuleList(
            nn.Sequential(
                ConvNet(in_features=3, num_cells=list(CHANNELS), kernel_sizes=3, strides=2, paddings=1, activation_class=nn.ReLU),
                nn.Linear(flat_conv, config.image_features),
                nn.LayerNorm(config.image_features),
            )
            for _ in self.cameras
        )
        self.fuse = mlp(len(self.cameras) * config.image_features + config.state_dim, config.cond_dim, config.hidden, 1)
        flat = config.horizon * config.action_dim
        self.net = mlp(flat + config.time_features + config.cond_dim, flat, config.hidden, config.depth)
        self.register_buffer("_freqs", time_frequencies(config.time_features), persistent=False)

    # --- the observation ----------------------------------------------------
    @property
    def observation_spec(self) -> Composite:
        """The (unbatched) observation read: ``"state"`` float32 ``[S]``, ``("images", cam)`` uint8 ``[3, H, W]``."""
        size = self.config.image_size
        images = Composite({cam: Bounded(0, 255, (3, size, size), dtype=torch.uint8) for cam in self.cameras})
        return Composite({keys.STATE: Unbounded((self.config.state_dim,), dtype=torch.float32), keys.IMAGES: images})

    @property
    def feature_dim(self) -> int:
        """Size of :meth:`features`: the conditioning's."""
        return self.config.cond_dim

    def features(self, cond: torch.Tensor) -> torch.Tensor:
        """The noise policy's default input: the conditioning itself, ``[*B, cond_dim]`` (the caller detaches it)."""
        return cond

    def check_observation(self, obs) -> None:
        """Raise a one-line ``ValueError`` naming the entry when ``obs`` is not what :attr:`observation_spec` says."""
        if not isinstance(obs, TensorDictBase):
            raise ValueError(f"observation is a {type(obs).__name__}; {self.family} reads a TensorDict with {keys.STATE!r} and ({keys.IMAGES!r}, camera) for cameras {list(self.cameras)}")
        size, where = self.config.image_size, keys.OBS
        state = obs.get(keys.STATE, None)
        if not isinstance(state, torch.Tensor):
            raise ValueError(f"({where!r}, {keys.STATE!r}) is missing; expected float32 [*B, {self.config.state_dim}]")
        if state.dtype != torch.float32 or state.shape[-1:] != (self.config.state_dim,):
            raise ValueError(f"({where!r}, {keys.STATE!r}) is {state.dtype} {list(state.shape)}; expected float32 [*B, {self.config.state_dim}]")
        if not bool(torch.isfinite(state).all()):
            raise ValueError(f"({where!r}, {keys.STATE!r}) holds NaN or infinite values; expected finite float32")
        for cam in self.cameras:
            name = f"({where!r}, {keys.IMAGES!r}, {cam!r})"
            img = obs.get((keys.IMAGES, cam), None)
            if not isinstance(img, torch.Tensor):
                have = list(obs.get(keys.IMAGES).keys()) if isinstance(obs.get(keys.IMAGES, None), TensorDictBase) else []
                raise ValueError(f"{name} is missing (cameras given: {have}); expected uint8 [*B, 3, {size}, {size}]")
            if img.dtype != torch.uint8:
                raise ValueError(f"{name} is {img.dtype}; expected uint8 in 0..255 [*B, 3, {size}, {size}] (not a float image)")
            if img.dim() >= 3 and img.shape[-1] == 3 and img.shape[-3] != 3:
                raise ValueError(f"{name} has shape {list(img.shape)}, which is HWC; expected CHW [*B, 3, {size}, {size}]")
            if img.shape[-3:] != (3, size, size) or img.shape[:-3] != state.shape[:-1]:
                raise ValueError(f"{name} has shape {list(img.shape)}; expected uint8 [{', '.join(map(str, [*state.shape[:-1], 3, size, size]))}]")

    def encode(self, obs: TensorDictBase) -> torch.Tensor:
        """The conditioning ``[*B, cond_dim]`` of the observation TensorDict ``obs`` (checked first)."""
        self.check_observation(obs)
        return self._encode(obs.get(keys.STATE), [obs.get((keys.IMAGES, cam)) for cam in self.cameras])

    def _encode(self, state: torch.Tensor, images: list[torch.Tensor]) -> torch.Tensor:
        parts = [conv(img.to(state.dtype) / 255.0) for conv, img in zip(self.convs, images)]
        return self.fuse(torch.cat([*parts, self.state_norm(state)], dim=-1))

    # --- sampling and training ------------------------------------------------
    def sample(self, obs: TensorDictBase, noise: torch.Tensor) -> torch.Tensor:
        self.check_observation(obs)  # before the noise: a wrong observation is named first
        self.check_noise(noise, obs.batch_size)
        cond = self.encode(obs)
        return self.decode(self.sample_from_cond(cond, noise), cond)

    def random_observation(self, batch: int, generator: torch.Generator | None = None) -> TensorDict:
        """``batch`` observations of :attr:`observation_spec`: uniform uint8 images, N(0, 1) state."""
        size = self.config.image_size
        images = {cam: torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8, generator=generator) for cam in self.cameras}
        state = torch.randn(batch, self.config.state_dim, generator=generator)
        return TensorDict({keys.STATE: state, keys.IMAGES: TensorDict(images, batch_size=[batch])}, batch_size=[batch])

    @torch.no_grad()
    def check_deterministic(self, obs_dim=None, *, batch: int = 4, seed: int = 0) -> None:
        """As the base class's, on :meth:`random_observation` (``obs_dim`` is unused: the spec says what is read)."""
        gen = torch.Generator().manual_seed(seed)
        obs = self.random_observation(batch, gen)
        noise = torch.randn(batch, *self.noise_shape, generator=gen)
        gap = (self.sample(obs, noise) - self.sample(obs, noise)).abs().max().item()
        if gap != 0:
            raise NonInvertibleSamplerError(f"{type(self).__name__}.sample is not deterministic given its noise (two samples differ by up to {gap:.3g})")

    def flow_matching_loss(self, obs: TensorDictBase, actions: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Conditional flow-matching loss on chunks ``actions`` ``[N, H, A]`` at ``obs`` (batch ``[N]``), every image
        shifted by :func:`shift_images` first (in training mode)."""
        self.check_observation(obs)
        images = [obs.get((keys.IMAGES, cam)) for cam in self.cameras]
        if self.training and self.config.shift:
            images = [shift_images(img, self.config.shift, generator) for img in images]
        cond = self._encode(obs.get(keys.STATE), images)
        noise = torch.randn_like(actions)
        t = torch.rand(actions.shape[0], device=actions.device)
        x_t = (1 - t)[:, None, None] * noise + t[:, None, None] * actions
        pred = self.velocity(x_t, t, cond)
        return (pred - (actions - noise)).pow(2).mean()

    @classmethod
    def build(cls, **sizes) -> PixelFlowMatchingPolicy:
        """A fresh policy of these sizes (:class:`PixelFlowMatchingConfig`'s fields)."""
        return cls(cls.config_class(**sizes))
