"""Noise sources for the frozen base: the N(0, I) draw and the learned noise policy."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from fdtorchrl import keys
from fdtorchrl.modules.normalizer import Normalizer, mlp
from fdtorchrl.observations import batch_shape


class StandardNormalNoise(TensorDictModuleBase):
    """Writes ``"noise"`` ``~ N(0, I)`` of ``noise_shape`` for every observation in the batch.

    Args:
        noise_shape: ``(H, A)`` of the base policy.

    Keyword Args:
        generator: a :class:`torch.Generator` for reproducible draws (default: global RNG).
    """

    def __init__(self, noise_shape: tuple[int, int], *, generator: torch.Generator | None = None):
        super().__init__()
        self.noise_shape = tuple(noise_shape)
        self.generator = generator
        self.in_keys = [keys.OBS]
        self.out_keys = [keys.NOISE]

    def generators(self) -> list[torch.Generator]:
        return [] if self.generator is None else [self.generator]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(keys.OBS)
        dtype = obs.dtype if isinstance(obs, torch.Tensor) and obs.is_floating_point() else torch.float32
        noise = torch.randn(*batch_shape(obs), *self.noise_shape, generator=self.generator, dtype=dtype)  # a CPU generator:
        noise = noise.to(obs.device if obs.device is not None else td.device or "cpu")  # the same draws on any device
        td.set(keys.NOISE, noise)
        return td


class SwitchedNoise(TensorDictModuleBase):
    """Writes ``"noise"`` from ``fallback`` until :attr:`use_policy` is set, then from ``policy``.

    Deploying a trained noise policy is flipping a buffer, not swapping a module, so it
    travels with the weights: a collector's weight sync (to processes or Ray actors) carries
    both the policy's weights and the switch.

    Args:
        fallback: the noise source before training (e.g. :class:`StandardNormalNoise`).
        policy: the noise policy deployed once trained.
    """

    use_policy: torch.Tensor  # buffers (register_buffer): their types for the type checker

    def __init__(self, fallback: TensorDictModuleBase, policy: TensorDictModuleBase):
        super().__init__()
        self.fallback, self.policy = fallback, policy
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]
        self.register_buffer("use_policy", torch.tensor(False))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return self.policy(td) if bool(self.use_policy) else self.fallback(td)


class NoisePolicyNet(nn.Module):
    """Observation encoder + MLP, ``obs [*B, obs_dim] -> w [*B, H, A]`` (paper §4.3, eq. 4).

    Deterministic. The last layer starts at zero, so an untrained net outputs
    ``w = 0``; deployment uses the N(0, I) draw until the net has been trained.

    Args:
        obs_dim: observation size.
        noise_shape: ``(H, A)`` of the base policy.

    Keyword Args:
        hidden: MLP width.
        depth: hidden layers.
    """

    def __init__(self, obs_dim: int, noise_shape: tuple[int, int], *, hidden: int = 256, depth: int = 2):
        super().__init__()
        self.noise_shape = tuple(noise_shape)
        self.obs_norm = Normalizer(obs_dim)
        self.mlp = mlp(obs_dim, noise_shape[0] * noise_shape[1], hidden, depth, zero_last=True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.obs_norm(obs)).view(*obs.shape[:-1], *self.noise_shape)


class PCANoisePolicyNet(nn.Module):
    """A noise policy that regresses ``k`` coefficients of a PCA basis of the noise (paper appendix A.3).

    ``w = mean + coeffs(s) @ basis``, with ``mean`` and the ``[k, d]`` orthonormal
    ``basis`` fit by :meth:`fit_basis` on inverted targets (a warm-up's), then frozen:
    the output stays on the span of the noises that reproduce corrections, which for a
    world-action model's high-dimensional joint noise is far smaller than ``d``. Until
    the basis is fit the net outputs 0 (and FlowDAgger deploys the N(0, I) draw).

    Args:
        obs_dim: observation size.
        noise_shape: the base's noise shape.

    Keyword Args:
        k: basis size (at most ``d``; fewer targets than ``k`` leave the extra rows 0).
        hidden: MLP width.
        depth: hidden layers.
    """

    mean: torch.Tensor  # buffers (register_buffer): their types for the type checker
    basis: torch.Tensor
    fitted: torch.Tensor

    def __init__(self, obs_dim: int, noise_shape: tuple[int, int], *, k: int = 64, hidden: int = 256, depth: int = 2):
        super().__init__()
        d = noise_shape[0] * noise_shape[1]
        if not 1 <= k <= d:
            raise ValueError(f"k must be in 1..{d} (the noise's dimension), got {k}")
        self.noise_shape, self.k = tuple(noise_shape), k
        self.obs_norm = Normalizer(obs_dim)
        self.mlp = mlp(obs_dim, k, hidden, depth, zero_last=True)
        self.register_buffer("mean", torch.zeros(d))
        self.register_buffer("basis", torch.zeros(k, d))
        self.register_buffer("fitted", torch.tensor(False))

    @torch.no_grad()
    def fit_basis(self, targets: torch.Tensor) -> torch.Tensor:
        """Fit ``mean`` and ``basis`` to noise targets ``[N, *noise_shape]``; returns the explained variance ratio of each row."""
        flat = targets.reshape(targets.shape[0], -1).float()
        if flat.shape[0] < 2 or not torch.isfinite(flat).all():
            raise ValueError(f"fit_basis needs at least 2 finite targets, got {flat.shape[0]} (finite: {bool(torch.isfinite(flat).all())})")
        self.mean.copy_(flat.mean(0))
        _, s, vh = torch.linalg.svd(flat - self.mean, full_matrices=False)
        rows = min(self.k, vh.shape[0])
        self.basis.zero_()
        self.basis[:rows] = vh[:rows]
        self.fitted.fill_(True)
        var = s.pow(2)
        ratio = torch.zeros(self.k)
        ratio[:rows] = var[:rows] / var.sum().clamp_min(1e-30)
        return ratio

    def coefficients(self, noise: torch.Tensor) -> torch.Tensor:
        """``[*B, k]`` coefficients of ``noise`` ``[*B, *noise_shape]`` in the basis."""
        return (noise.flatten(-2) - self.mean) @ self.basis.T

    def reconstruct(self, coeffs: torch.Tensor) -> torch.Tensor:
        """The noise ``[*B, *noise_shape]`` of coefficients ``[*B, k]``."""
        return (self.mean + coeffs @ self.basis).view(*coeffs.shape[:-1], *self.noise_shape)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.reconstruct(self.mlp(self.obs_norm(obs)))


class ConvNoisePolicyNet(nn.Module):
    """The noise policy's own vision: a small conv per camera plus the normalised state, then an MLP (encoder ``"own_conv"``).

    Reads a multi-modal observation (:mod:`fdtorchrl.observations`): every ``("images", camera)``
    of ``obs_spec`` (uint8 ``[3, H, W]``, scaled to [0, 1]) through its own TorchRL ``ConvNet``
    (``channels``, 3x3, stride 2) and a linear layer to ``image_features``, beside ``"state"``
    when the spec has one; trained with the noise regression, unlike ``"base_features"``, which reuses
    the base's encoder. The last layer starts at zero, as :class:`NoisePolicyNet`'s.

    Args:
        obs_spec: the observation's ``Composite`` spec (unbatched).
        noise_shape: ``(H, A)`` of the base policy.

    Keyword Args:
        hidden: MLP width.
        depth: hidden layers.
        channels: conv channels per layer.
        image_features: features per camera.
    """

    def __init__(self, obs_spec, noise_shape: tuple[int, int], *, hidden: int = 256, depth: int = 2, channels: tuple[int, ...] = (16, 32, 32), image_features: int = 64):
        super().__init__()
        from torchrl.modules import ConvNet

        from fdtorchrl.observations import is_image_key

        self.noise_shape = tuple(noise_shape)
        self.cameras = [key for key in obs_spec.keys(True, True) if is_image_key(key)]
        if not self.cameras:
            raise ValueError(f"the 'own_conv' noise-policy encoder needs camera images in the observation, got {sorted(map(str, obs_spec.keys(True, True)))}")
        self.has_state = keys.STATE in obs_spec.keys()
        state_dim = int(obs_spec[keys.STATE].shape[-1]) if self.has_state else 0
        self.obs_norm = Normalizer(max(state_dim, 1))
        self.convs = nn.ModuleList()
        for key in self.cameras:
            c, h, w = obs_spec[key].shape[-3:]
            conv = ConvNet(in_features=c, num_cells=list(channels), kernel_sizes=3, strides=2, paddings=1, activation_class=nn.SiLU)
            with torch.no_grad():
                flat = conv(torch.zeros(1, c, h, w)).shape[-1]
            self.convs.append(nn.Sequential(conv, nn.Linear(flat, image_features), nn.SiLU()))
        self.mlp = mlp(image_features * len(self.cameras) + state_dim, noise_shape[0] * noise_shape[1], hidden, depth, zero_last=True)

    def forward(self, obs) -> torch.Tensor:
        parts = []
        for key, conv in zip(self.cameras, self.convs):
            img = obs.get(key)
            batch = img.shape[:-3]
            parts.append(conv(img.reshape(-1, *img.shape[-3:]).float() / 255.0).reshape(*batch, -1))
        if self.has_state:
            parts.append(self.obs_norm(obs.get(keys.STATE)))
        return self.mlp(torch.cat(parts, dim=-1)).view(*obs.batch_size, *self.noise_shape)


NOISE_HEADS = {"full": NoisePolicyNet, "pca": PCANoisePolicyNet}
#: what the noise policy reads (:func:`make_noise_policy`): the base's features, its own conv on the cameras, an MLP on a vector
ENCODERS = ("base_features", "own_conv", "state_mlp")


def make_noise_policy(obs_dim: int | None, noise_shape: tuple[int, int], *, head: str = "full", encoder: str = "state_mlp", obs_spec=None, **kwargs) -> TensorDictModule:
    """A noise-policy net as a ``TensorDictModule`` writing ``"noise"``.

    ``encoder`` picks what it reads (one of three observation encoders):

    * ``"state_mlp"``: ``head`` (``"full"`` :class:`NoisePolicyNet`, ``"pca"`` :class:`PCANoisePolicyNet`)
      on the vector ``"observation"`` of size ``obs_dim``;
    * ``"base_features"``: the same head on ``"base_features"``, the base's own features of the
      observation (``obs_dim``: their size, ``base.feature_dim``), computed once per decision by the
      :class:`~fdtorchrl.policies.steered.SteeredPolicy` that also samples from them: no second vision network;
    * ``"own_conv"``: :class:`ConvNoisePolicyNet` on the multi-modal ``"observation"`` (``obs_spec``).
    """
    if encoder not in ENCODERS:
        raise ValueError(f"noise-policy encoder must be one of {list(ENCODERS)}, got {encoder!r}")
    if head not in NOISE_HEADS:
        raise ValueError(f"noise-policy head must be one of {sorted(NOISE_HEADS)}, got {head!r}")
    if encoder == "own_conv":
        if head != "full":
            raise ValueError(f"the 'own_conv' encoder has the 'full' head only, got head={head!r}")
        if obs_spec is None:
            raise ValueError("the 'own_conv' encoder needs obs_spec, the observation's Composite spec")
        return TensorDictModule(ConvNoisePolicyNet(obs_spec, noise_shape, **kwargs), in_keys=[keys.OBS], out_keys=[keys.NOISE])
    if obs_dim is None:
        raise ValueError(f"the {encoder!r} encoder needs the size of the vector it reads (obs_dim)")
    in_key = keys.BASE_FEATURES if encoder == "base_features" else keys.OBS
    return TensorDictModule(NOISE_HEADS[head](obs_dim, noise_shape, **kwargs), in_keys=[in_key], out_keys=[keys.NOISE])


def noise_policy_shell(ckpt: dict) -> TensorDictModule:
    """The noise policy a ``noise_policy.pt`` describes, before its weights are loaded (its encoder, head and sizes)."""
    from fdtorchrl.observations import spec_from_plain

    head = {"head": "pca", "k": ckpt["k"]} if ckpt.get("head") == "pca" else {}
    encoder = ckpt.get("encoder", "state_mlp")  # files from before encoders existed read the observation vector
    spec = spec_from_plain(ckpt["obs_spec"]) if encoder == "own_conv" else None
    return make_noise_policy(ckpt["obs_dim"], tuple(ckpt["noise_shape"]), hidden=ckpt["hidden"], depth=ckpt["depth"], encoder=encoder, obs_spec=spec, **head)


# --- prior-preserving steering: where the noise policy has no business, the base's own N(0, I) -------
class ConditioningGate(nn.Module):
    """Open (1) where an observation's conditioning equals one seen in the corrections, closed (0) elsewhere.

    The conditioning is the last ``cond_dim`` entries of ``"observation"`` (what
    :class:`~fdtorchrl.envs.conditioning.AppendConditioning` appends: a task one-hot or a
    user's vector). :meth:`fit` takes the observations of the stored corrections: a noise
    policy trained on one task's corrections steers on that task alone.

    Args:
        cond_dim: size of the conditioning at the end of the observation.

    Keyword Args:
        atol: largest entry-wise gap at which two conditionings are equal.
    """

    def __init__(self, cond_dim: int, *, atol: float = 1e-6):
        super().__init__()
        if cond_dim < 1:
            raise ValueError(f"cond_dim must be >= 1 (the conditioning's size at the end of the observation), got {cond_dim}")
        self.cond_dim, self.atol = cond_dim, atol
        self.known = torch.zeros(0, cond_dim)  # refit from the corrections, not part of the weights

    @torch.no_grad()
    def fit(self, obs: torch.Tensor) -> ConditioningGate:
        self.known = torch.unique(obs.reshape(-1, obs.shape[-1])[:, -self.cond_dim :].float(), dim=0)
        return self

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.known.shape[0] == 0:
            return torch.zeros(obs.shape[:-1], dtype=obs.dtype)
        gap = (obs[..., None, -self.cond_dim :] - self.known.to(obs)).abs().amax(-1)  # [*B, known]
        return (gap <= self.atol).any(-1).to(obs.dtype)


class DensityGate(nn.Module):
    """``1`` within ``radius`` of a correction's state, ``0`` beyond ``2 * radius``, linear between.

    Distance: to the nearest stored correction observation, after the normaliser
    ``obs_norm`` (the base's statistics), as an RMS over the observation's entries
    (``||a - b|| / sqrt(D)``, in standard deviations). "Is this state like my corrections?":
    far from every correction, the base keeps its own N(0, I) behaviour.

    Args:
        obs_norm: the normaliser the distance is measured after (shared, not trained).

    Keyword Args:
        radius: the fully-open radius (RMS standard deviations).
    """

    def __init__(self, obs_norm: nn.Module, *, radius: float = 0.5):
        super().__init__()
        if not radius > 0:
            raise ValueError(f"the density gate's radius must be > 0, got {radius}")
        self.obs_norm, self.radius = obs_norm, radius
        self.states = torch.zeros(0, 0)  # refit from the corrections, not part of the weights

    @torch.no_grad()
    def fit(self, obs: torch.Tensor) -> DensityGate:
        self.states = self.obs_norm(obs.reshape(-1, obs.shape[-1]).float())
        return self

    def distance(self, obs: torch.Tensor) -> torch.Tensor:
        """RMS normalised distance ``[*B]`` of each observation to its nearest correction state (inf with none)."""
        if self.states.shape[0] == 0:
            return torch.full(obs.shape[:-1], float("inf"), dtype=obs.dtype)
        flat = self.obs_norm(obs.reshape(-1, obs.shape[-1]).float())
        d = torch.cdist(flat, self.states).amin(-1) / flat.shape[-1] ** 0.5
        return d.reshape(obs.shape[:-1]).to(obs.dtype)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return ((2 * self.radius - self.distance(obs)) / self.radius).clamp(0.0, 1.0)


def gate_state(gate: nn.Module) -> dict:
    """A fitted gate as plain numbers and tensors, saved beside the noise policy (:func:`gate_from_state` rebuilds it)."""
    if isinstance(gate, ConditioningGate):
        return {"kind": "task", "cond_dim": gate.cond_dim, "atol": gate.atol, "known": gate.known.clone()}
    if isinstance(gate, DensityGate):
        return {"kind": "density", "radius": gate.radius, "states": gate.states.clone()}
    raise TypeError(f"no saved form for a steering gate of type {type(gate).__name__}; expected ConditioningGate or DensityGate")


def gate_from_state(state: dict, obs_norm: nn.Module, obs_dim: int) -> nn.Module:
    """The gate :func:`gate_state` saved; the density gate measures after ``obs_norm`` (the noise policy's)."""
    kind = state.get("kind") if isinstance(state, dict) else None
    if kind not in ("task", "density"):
        raise ValueError(f"unknown steering gate {kind!r} in the checkpoint; expected 'task' or 'density'")
    try:
        if kind == "task":
            gate = ConditioningGate(int(state["cond_dim"]), atol=float(state["atol"]))
            gate.known = _fitted(state["known"], gate.cond_dim, kind)
        else:
            gate = DensityGate(obs_norm, radius=float(state["radius"]))
            gate.states = _fitted(state["states"], obs_dim, kind)
    except KeyError as err:
        raise ValueError(f"the saved {kind} gate lacks {err.args[0]!r}") from None
    return gate


def _fitted(t, width: int, kind: str) -> torch.Tensor:
    """A saved gate's fitted states, checked to be ``[n, width]`` (``n`` may be 0)."""
    if not isinstance(t, torch.Tensor) or t.dim() != 2 or (t.shape[0] and t.shape[1] != width):
        raise ValueError(f"the saved {kind} gate's fitted states should be a [n, {width}] tensor, got {getattr(t, 'shape', type(t).__name__)}")
    return t.float()


class GatedNoise(TensorDictModuleBase):
    """``w = g * policy(s) + (1 - g) * w0`` with ``w0`` the fallback's N(0, I) draw and ``g = gate(s)`` in [0, 1].

    The fallback draws for the whole batch on every call, as it would deploying the
    frozen base alone, so where the gate is closed (``g == 0``) the noise is exactly that
    draw: with the frozen base's generator, bit for bit the base's own behaviour.

    Args:
        fallback: the N(0, I) source (:class:`StandardNormalNoise`).
        policy: the trained noise policy.
        gate: ``obs [*B, D] -> [*B]`` in [0, 1] (:class:`ConditioningGate`, :class:`DensityGate`).
    """

    def __init__(self, fallback: TensorDictModuleBase, policy: TensorDictModuleBase, gate: nn.Module):
        super().__init__()
        self.fallback, self.policy, self.gate = fallback, policy, gate
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        draw = self.fallback(td.select(keys.OBS)).get(keys.NOISE)
        g = self.gate(td.get(keys.OBS))
        if not bool((g > 0).any()):
            td.set(keys.NOISE, draw)
            return td
        steered = self.policy(td.select(keys.OBS)).get(keys.NOISE)
        g = g[..., None, None].to(draw)
        td.set(keys.NOISE, torch.where(g > 0, g * steered + (1 - g) * draw, draw))
        return td
