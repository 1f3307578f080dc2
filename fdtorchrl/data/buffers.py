"""The two replay buffers of FlowDAgger, sampled 50/50."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

from fdtorchrl import keys
from fdtorchrl.data.storage import buffer_state, load_buffer_state, make_room, make_storage
from fdtorchrl.inversion.transform import ActionInversion


class DualReplayBuffer:
    """Inverted interventions and successful autonomous noise, every batch half from each.

    The intervention buffer carries :class:`ActionInversion` on its write path
    (TorchRL's ``append_transform(inversion, invert=True)``), so an expert chunk is
    inverted once, when it is stored; chunks the inversion refuses are counted
    there and not stored, and a batch refused whole stores nothing.

    :meth:`sample` draws ``batch_size // 2`` row indices from each buffer with that
    buffer's own TorchRL sampler (uniform, from the global torch RNG, in the order
    interventions then autonomous: the draws TorchRL's ``ReplayBufferEnsemble`` with
    ``sample_from_all=True`` makes, so a batch is a deterministic function of that RNG and
    holds the rows an ensemble would return), reads those rows with one index per buffer
    into a view of its storage (plain tensors over the same memory, memory-mapped files on
    disk; rebuilt when the buffer's length changes) and concatenates them: exactly half
    from each buffer, without the per-row tensordict bookkeeping of an ensemble sample
    (about 15x faster a batch at a time, 50x in blocks: ``benchmarks/results/loop_profile_sampling.md``). While one buffer is empty, the whole
    batch comes from the other.

    Args:
        inversion: the write-path transform of the intervention buffer (``None``: targets are given).

    Keyword Args:
        batch_size: samples per batch (even).
        capacity: items each buffer is built for; the autonomous one keeps the last ``capacity``.
        max_capacity: the intervention buffer never overwrites a row: full, it grows, up to this many
            (:func:`~fdtorchrl.data.storage.make_room`; ``None``: it is a ring of ``capacity`` as well).
        directory: keep both buffers on disk, memory-mapped under ``directory/interventions``
            and ``directory/autonomous`` (``None``: in memory). See :mod:`fdtorchrl.data.storage`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> buffers = DualReplayBuffer(None, batch_size=8)
        >>> _ = buffers.extend_interventions(TensorDict({"observation": torch.randn(3, 5), "noise_target": torch.randn(3, 4, 2)}, [3]))
        >>> _ = buffers.extend_autonomous(TensorDict({"observation": torch.randn(50, 5), "noise_target": torch.randn(50, 4, 2)}, [50]))
        >>> batch = buffers.sample()
        >>> batch.batch_size, batch["index", "buffer_ids"].tolist()
        (torch.Size([8]), [0, 0, 0, 0, 1, 1, 1, 1])
    """

    def __init__(
        self,
        inversion: ActionInversion | None,
        *,
        batch_size: int = 256,
        capacity: int = 20_000,
        max_capacity: int | None = None,
        directory: str | Path | None = None,
    ):
        if batch_size < 2 or batch_size % 2:
            raise ValueError(f"batch_size must be even and >= 2 for a 50/50 split, got {batch_size}")
        self.batch_size = batch_size
        self.inversion = inversion
        sub = (lambda name: None) if directory is None else (lambda name: Path(directory) / name)
        self.max_capacity = max_capacity
        self.interventions = TensorDictReplayBuffer(storage=make_storage(capacity, sub("interventions"), grow=max_capacity is not None), sampler=RandomSampler(), batch_size=batch_size // 2)
        self.autonomous = TensorDictReplayBuffer(storage=make_storage(capacity, sub("autonomous")), sampler=RandomSampler(), batch_size=batch_size // 2)
        if inversion is not None:
            self.interventions.append_transform(inversion, invert=True)
        self._views: dict[int, tuple[int, TensorDictBase]] = {}

    def extend_interventions(self, chunks: TensorDictBase) -> int:
        """Invert and store correction chunks; returns how many were stored (the rest were refused)."""
        if chunks.batch_size[0] == 0:
            return 0
        if self.max_capacity is not None:
            make_room([self.interventions], chunks.batch_size[0], limit=self.max_capacity, what="intervention")
            self._views.pop(id(self.interventions), None)  # it may hold its rows in a new storage
        return len(self.interventions.extend(chunks))

    def extend_autonomous(self, chunks: TensorDictBase) -> int:
        """Store autonomous chunks (``"observation"``, ``"noise_target"``); returns how many."""
        if chunks.batch_size[0] == 0:
            return 0
        return len(self.autonomous.extend(chunks))

    def __len__(self) -> int:
        return len(self.interventions) + len(self.autonomous)

    def sample(self, num_batches: int | None = None) -> TensorDictBase:
        """A ``[batch_size]`` batch: 50/50 when both buffers hold data, else from the non-empty one.

        Each row carries ``("index", "index")`` (its row in its buffer) and ``("index",
        "buffer_ids")`` (0: interventions, 1: autonomous). A 50/50 batch holds the
        fields both buffers store (``"observation"``, ``"noise_target"``, ...); a batch
        from one buffer holds all of that buffer's fields.

        With ``num_batches=n`` it returns ``[n, batch_size]``: ``n`` batches, each exactly
        50/50, read with one index per buffer (``n * batch_size // 2`` draws from each
        sampler, interventions first: the draws of one ensemble sample of ``n * batch_size``
        rows, dealt out to the batches in order). For the same buffer contents the ``n``
        batches are distributed as ``n`` calls of ``sample()``; what a call costs beyond
        reading its rows is paid once (:meth:`FlowDAgger.update` reads its updates' batches
        this way, since nothing is written between them).
        """
        if num_batches is not None and (isinstance(num_batches, bool) or not isinstance(num_batches, int) or num_batches < 1):
            raise ValueError(f"num_batches must be a positive int or None, got {num_batches!r}")
        n = 1 if num_batches is None else num_batches
        n_int, n_auto = len(self.interventions), len(self.autonomous)
        if n_int and n_auto:
            half = self.batch_size // 2
            views = [self._view(self.interventions), self._view(self.autonomous)]
            other = set(views[1].keys(True, True))
            shared = [key for key in views[0].keys(True, True) if key in other]
            parts = [self._read(rb, view.select(*shared), n * half, i) for i, (rb, view) in enumerate(zip((self.interventions, self.autonomous), views))]
            batch = torch.cat([part.reshape(n, half) for part in parts], dim=1)
        elif n_int or n_auto:
            rb = self.interventions if n_int else self.autonomous
            batch = self._read(rb, self._view(rb), n * self.batch_size, 0 if n_int else 1).reshape(n, self.batch_size)
        else:
            raise RuntimeError("both replay buffers are empty: nothing to sample")
        return batch[0] if num_batches is None else batch

    def batches(self, n: int, *, max_bytes: int = 1 << 26) -> Iterator[TensorDictBase]:
        """``n`` batches of :meth:`sample`, read in blocks of ``sample(num_batches=k)`` of at most
        ``max_bytes`` each (at least one batch a block), for ``n`` updates with no write between them."""
        row_bytes = max(self._row_bytes(rb) for rb in (self.interventions, self.autonomous))
        per_block = max(1, max_bytes // max(1, row_bytes * self.batch_size))
        for start in range(0, n, per_block):
            yield from self.sample(num_batches=min(per_block, n - start)).unbind(0)

    def _row_bytes(self, rb: TensorDictReplayBuffer) -> int:
        if len(rb) == 0:
            return 0
        return sum(t[0].numel() * t.element_size() for t in self._view(rb).values(True, True))

    def _view(self, rb: TensorDictReplayBuffer) -> TensorDictBase:
        """The stored rows of ``rb`` as plain tensors sharing the storage's memory (memory-mapped files on disk).

        Built once per buffer length: rows written in place (a wrapped buffer, a buffer
        emptied and refilled) show through it; a longer buffer gets a new view.
        """
        n = len(rb.storage)
        cached = self._views.get(id(rb))
        if cached is None or cached[0] != n:
            view = rb.storage.get(slice(None)).exclude(keys.INDEX).apply(lambda x: x.as_subclass(torch.Tensor))
            self._views[id(rb)] = cached = (n, view)
        return cached[1]

    @staticmethod
    def _read(rb: TensorDictReplayBuffer, view: TensorDictBase, n: int, buffer_id: int) -> TensorDictBase:
        """``n`` rows of ``view`` at indices drawn by ``rb``'s own sampler, through ``rb``'s read-path transforms."""
        index, _ = rb.sampler.sample(rb.storage, n)
        rows = view[index]
        rows.set((keys.INDEX, keys.INDEX), index)
        rows.set(keys.BUFFER_IDS, torch.full_like(index, buffer_id))
        return rb.transform(rows) if len(rb.transform) else rows

    def state_dict(self) -> dict[str, Any]:
        return {"interventions": buffer_state(self.interventions), "autonomous": buffer_state(self.autonomous)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._views.clear()  # a restored storage may hold its rows in new memory
        load_buffer_state(self.interventions, state["interventions"])
        load_buffer_state(self.autonomous, state["autonomous"])

