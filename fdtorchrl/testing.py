"""Fuzz the path corrections take into a session: malformed chunks and observations (needs ``hypothesis``).

``malformed_corrections(obs_dim, noise_shape, bounds=...)`` is a hypothesis strategy of
``(kind, TensorDict)`` pairs: a well-formed batch of correction chunks within the env's action
bounds (:class:`~fdtorchrl.bounds.ActionBounds`) with one defect applied to every row. :func:`check_rejected` feeds one into an adapter's
``observe_corrections`` and checks the contract of :mod:`fdtorchrl.data.validation`:
a layout defect raises a ``ValueError``, a value defect is dropped and counted,
and in both cases the bytes of every stored buffer are unchanged. Use them to
test your own operator or adapter::

    from hypothesis import given
    @given(malformed_corrections(39, (4, 4), bounds=my_adapter.bounds))
    def test_my_adapter(case):
        check_rejected(my_adapter, *case)
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds

LAYOUT_DEFECTS = ("chunk_horizon", "chunk_action_dim", "obs_dim", "int_dtype", "half_dtype", "unbatched", "missing_obs")
VALUE_DEFECTS = ("nan_chunk", "inf_chunk", "nan_obs", "out_of_bounds")


def wait_until(predicate, timeout: float = 10.0, poll_s: float = 0.02) -> bool:
    """Poll ``predicate()`` until it is true (``True``) or ``timeout`` seconds have passed (``False``): a bounded wait."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return False


def malformed_corrections(obs_dim: int, noise_shape: tuple[int, int], *, bounds: ActionBounds):
    """A strategy of ``(defect, corrections)`` with every row of ``corrections`` defective.

    The good values are drawn within ``bounds`` (within 1 of rest on an unbounded side); an
    ``"out_of_bounds"`` action lies past a finite side by up to 10**6 half-ranges (an env without
    bounds gets none).
    """
    from hypothesis import strategies as st

    h, a = noise_shape
    if bounds.dim != a:
        raise ValueError(f"bounds of {bounds.dim} dims ({bounds}) for chunks of {a}-dim actions")
    rest = bounds.rest
    low = torch.where(torch.isfinite(bounds.low), bounds.low, rest - 1).float()
    high = torch.where(torch.isfinite(bounds.high), bounds.high, rest + 1).float()
    half = torch.where(high > low, (high - low) / 2, torch.ones_like(low))
    sides = [(d, 1.0) for d in range(a) if torch.isfinite(bounds.high[d])] + [(d, -1.0) for d in range(a) if torch.isfinite(bounds.low[d])]
    kinds = LAYOUT_DEFECTS + tuple(k for k in VALUE_DEFECTS if sides or k != "out_of_bounds")

    @st.composite
    def build(draw):
        n = draw(st.integers(1, 6))
        seed = draw(st.integers(0, 2**31 - 1))
        gen = torch.Generator().manual_seed(seed)
        chunks = low + torch.rand(n, h, a, generator=gen) * (high - low)
        obs = torch.randn(n, obs_dim, generator=gen)
        kind = draw(st.sampled_from(kinds))
        rows = torch.arange(n)
        where = (rows, torch.randint(h, (n,), generator=gen), torch.randint(a, (n,), generator=gen))
        if kind == "nan_chunk":
            chunks[where] = float("nan")
        elif kind == "inf_chunk":
            chunks[where] = draw(st.sampled_from([float("inf"), float("-inf")]))
        elif kind == "nan_obs":
            obs[rows, torch.randint(obs_dim, (n,), generator=gen)] = float("nan")
        elif kind == "out_of_bounds":
            d, sign = draw(st.sampled_from(sides))
            side = high[d] if sign > 0 else low[d]
            chunks[rows, where[1], d] = side + sign * (draw(st.floats(1.0001, 1e6)) - 1) * half[d]
        elif kind == "chunk_horizon":
            chunks = torch.zeros(n, h + draw(st.sampled_from([-1, 1])), a)
        elif kind == "chunk_action_dim":
            chunks = torch.zeros(n, h, a + 1)
        elif kind == "obs_dim":
            obs = torch.zeros(n, obs_dim - 1)
        elif kind == "int_dtype":
            chunks = chunks.round().long()
        elif kind == "half_dtype":
            chunks = chunks.half()
        td = TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: chunks}, [n])
        if kind == "unbatched":
            td = TensorDict({keys.OBS: obs[0], keys.EXPERT_CHUNK: chunks[0]}, [])
        elif kind == "missing_obs":
            td = td.exclude(keys.OBS)
        return kind, td

    return build()


def stored_bytes(adapter) -> str:
    """A digest of every item every replay buffer of ``adapter`` holds (and of their lengths)."""
    from torchrl.data import ReplayBuffer

    h = hashlib.sha256()
    buffers = []
    for obj in adapter.stateful().values():
        if isinstance(obj, ReplayBuffer):
            buffers.append(obj)
        elif hasattr(obj, "interventions") and hasattr(obj, "autonomous"):
            buffers += [obj.interventions, obj.autonomous]
    for rb in buffers:
        h.update(str(len(rb)).encode())
        if len(rb):
            for key, value in sorted(rb[:].items(include_nested=True, leaves_only=True), key=lambda kv: str(kv[0])):
                h.update(str(key).encode())
                h.update(value.contiguous().numpy().tobytes())
    return h.hexdigest()


def check_rejected(adapter, kind: str, corrections: TensorDictBase) -> str:
    """Feed defective ``corrections``; assert they raised or were dropped and nothing stored changed.

    Returns ``"raised"`` or ``"dropped"``.
    """
    before = stored_bytes(adapter)
    if kind in LAYOUT_DEFECTS:
        try:
            adapter.observe_corrections(corrections)
        except ValueError:
            outcome = "raised"
        else:
            raise AssertionError(f"a {kind!r} batch was accepted: {corrections}")
    else:
        out = adapter.observe_corrections(corrections)
        assert out["rejected"] == corrections.batch_size[0] and out["kept"] == 0, (kind, out)
        outcome = "dropped"
    assert stored_bytes(adapter) == before, f"a rejected {kind!r} batch changed the stored buffers"
    return outcome


class PayloadMarker:
    """A pickled payload: unpickling it creates ``marker``, proof that a load ran code (for attack tests)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def plant_pickle(memmap_dir: Path, marker: Path, *, listed: bool) -> None:
    """Plant a pickle the way tensordict stores a non-tensor entry (``listed``), or as a stray file."""
    payload = pickle.dumps(PayloadMarker(marker))
    if not listed:
        (memmap_dir / "other.pickle").write_bytes(payload)
        return
    meta = json.loads((memmap_dir / "meta.json").read_text())
    (memmap_dir / "meta.json").write_text(json.dumps({**meta, "evil": {"type": "NonTensorData"}}))
    (memmap_dir / "evil").mkdir()
    (memmap_dir / "evil" / "meta.json").write_text(json.dumps({"_type": "<class 'tensordict.tensorclass.NonTensorData'>", "_metadata": None, "_is_non_tensor": True}))
    (memmap_dir / "evil" / "other.pickle").write_bytes(payload)
