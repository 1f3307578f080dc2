"""Checks where data enters a session: an operator's chunks and the observations they start from.

Layout errors (wrong shape or dtype) are a bug in the caller and raise before
anything is stored. Bad values in otherwise well-formed rows (NaN or inf from a
device, actions outside the bounds) are dropped row by row and counted, so a
session goes on; nothing already stored changes in either case.
"""
from __future__ import annotations

import logging

import torch
from tensordict import TensorDictBase

from fdtorchrl import keys

log = logging.getLogger(__name__)


def check_chunk_layout(td: TensorDictBase, noise_shape: tuple[int, int], obs_dim: int | None = None) -> None:
    """Raise a ``ValueError`` naming the key, its shape or dtype, and what was expected."""
    n = td.batch_size[0] if td.batch_dims else None
    chunks, obs = td.get(keys.EXPERT_CHUNK, None), td.get(keys.OBS, None)
    if td.batch_dims != 1 or chunks is None or obs is None:
        raise ValueError(f"expected a [N] TensorDict with {keys.OBS!r} and {keys.EXPERT_CHUNK!r}, got batch size {list(td.batch_size)} and keys {sorted(map(str, td.keys()))}")
    if tuple(chunks.shape) != (n, *noise_shape):
        raise ValueError(f"{keys.EXPERT_CHUNK!r} has shape {list(chunks.shape)}, expected [N, H, A] = {[n, *noise_shape]}")
    if obs.ndim != 2 or obs.shape[0] != n or (obs_dim is not None and obs.shape[1] != obs_dim):
        raise ValueError(f"{keys.OBS!r} has shape {list(obs.shape)}, expected [N, obs_dim] = {[n, obs_dim if obs_dim is not None else 'obs_dim']}")
    for name, value in ((keys.EXPERT_CHUNK, chunks), (keys.OBS, obs)):
        if value.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"{name!r} has dtype {value.dtype}, expected torch.float32 or torch.float64")


def valid_rows(td: TensorDictBase, *, action_bound: float | None) -> torch.Tensor:
    """``[N]`` bool: observation and chunk finite, and every action within ``[-action_bound, action_bound]``."""
    chunks, obs = td.get(keys.EXPERT_CHUNK), td.get(keys.OBS)
    ok = torch.isfinite(chunks.flatten(1)).all(1) & torch.isfinite(obs).all(1)
    if action_bound is not None:
        ok &= (chunks.flatten(1).abs() <= action_bound).all(1)
    return ok


def screen_chunks(td: TensorDictBase, noise_shape: tuple[int, int], *, action_bound: float | None, obs_dim: int | None = None) -> tuple[TensorDictBase, int]:
    """``(rows that pass, number dropped)``; a layout error raises (see :func:`check_chunk_layout`)."""
    check_chunk_layout(td, noise_shape, obs_dim)
    ok = valid_rows(td, action_bound=action_bound)
    dropped = int((~ok).sum())
    if dropped:
        rows = (~ok).nonzero().flatten().tolist()
        log.warning("dropped %d of %d correction chunks with NaN/inf values or actions outside +-%s (rows %s)", dropped, ok.numel(), action_bound, rows[:10])
    return td[ok], dropped
