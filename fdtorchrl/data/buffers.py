"""The two replay buffers of FlowDAgger, sampled 50/50."""
from __future__ import annotations

from typing import Callable

from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBufferEnsemble, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.data.replay_buffers.storages import Storage

from fdtorchrl.inversion.transform import ActionInversion


class DualReplayBuffer:
    """Inverted interventions and successful autonomous noise, every batch half from each.

    ``interventions`` carries :class:`ActionInversion` on its write path, so an
    expert chunk is inverted once, when it is stored; chunks it drops are
    counted there. Batches come from TorchRL's :class:`ReplayBufferEnsemble`
    with ``sample_from_all=True`` (exactly ``batch_size // 2`` from each). While
    one buffer is empty, the batch comes from the other alone.

    Args:
        inversion: the write-path transform of the intervention buffer (``None``: targets are given).

    Keyword Args:
        batch_size: samples per batch (even).
        capacity: items per buffer.
        storage: factory ``capacity -> Storage`` (default :class:`LazyTensorStorage`; pass a
            ``LazyMemmapStorage`` factory for buffers on disk).
    """

    def __init__(
        self,
        inversion: ActionInversion | None,
        *,
        batch_size: int = 256,
        capacity: int = 20_000,
        storage: Callable[[int], Storage] = LazyTensorStorage,
    ):
        if batch_size < 2 or batch_size % 2:
            raise ValueError(f"batch_size must be even and >= 2 for a 50/50 split, got {batch_size}")
        self.batch_size = batch_size
        self.inversion = inversion
        self.interventions = TensorDictReplayBuffer(storage=storage(capacity), sampler=RandomSampler(), batch_size=batch_size // 2)
        if inversion is not None:
            self.interventions.append_transform(inversion, invert=True)
        self.autonomous = TensorDictReplayBuffer(storage=storage(capacity), sampler=RandomSampler(), batch_size=batch_size // 2)
        self._both = ReplayBufferEnsemble(self.interventions, self.autonomous, sample_from_all=True, batch_size=batch_size)

    def extend_interventions(self, chunks: TensorDictBase) -> int:
        """Invert and store correction chunks; returns how many were stored (the rest were dropped)."""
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
