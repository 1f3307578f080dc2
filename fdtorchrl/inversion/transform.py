"""``ActionInversion``: the TorchRL transform that turns expert chunks into noise targets."""
from __future__ import annotations

import inspect
import logging

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from fdtorchrl import keys
from fdtorchrl.inversion.solvers import get_inverter
from fdtorchrl.policies.base import GenerativePolicy

log = logging.getLogger(__name__)


def validate_chunks(obs: torch.Tensor, chunks: torch.Tensor, noise_shape: tuple[int, int]) -> None:
    """Raise a ``ValueError`` naming what is wrong with a batch of (observation, expert chunk) pairs."""
    expected = (chunks.shape[0], *noise_shape) if chunks.ndim else noise_shape
    if chunks.ndim != 3 or tuple(chunks.shape[1:]) != tuple(noise_shape):
        raise ValueError(f"expert chunks have shape {tuple(chunks.shape)}, expected [N, H, A] = {list(expected)}")
    if not chunks.is_floating_point():
        raise ValueError(f"expert chunks have dtype {chunks.dtype}, expected a floating dtype")
    for name, value in (("expert chunk", chunks), ("observation", obs)):
        bad = ~torch.isfinite(value.flatten(1)).all(1)
        if bad.any():
            rows = bad.nonzero().flatten().tolist()
            raise ValueError(f"{name}s contain NaN or inf at rows {rows[:10]} (of {bad.numel()}); expected finite values")


class ActionInversion(Transform):
    """Invert expert chunks ``a*`` at observations ``s`` into noise targets ``w*``.

    Reads ``"observation"`` and ``"expert_chunk"``; writes ``"noise_target"``,
    ``"recon_error"`` (action MSE of ``sample(s, w*)`` vs ``a*``) and the
    diagnostics ``"inv_residual"``, ``"inv_contraction"``, ``"inv_converged"``,
    ``"inv_nfe"`` and ``"noise_sq_norm"`` (see :class:`~fdtorchrl.inversion.common.InversionResult`).
    Chunks whose reconstruction error exceeds ``max_recon_error``, or whose
    target is atypical under N(0, I) (``||w*||^2 / d > max_noise_sq_norm``: the
    base only reaches that chunk from noise it never saw in training), are
    dropped and counted in :attr:`num_dropped`; chunks whose solver missed its
    tolerance are counted in :attr:`num_unconverged` (and dropped only if their
    reconstruction is too poor). ``encode(obs)`` runs once per chunk.

    Put it on a replay buffer's write path so every correction is inverted once::

        rb.append_transform(ActionInversion(base), invert=True)

    (A batch it drops whole leaves nothing to write; a lazy storage cannot be initialised
    from it, which is why :class:`~fdtorchrl.data.buffers.DualReplayBuffer` calls it itself.)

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
    """

    def __init__(
        self,
        policy: GenerativePolicy,
        *,
        inverter: str = "fixed_point",
        max_recon_error: float | None = 1e-2,
        max_noise_sq_norm: float | None = None,
        project_noise_sq_norm: float | None = None,
        **inverter_kwargs,
    ):
        super().__init__(in_keys=[keys.OBS, keys.EXPERT_CHUNK], out_keys=[keys.NOISE_TARGET, keys.RECON_ERROR])
        self.policy = policy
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

    @torch.no_grad()
    def invert(self, td: TensorDictBase) -> TensorDictBase:
        """Write targets and diagnostics into ``td`` (batch ``[N]``) and return it, nothing dropped."""
        obs, chunks = td.get(keys.OBS), td.get(keys.EXPERT_CHUNK)
        validate_chunks(obs, chunks, self.policy.action_shape)
        chunks = chunks.float()
        cond = self.policy.encode(obs)
        target = self.policy.inversion_target(cond, chunks)  # the chunk itself, for an action head
        result = self.inverter(self.policy, cond, target, **self.inverter_kwargs)
        noise = result.noise
        d = noise[0].numel()
        if self.project_noise_sq_norm is not None:
            sq = noise.flatten(1).pow(2).sum(1) / d
            noise = noise * (self.project_noise_sq_norm / sq.clamp_min(1e-30)).clamp(max=1.0).sqrt()[:, None, None]
        recon = self.policy.decode(self.policy.sample_from_cond(cond, noise), cond)
        td.set(keys.NOISE_TARGET, noise)
        td.set(keys.RECON_ERROR, (recon - chunks).pow(2).flatten(1).mean(1))
        td.set(keys.INV_RESIDUAL, result.step_residual.amax(1))
        td.set(keys.INV_CONTRACTION, result.contraction.nan_to_num(0.0).amax(1))
        td.set(keys.INV_CONVERGED, result.converged)
        td.set(keys.INV_NFE, result.nfe)
        td.set(keys.NOISE_SQ_NORM, noise.flatten(1).pow(2).sum(1) / d)
        return td

    def _call(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_size[0] == 0:
            return td
        td = self.invert(td)
        keep = torch.ones(td.shape, dtype=torch.bool)
        if self.max_recon_error is not None:
            keep &= td.get(keys.RECON_ERROR) <= self.max_recon_error
        if self.max_noise_sq_norm is not None:
            keep &= td.get(keys.NOISE_SQ_NORM) <= self.max_noise_sq_norm
        self.num_unconverged += int((~td.get(keys.INV_CONVERGED)).sum())
        self.num_kept += int(keep.sum())
        self.num_dropped += int((~keep).sum())
        if not keep.all():
            noncontracting = int(((td.get(keys.INV_CONTRACTION) >= 1) & ~keep).sum())
            log.info("inversion dropped %d of %d chunks (%d with a non-contracting step, dt*L >= 1)", int((~keep).sum()), keep.numel(), noncontracting)
        return td[keep]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        return self._call(td)

    def _inv_call(self, td: TensorDictBase) -> TensorDictBase:
        return td
