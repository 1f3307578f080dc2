"""The two replay buffers of FlowDAgger, sampled 50/50."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, Sampler

from fdtorchrl import keys
from fdtorchrl.data.storage import buffer_state, load_buffer_state, make_room, make_storage
from fdtorchrl.inversion.transform import ActionInversion

WEIGHT = "priority_weight"  # the importance weight TorchRL's PrioritizedSampler returns with its indices


class DualReplayBuffer:
    """Inverted interventions and successful autonomous noise, every batch half from each.

    The intervention buffer carries :class:`ActionInversion` on its write path
    (TorchRL's ``append_transform(inversion, invert=True)``), so an expert chunk is
    inverted once, when it is stored; chunks the inversion refuses are counted
    there and not stored, and a batch refused whole stores nothing.

    :meth:`sample` draws ``batch_size // 2`` rows from each buffer with that buffer's own
    TorchRL sampler, in the order interventions then autonomous (the draws TorchRL's
    ``ReplayBufferEnsemble`` with ``sample_from_all=True`` makes), and concatenates them:
    exactly half from each buffer. While one buffer is empty, the whole batch comes from
    the other.

    A buffer with any sampler but a plain :class:`~torchrl.data.replay_buffers.RandomSampler`
    is read by its own public ``sample``, so what the sampler returns besides the indices
    (a ``PrioritizedSampler``'s ``"priority_weight"``, ...) is kept in the batch, and
    :meth:`update_priority` / :meth:`update_tensordict_priority` pass priorities back to the
    buffer each row came from. A ``RandomSampler`` returns nothing besides its indices: its
    indices (``sampler.sample(storage, n)``, uniform, from the global torch RNG, so a batch is
    a deterministic function of that RNG and holds the rows an ensemble would return) are read
    with one index into a view of its storage (plain tensors over the same memory,
    memory-mapped files on disk; rebuilt when the buffer's length changes), without the
    per-row tensordict bookkeeping of ``ReplayBuffer.sample`` (about 15x faster than an
    ensemble a batch at a time, 50x in blocks: ``benchmarks/results/loop_profile_sampling.md``).

    Args:
        inversion: the write-path transform of the intervention buffer (``None``: targets are given).

    Keyword Args:
        batch_size: samples per batch (even).
        capacity: items each buffer is built for; the autonomous one keeps the last ``capacity``.
        max_capacity: the intervention buffer never overwrites a row: full, it grows, up to this many
            (:func:`~fdtorchrl.data.storage.make_room`; ``None``: it is a ring of ``capacity`` as well).
        directory: keep both buffers on disk, memory-mapped under ``directory/interventions``
            and ``directory/autonomous`` (``None``: in memory). See :mod:`fdtorchrl.data.storage`.
        samplers: the TorchRL samplers of the intervention and the autonomous buffer (``None``:
            a ``RandomSampler`` each), e.g. ``(PrioritizedSampler(capacity, alpha, beta), None)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> buffers = DualReplayBuffer(None, batch_size=8)
        >>> _ = buffers.extend_interventions(TensorDict({"observation": torch.randn(3, 5), "noise_target": torch.randn(3, 4, 2)}, [3]))
        >>> _ = buffers.extend_autonomous(TensorDict({"observation": torch.randn(50, 5), "noise_target": torch.randn(50, 4, 2)}, [50]))
        >>> batch = buffers.sample()
        >>> batch.batch_size, batch["index", "buffer_ids"].tolist()
        (torch.Size([8]), [0, 0, 0, 0, 1, 1, 1, 1])
        >>> buffers.update_priority(batch["index"], torch.ones(8))  # no prioritized sampler here: nothing to update
    """

    def __init__(
        self,
        inversion: ActionInversion | None,
        *,
        batch_size: int = 256,
        capacity: int = 20_000,
        max_capacity: int | None = None,
        directory: str | Path | None = None,
        samplers: tuple[Sampler | None, Sampler | None] = (None, None),
    ):
        if batch_size < 2 or batch_size % 2:
            raise ValueError(f"batch_size must be even and >= 2 for a 50/50 split, got {batch_size}")
        self.batch_size = batch_size
        self.inversion = inversion
        sub = (lambda name: None) if directory is None else (lambda name: Path(directory) / name)
        self.max_capacity = max_capacity
        if len(samplers) != 2:
            raise ValueError(f"samplers must be a pair (interventions, autonomous), got {len(samplers)} of them")
        own = [RandomSampler() if s is None else s for s in samplers]
        self.interventions = TensorDictReplayBuffer(storage=make_storage(capacity, sub("interventions"), grow=max_capacity is not None), sampler=own[0], batch_size=batch_size // 2)
        self.autonomous = TensorDictReplayBuffer(storage=make_storage(capacity, sub("autonomous")), sampler=own[1], batch_size=batch_size // 2)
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
        fields both buffers store (``"observation"``, ``"noise_target"``, ...) and what both
        samplers return besides the indices, and ``"priority_weight"`` where one of them returns
        it (1.0 on the rows of the other: a uniform draw needs no correction); a batch from
        one buffer holds all of that buffer's fields and its sampler's info.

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
            other = set(self._view(self.autonomous).keys(True, True))
            shared = [key for key in self._view(self.interventions).keys(True, True) if key in other]
            parts = [self._read(rb, n * half, i, shared) for i, rb in enumerate(self._buffers)]
            if any(type(rb.sampler) is not RandomSampler for rb in self._buffers):  # one part may hold info the other lacks
                parts = _joined(parts)
            batch = torch.cat([part.reshape(n, half) for part in parts], dim=1)
        elif n_int or n_auto:
            i = 0 if n_int else 1
            batch = self._read(self._buffers[i], n * self.batch_size, i).reshape(n, self.batch_size)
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

    def _read(self, rb: TensorDictReplayBuffer, n: int, buffer_id: int, fields: list | None = None) -> TensorDictBase:
        """``n`` rows of ``rb`` drawn by its own sampler, through its read-path transforms, with the sampler's info.

        A plain ``RandomSampler`` returns no info: its indices are read from :meth:`_view` (only
        ``fields``, when given). Any other sampler goes through ``rb.sample``, which keeps its info.
        """
        if type(rb.sampler) is RandomSampler:
            view = self._view(rb)
            index, _ = rb.sampler.sample(rb.storage, n)  # its info is always {}
            rows = (view if fields is None else view.select(*fields))[index]
            _set_index(rows, index, buffer_id)
            return rb.transform(rows) if len(rb.transform) else rows
        with warnings.catch_warnings():  # n is rarely the sub-buffer's batch_size; the n asked for is meant
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            rows = rb.sample(n)  # TensorDictReplayBuffer.sample writes the sampler's info into the rows
        index = rows.get(keys.INDEX)
        rows = rows.exclude(keys.INDEX)
        _set_index(rows, index, buffer_id)
        return rows

    @property
    def _buffers(self) -> tuple[TensorDictReplayBuffer, TensorDictReplayBuffer]:
        return self.interventions, self.autonomous

    def update_priority(self, index: TensorDictBase, priority: torch.Tensor | float) -> None:
        """Pass the priorities of sampled rows back to the buffers they came from.

        Each buffer with a prioritized sampler gets its rows' priorities through its public
        ``update_priority``; rows of a buffer whose sampler takes no priorities (a
        ``RandomSampler``) are skipped.

        Args:
            index: a batch's ``"index"`` entry (``batch["index"]``: ``"index"``, its row in its buffer,
                and ``"buffer_ids"``), of any batch shape.
            priority: one per row (``index``'s batch shape), or one number for all of them.
        """
        ids = index.get("buffer_ids")
        if ids.shape != index.batch_size:
            raise ValueError(f"index must hold one buffer id per row, of shape {tuple(index.batch_size)}, got {tuple(ids.shape)}")
        priority = torch.as_tensor(priority)
        if priority.ndim and priority.shape != index.batch_size:
            raise ValueError(f"priority must hold one value per sampled row, of shape {tuple(index.batch_size)}, got {tuple(priority.shape)}")
        ids, rows = ids.reshape(-1), index.get("index").reshape(ids.numel(), *index.get("index").shape[index.ndim :])
        priority = priority.expand(index.batch_size).reshape(-1)
        for b, rb in enumerate(self._buffers):
            mine = ids == b
            if type(rb.sampler).update_priority is not Sampler.update_priority and bool(mine.any()):
                rb.update_priority(rows[mine], priority[mine])

    def update_tensordict_priority(self, batch: TensorDictBase, priority_key: str = "td_error") -> None:
        """:meth:`update_priority` with the priorities a sampled ``batch`` holds at ``priority_key`` (one per row)."""
        if priority_key not in batch.keys(True):
            raise KeyError(f"the batch holds no priorities at {priority_key!r}: expected one per row there")
        self.update_priority(batch.get(keys.INDEX), batch.get(priority_key))

    def state_dict(self) -> dict[str, Any]:
        return {"interventions": buffer_state(self.interventions), "autonomous": buffer_state(self.autonomous)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._views.clear()  # a restored storage may hold its rows in new memory
        load_buffer_state(self.interventions, state["interventions"])
        load_buffer_state(self.autonomous, state["autonomous"])


def _set_index(rows: TensorDictBase, index: torch.Tensor, buffer_id: int) -> None:
    rows.set((keys.INDEX, keys.INDEX), index)
    rows.set(keys.BUFFER_IDS, torch.full(rows.batch_size, buffer_id, dtype=torch.long, device=index.device))


def _joined(parts: list[TensorDictBase]) -> list[TensorDictBase]:
    """The two halves of a batch with the same keys: those both hold, and ``WEIGHT`` where one holds it (1.0 elsewhere)."""
    weights = [p.get(WEIGHT) for p in parts if WEIGHT in p.keys()]
    for p in parts:
        if weights and WEIGHT not in p.keys():
            p.set(WEIGHT, torch.ones(p.batch_size, dtype=weights[0].dtype))
    other = set(parts[1].keys(True, True))
    shared = [key for key in parts[0].keys(True, True) if key in other]
    return [p.select(*shared) for p in parts]
