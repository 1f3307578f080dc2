"""``ActionInversion``: the TorchRL transform that turns expert chunks into noise targets."""

from __future__ import annotations

import inspect
import logging

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform

from fdtorchrl import keys
from fdtorchrl.inversion.common import TYPICAL_SQ_NORM
from fdtorchrl.inversion.solvers import get_inverter
from fdtorchrl.observations import finite_rows, flatten_batch, is_dict
from fdtorchrl.policies.base import GenerativePolicy

log = logging.getLogger(__name__)


def validate_chunks(obs: torch.Tensor, chunks: torch.Tensor, noise_shape: tuple[int, int], batch_dims: int = 1) -> None:
    """Raise a ``ValueError`` naming what is wrong with a batch of (observation, expert chunk) pairs.

    ``chunks`` is ``[*B, H, A]`` with ``batch_dims`` leading dimensions ``B``.
    """
    batch = tuple(chunks.shape[:batch_dims])
    if chunks.ndim != batch_dims + 2 or tuple(chunks.shape[batch_dims:]) != tuple(noise_shape):
        layout = "[N, H, A]" if batch_dims == 1 else f"[*B, H, A] with B = {list(batch)}"
        raise ValueError(f"expert chunks have shape {tuple(chunks.shape)}, expected {layout} = {[*batch, *noise_shape]}")
    if not chunks.is_floating_point():
        raise ValueError(f"expert chunks have dtype {chunks.dtype}, expected a floating dtype")
    for name, value in (("expert chunk", chunks), ("observation", obs)):
        if is_dict(value):
            bad = ~finite_rows(flatten_batch(value, batch_dims))
        else:
            bad = ~torch.isfinite(value.reshape(*value.shape[:batch_dims], -1)).all(-1).reshape(-1)
        if bad.any():
            rows = bad.nonzero().flatten().tolist()
            raise ValueError(f"{name}s contain NaN or inf at rows {rows[:10]} (of {bad.numel()}); expected finite values")


class ActionInversion(Transform):
    """Invert expert chunks ``a*`` at observations ``s`` into noise targets ``w*``.

    Reads ``"observation"`` and ``"expert_chunk"``; writes ``"noise_target"``,
    ``"recon_error"`` (action MSE of ``sample(s, w*)`` vs ``a*``) and the
    diagnostics ``"inv_residual"``, ``"inv_contraction"``, ``"inv_converged"``,
    ``"inv_nfe"`` and ``"noise_sq_norm"`` (see :class:`~fdtorchrl.inversion.common.InversionResult`).
    A chunk passes the filter unless its reconstruction error exceeds ``max_recon_error``
    or its target is atypical under N(0, I) (``||w*||^2 / d > max_noise_sq_norm``: the
    base only reaches that chunk from noise it never saw in training). A chunk whose
    target the inverter replaced by the best typical one (its ``atypical`` flag, e.g.
    ``newton_typical``; written as ``"inv_atypical"``) is not judged by its reconstruction
    error: that error is the base's distance from the chunk under the typicality bound,
    not a failed solve. Chunks the
    filter refuses are counted in :attr:`num_dropped`, the others in :attr:`num_kept`, and the kept ones
    whose target lies outside N(0, I)'s typical set (``||w*||^2 / d >`` :data:`TYPICAL_SQ_NORM`) in
    :attr:`num_off_support`: the base makes those chunks only from noise it never saw in training, and
    steering toward them leaves its support;
    chunks whose solver missed its tolerance are counted in :attr:`num_unconverged`
    (and refused only if their reconstruction is too poor). ``encode(obs)`` runs once per chunk;
    with ``features=True`` the base's features of it are written too (``"base_features"``, what the
    noise policy's ``"base_features"`` encoder trains on, so no training batch runs the base's encoder).
    The observation may be a vector or a TensorDict (:mod:`fdtorchrl.observations`).

    Where rows can be dropped, they are:

    * **on a replay buffer's write path** (``rb.append_transform(inversion, invert=True)``),
      every correction is inverted once, when it is stored; refused chunks are not
      stored, and a batch refused whole stores nothing (the write is a no-op, also on a
      lazy storage not yet initialised). Sampling reads the stored targets back
      unchanged (the read path is the identity).
    * **called directly** (``inversion(td)``), it returns the kept rows of ``td``.

    **On an env** (appended to a :class:`~torchrl.envs.TransformedEnv` whose observation
    spec carries ``"expert_chunk"`` beside ``"observation"``, e.g. a teleoperation env),
    rows cannot be dropped: every reset and step output gets its targets and a
    ``"keep"`` flag (the filter's verdict) instead, and the observation spec declares
    them all. Any batch shape works (``[]``, ``[N]``, a batched env's ``[N, ...]``); the
    env must carry a finite chunk at every step (a NaN raises, naming the rows), and the
    counters of a transform inside a :class:`~torchrl.envs.ParallelEnv` worker
    live in that worker.

    Args:
        policy: the frozen base policy.

    Keyword Args:
        inverter: name in :data:`~fdtorchrl.inversion.solvers.INVERTERS` (default ``"fixed_point"``).
        max_recon_error: drop threshold on the action MSE (``None``: no threshold).
        max_noise_sq_norm: drop threshold on ``||w*||^2 / d`` (``None``: no threshold).
        project_noise_sq_norm: instead of (or before) dropping, scale every target with
            ``||w*||^2 / d`` above this value back onto that sphere (a projection toward the
            Gaussian typical set); the reconstruction error is then that of the projected target.
        **inverter_kwargs: passed to the inverter (e.g. ``num_iters=5``); checked against its signature here.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
        >>> base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, cond_dim=8, hidden=16, depth=1))
        >>> obs = torch.randn(5, 3)
        >>> chunks = base.sample(obs, torch.randn(5, 4, 2))
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        >>> inversion = ActionInversion(base, num_iters=10, max_recon_error=1e-4, max_noise_sq_norm=10.0)
        >>> rb.append_transform(inversion, invert=True)  # doctest: +ELLIPSIS
        TensorDictReplayBuffer(...)
        >>> rb.extend(TensorDict({"observation": obs, "expert_chunk": chunks}, [5])).shape
        torch.Size([5])
        >>> rb.extend(TensorDict({"observation": obs, "expert_chunk": chunks + 10.0}, [5])).shape  # atypical noise: refused whole
        torch.Size([0, 1])
        >>> len(rb), inversion.num_kept, inversion.num_dropped
        (5, 5, 5)
        >>> rb.sample(2)["noise_target"].shape
        torch.Size([2, 4, 2])
    """

    #: every key written beside the inputs; ``"keep"`` only on an env (elsewhere refused rows are dropped)
    written_keys = (keys.NOISE_TARGET, keys.RECON_ERROR, keys.INV_RESIDUAL, keys.INV_CONTRACTION, keys.INV_CONVERGED, keys.INV_NFE, keys.NOISE_SQ_NORM, keys.INV_ATYPICAL, keys.KEEP)

    def __init__(
        self,
        policy: GenerativePolicy,
        *,
        inverter: str = "fixed_point",
        max_recon_error: float | None = 1e-2,
        max_noise_sq_norm: float | None = None,
        project_noise_sq_norm: float | None = None,
        features: bool = False,
        **inverter_kwargs,
    ):
        super().__init__(in_keys=[keys.OBS, keys.EXPERT_CHUNK], out_keys=list(self.written_keys) + ([keys.BASE_FEATURES] if features else []))
        self.policy = policy
        self.features = features
        self.inverter_name = inverter
        self.inverter = get_inverter(inverter)
        try:
            inspect.signature(self.inverter).bind(policy, None, None, **inverter_kwargs)
        except TypeError as err:
            raise TypeError(f"inverter {inverter!r} does not take {sorted(inverter_kwargs)}: {err}") from None
        self.inverter_kwargs = inverter_kwargs
        self.max_recon_error = max_recon_error
        self.max_noise_sq_norm = max_noise_sq_norm
        if project_noise_sq_norm is not None and not project_noise_sq_norm > 0:
            raise ValueError(f"project_noise_sq_norm must be > 0 or None, got {project_noise_sq_norm}")
        self.project_noise_sq_norm = project_noise_sq_norm
        self.num_kept = 0
        self.num_dropped = 0
        self.num_unconverged = 0
        self.num_off_support = 0

    @torch.no_grad()
    def invert(self, td: TensorDictBase) -> TensorDictBase:
        """Write targets and diagnostics into ``td`` (any batch shape) and return it, nothing dropped."""
        obs, chunks = td.get(keys.OBS), td.get(keys.EXPERT_CHUNK)
        batch, nb = td.batch_size, td.batch_dims
        validate_chunks(obs, chunks, self.policy.action_shape, batch_dims=nb)
        home, device = chunks.device, self.policy.device  # invert where the base runs, store where td lives
        obs = flatten_batch(obs, nb).to(device)
        chunks = chunks.reshape(-1, *chunks.shape[nb:]).float().to(device)
        cond = self.policy.encode(obs)
        target = self.policy.inversion_target(cond, chunks)  # the chunk itself, for an action head
        result = self.inverter(self.policy, cond, target, **self.inverter_kwargs)
        noise = result.noise
        d = noise[0].numel()
        if self.project_noise_sq_norm is not None:
            sq = noise.flatten(1).pow(2).sum(1) / d
            noise = noise * (self.project_noise_sq_norm / sq.clamp_min(1e-30)).clamp(max=1.0).sqrt()[:, None, None]
        recon = self.policy.decode(self.policy.sample_from_cond(cond, noise), cond)
        out = {
            keys.NOISE_TARGET: noise,
            keys.RECON_ERROR: (recon - chunks).pow(2).flatten(1).mean(1),
            keys.INV_RESIDUAL: result.step_residual.amax(1),
            keys.INV_CONTRACTION: result.contraction.nan_to_num(0.0).amax(1),
            keys.INV_CONVERGED: result.converged,
            keys.INV_NFE: result.nfe,
            keys.NOISE_SQ_NORM: noise.flatten(1).pow(2).sum(1) / d,
            keys.INV_ATYPICAL: torch.zeros(noise.shape[0], dtype=torch.bool) if result.atypical is None else result.atypical,
            **({keys.BASE_FEATURES: self.policy.features(cond).detach().float()} if self.features else {}),
        }
        for key, value in out.items():
            td.set(key, value.reshape((*batch, *value.shape[1:])).to(home))
        return td

    def _judge(self, td: TensorDictBase) -> torch.Tensor:
        """Invert ``td`` in place, count, and return the filter's verdict (``td.batch_size`` bools)."""
        td = self.invert(td)
        keep = torch.ones(td.shape, dtype=torch.bool, device=td.device)
        if self.max_recon_error is not None:
            keep &= (td.get(keys.RECON_ERROR) <= self.max_recon_error) | td.get(keys.INV_ATYPICAL)
        if self.max_noise_sq_norm is not None:
            keep &= td.get(keys.NOISE_SQ_NORM) <= self.max_noise_sq_norm
        self.num_unconverged += int((~td.get(keys.INV_CONVERGED)).sum())
        self.num_kept += int(keep.sum())
        self.num_dropped += int((~keep).sum())
        self.num_off_support += int((keep & (td.get(keys.NOISE_SQ_NORM) > TYPICAL_SQ_NORM * (1 + 1e-5))).sum())  # a target projected onto the bound is on it
        if not keep.all():
            noncontracting = int(((td.get(keys.INV_CONTRACTION) >= 1) & ~keep).sum())
            log.info("inversion refused %d of %d chunks (%d with a non-contracting step, dt*L >= 1)", int((~keep).sum()), keep.numel(), noncontracting)
        return keep

    def _drop(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims != 1:
            raise ValueError(f"dropping refused chunks needs a batch [N], got batch size {list(td.batch_size)}; on an env the transform writes {keys.KEEP!r} instead")
        if td.batch_size[0] == 0:
            return td
        return td[self._judge(td)]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Invert a batch ``[N]`` of corrections and return the kept rows (possibly none)."""
        return self._drop(td)

    def _call(self, td: TensorDictBase) -> TensorDictBase | None:
        """Replay-buffer write path (``append_transform(..., invert=True)``): the kept rows, ``None`` if there are none.

        ``None`` is what TorchRL's ``extend`` takes for "nothing to write".
        """
        kept = self._drop(td)
        return kept if kept.batch_size[0] else None

    def _inv_call(self, td: TensorDictBase) -> TensorDictBase:
        return td  # the read path of a replay buffer: stored targets come back as they are

    def _label(self, td: TensorDictBase) -> TensorDictBase:
        td.set(keys.KEEP, self._judge(td))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._label(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._label(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Declare every key the env path writes, shaped like the env's batch."""
        for key in self.in_keys:
            if key not in observation_spec.keys(True):
                raise KeyError(f"ActionInversion reads {key!r}, but the observation spec holds only {sorted(map(str, observation_spec.keys(True, True)))}")
        batch, device = observation_spec.shape, observation_spec.device
        chunk = observation_spec[keys.EXPERT_CHUNK]
        if tuple(chunk.shape) != (*batch, *self.policy.action_shape):
            raise ValueError(f"the observation spec's {keys.EXPERT_CHUNK!r} has shape {tuple(chunk.shape)}, expected {(*batch, *self.policy.action_shape)}")
        scalar = lambda dtype=torch.float32: Unbounded(shape=batch, dtype=dtype, device=device)  # noqa: E731
        specs = {
            keys.NOISE_TARGET: Unbounded(shape=(*batch, *self.policy.noise_shape), dtype=torch.float32, device=device),
            keys.RECON_ERROR: scalar(),
            keys.INV_RESIDUAL: scalar(),
            keys.INV_CONTRACTION: scalar(),
            keys.INV_CONVERGED: Binary(shape=batch, dtype=torch.bool, device=device),
            keys.INV_NFE: scalar(torch.long),
            keys.NOISE_SQ_NORM: scalar(),
            keys.INV_ATYPICAL: Binary(shape=batch, dtype=torch.bool, device=device),
            keys.KEEP: Binary(shape=batch, dtype=torch.bool, device=device),
        }
        observation_spec = observation_spec.clone()
        for key, spec in specs.items():
            observation_spec[key] = spec
        return observation_spec
