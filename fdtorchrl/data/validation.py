"""Checks where data enters a session: an operator's chunks and the observations they start from.

A batch of correction chunks is checked whole before anything is stored:

- **layout** (a bug in the caller; raises a ``ValueError`` naming the field): a ``[N]``
  TensorDict, ``"observation"`` ``[N, obs_dim]`` and ``"expert_chunk"`` ``[N, H, A]`` of
  float32 or float64, and, when present, ``"proposed_action"`` ``[N, H, A]`` (float),
  ``"episode"`` and ``"step"`` ``[N]`` (integer) and ``"timestamp"`` ``[N]`` (float);
- **conversion**: every field is detached and cast to what is stored (float32 chunks and
  observations, int64 counters, float64 timestamps), so a float64 batch is stored, not refused;
- **values** (a glitch in the data; dropped row by row and counted, so a session goes on):
  a NaN or inf in the observation or the expert chunk after conversion (a float64 ``1e300``
  becomes inf in float32), an action outside the env's action bounds (:class:`~fdtorchrl.bounds.ActionBounds`);
  the warning names the field;
- **program-written values** (a bug in the caller; raises a ``ValueError`` naming the field and
  the row): a NaN or inf ``"proposed_action"`` or ``"timestamp"``, before anything is stored (a
  stored NaN proposed chunk means only "not given", see ``raw_record``).

Nothing already stored changes in either case.
"""

from __future__ import annotations

import logging

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.observations import check_observation, finite_rows, is_dict, stored

log = logging.getLogger(__name__)

_FLOATS = (torch.float32, torch.float64)
_INTS = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)
#: optional fields of a correction batch: (per-row shape given H, A; accepted dtypes; stored dtype)
_OPTIONAL = {
    keys.PROPOSED_ACTION: (lambda h, a: (h, a), _FLOATS, torch.float32),
    keys.EPISODE: (lambda h, a: (), _INTS, torch.int64),
    keys.STEP: (lambda h, a: (), _INTS, torch.int64),
    keys.TIMESTAMP: (lambda h, a: (), _FLOATS, torch.float64),
}


def check_chunk_layout(td: TensorDictBase, noise_shape: tuple[int, int], obs_dim: int | None = None, obs_spec=None) -> None:
    """Raise a ``ValueError`` naming the key, its shape or dtype, and what was expected.

    A multi-modal ``"observation"`` (a TensorDict) is checked against ``obs_spec`` when given
    (:func:`~fdtorchrl.observations.check_observation`, values left to :func:`valid_rows`)."""
    n = td.batch_size[0] if td.batch_dims else None
    chunks, obs = td.get(keys.EXPERT_CHUNK, None), td.get(keys.OBS, None)
    if td.batch_dims != 1 or chunks is None or obs is None:
        raise ValueError(f"expected a [N] TensorDict with {keys.OBS!r} and {keys.EXPERT_CHUNK!r}, got batch size {list(td.batch_size)} and keys {sorted(map(str, td.keys()))}")
    if not isinstance(chunks, torch.Tensor) or tuple(chunks.shape) != (n, *noise_shape):
        raise ValueError(f"{keys.EXPERT_CHUNK!r} has shape {_shape(chunks)}, expected [N, H, A] = {[n, *noise_shape]}")
    if is_dict(obs):
        if obs_spec is not None:
            check_observation(obs, obs_spec, name=repr(keys.OBS), batch_dims=1, values=False)
        if tuple(obs.batch_size) != (n,):
            raise ValueError(f"{keys.OBS!r} has batch size {list(obs.batch_size)}, expected [N] = {[n]}")
    elif not isinstance(obs, torch.Tensor) or obs.ndim != 2 or obs.shape[0] != n or (obs_dim is not None and obs.shape[1] != obs_dim):
        raise ValueError(f"{keys.OBS!r} has shape {_shape(obs)}, expected [N, obs_dim] = {[n, obs_dim if obs_dim is not None else 'obs_dim']}")
    elif obs.dtype not in _FLOATS:
        raise ValueError(f"{keys.OBS!r} has dtype {obs.dtype}, expected torch.float32 or torch.float64")
    if chunks.dtype not in _FLOATS:
        raise ValueError(f"{keys.EXPERT_CHUNK!r} has dtype {chunks.dtype}, expected torch.float32 or torch.float64")
    for name, (row_shape, dtypes, _) in _OPTIONAL.items():
        value = td.get(name, None)
        if value is None:
            continue
        expected = [n, *row_shape(*noise_shape)]
        if not isinstance(value, torch.Tensor) or list(value.shape) != expected:
            raise ValueError(f"{name!r} has shape {_shape(value)}, expected {expected}")
        if value.dtype not in dtypes:
            raise ValueError(f"{name!r} has dtype {value.dtype}, expected one of {[str(d) for d in dtypes]}")


def _shape(value) -> list[int] | str:
    return list(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__


def stored_fields(td: TensorDictBase) -> TensorDict:
    """The checked fields of ``td``, detached and cast to the dtypes a buffer stores (other keys are left out)."""
    out = {keys.OBS: stored(td.get(keys.OBS)), keys.EXPERT_CHUNK: td.get(keys.EXPERT_CHUNK).detach().to(torch.float32)}
    for name, (_, _, dtype) in _OPTIONAL.items():
        if name in td.keys():
            out[name] = td.get(name).detach().to(dtype)
    return TensorDict(out, batch_size=td.batch_size[:1])


def check_finite_metadata(td: TensorDictBase) -> None:
    """Raise a ``ValueError`` naming the field and its first row when ``"proposed_action"`` or ``"timestamp"`` holds a NaN or inf."""
    for name in (keys.PROPOSED_ACTION, keys.TIMESTAMP):
        value = td.get(name, None)
        if value is None or not value.numel():
            continue
        finite = torch.isfinite(value.reshape(value.shape[0], -1)).all(1)
        if not bool(finite.all()):
            row = int((~finite).nonzero()[0])
            raise ValueError(f"{name!r} holds a NaN or inf at row {row} ({str(value[row].flatten()[:4].tolist())[:80]}); expected finite values: nothing was stored")


def valid_rows(td: TensorDictBase, *, bounds: ActionBounds | None) -> torch.Tensor:
    """``[N]`` bool: observation and chunk finite, and every action of the chunk within ``bounds`` (``None``: any finite one)."""
    chunks, obs = td.get(keys.EXPERT_CHUNK), td.get(keys.OBS)
    ok = torch.isfinite(chunks.flatten(1)).all(1) & finite_rows(obs)
    if bounds is not None:
        ok &= bounds.contains(chunks).all(1)
    return ok


def screen_chunks(td: TensorDictBase, noise_shape: tuple[int, int], *, bounds: ActionBounds | None, obs_dim: int | None = None, obs_spec=None) -> tuple[TensorDictBase, int]:
    """``(rows that pass, number dropped)``; a layout error raises (see :func:`check_chunk_layout`).

    ``bounds``: the env's action bounds, of the chunks' action size (``None``: only NaN / inf is screened).

    The rows come back as :func:`stored_fields` makes them: detached, float32 (float64 is
    converted first, and a value float32 cannot hold is dropped as inf).
    """
    check_chunk_layout(td, noise_shape, obs_dim, obs_spec)
    if bounds is not None and bounds.dim != noise_shape[1]:
        raise ValueError(f"the action bounds have {bounds.dim} dims ({bounds}), but the chunks' actions have {noise_shape[1]}")
    td = stored_fields(td)
    check_finite_metadata(td)
    ok = valid_rows(td, bounds=bounds)
    dropped = int((~ok).sum())
    if dropped:
        rows = (~ok).nonzero().flatten().tolist()
        bad = [name for name, fine in ((keys.OBS, finite_rows(td.get(keys.OBS))), (keys.EXPERT_CHUNK, torch.isfinite(td.get(keys.EXPERT_CHUNK).flatten(1)).all(1))) if not bool(fine[~ok].all())]
        log.warning(
            "dropped %d of %d correction chunks with NaN/inf values in %s (after conversion to float32) or actions outside %s (rows %s)",
            dropped,
            ok.numel(),
            bad or "no field",
            "no bounds" if bounds is None else bounds,
            rows[:10],
        )
    return td[ok], dropped
