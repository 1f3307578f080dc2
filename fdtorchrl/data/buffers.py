"""The two replay buffers of FlowDAgger, sampled 50/50."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torchrl.data import ReplayBufferEnsemble, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from fdtorchrl.data.storage import buffer_state, load_buffer_state, make_storage
from fdtorchrl.inversion.transform import ActionInversion


class DualReplayBuffer:
    """Inverted interventions and successful autonomous noise, every batch half from each.

    :meth:`extend_interventions` runs :class:`ActionInversion` on the way in, so an
    expert chunk is inverted once, when it is stored; chunks it drops are
    counted there, and a batch it drops whole stores nothing (TorchRL's lazy
    storages cannot be initialised from an empty batch, so the transform is called
    here rather than registered with ``append_transform``). Batches come from TorchRL's :class:`ReplayBufferEnsemble`
    with ``sample_from_all=True`` (exactly ``batch_size // 2`` from each). While
    one buffer is empty, the batch comes from the other alone.

    Args:
        inversion: the write-path transform of the intervention buffer (``None``: targets are given).

    Keyword Args:
        batch_size: samples per batch (even).
        capacity: items per buffer.
        directory: keep both buffers on disk, memory-mapped under ``directory/interventions``
            and ``directory/autonomous`` (``None``: in memory). See :mod:`fdtorchrl.data.storage`.
    """

    def __init__(
        self,
        inversion: ActionInversion | None,
        *,
        batch_size: int = 256,
        capacity: int = 20_000,
        directory: str | Path | None = None,
    ):
        if batch_size < 2 or batch_size % 2:
            raise ValueError(f"batch_size must be even and >= 2 for a 50/50 split, got {batch_size}")
        self.batch_size = batch_size
        self.inversion = inversion
        sub = (lambda name: None) if directory is None else (lambda name: Path(directory) / name)
        self.interventions = TensorDictReplayBuffer(storage=make_storage(capacity, sub("interventions")), sampler=RandomSampler(), batch_size=batch_size // 2)
        self.autonomous = TensorDictReplayBuffer(storage=make_storage(capacity, sub("autonomous")), sampler=RandomSampler(), batch_size=batch_size // 2)
        self._both = ReplayBufferEnsemble(self.interventions, self.autonomous, sample_from_all=True, batch_size=batch_size)

    def extend_interventions(self, chunks: TensorDictBase) -> int:
        """Invert and store correction chunks; returns how many were stored (the rest were dropped)."""
        if chunks.batch_size[0] == 0:
            return 0
        if self.inversion is not None:
            chunks = self.inversion(chunks)
            if chunks.batch_size[0] == 0:
                return 0
        return len(self.interventions.extend(chunks))

    def extend_autonomous(self, chunks: TensorDictBase) -> int:
        if chunks.batch_size[0] == 0:
            return 0
        return len(self.autonomous.extend(chunks))

    def __len__(self) -> int:
        return len(self.interventions) + len(self.autonomous)

    def sample(self) -> TensorDictBase:
        """A ``[batch_size]`` batch: 50/50 when both buffers hold data, else from the non-empty one."""
        n_int, n_auto = len(self.interventions), len(self.autonomous)
        if n_int and n_auto:
            return self._both.sample().reshape(-1)
        if n_int or n_auto:
            return (self.interventions if n_int else self.autonomous).sample(self.batch_size)
        raise RuntimeError("both replay buffers are empty: nothing to sample")

    def state_dict(self) -> dict[str, Any]:
        return {"interventions": buffer_state(self.interventions), "autonomous": buffer_state(self.autonomous)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_buffer_state(self.interventions, state["interventions"])
        load_buffer_state(self.autonomous, state["autonomous"])
