"""Replay-buffer storages in memory or on disk, and their state for a resumable session.

A buffer built with ``make_storage(capacity, directory)`` keeps its items in a
TorchRL :class:`~torchrl.data.LazyMemmapStorage` under ``directory``: every
``extend`` writes straight into memory-mapped files, and the session's
checkpoint records only the buffer's length and write cursor
(:func:`buffer_state`). Rows written after the last checkpoint lie beyond that
length, so :func:`load_buffer_state` after a crash restores exactly the
checkpointed buffer and the next ``extend`` overwrites them. This holds while
the buffer has not wrapped around its capacity (a wrapped buffer overwrites
checkpointed rows in place; size ``capacity`` above a session's corrections).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.storages import Storage

_METADATA = "storage_metadata.json"


def make_storage(capacity: int, directory: str | Path | None = None) -> Storage:
    """A memory-mapped storage under ``directory``, or an in-memory one when it is ``None``."""
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if directory is None:
        return LazyTensorStorage(capacity)
    # existsok: files a killed process created before its first checkpoint are written over
    return LazyMemmapStorage(capacity, scratch_dir=Path(directory), auto_cleanup=False, existsok=True)


def _on_disk(rb: ReplayBuffer) -> Path | None:
    storage = rb.storage
    if isinstance(storage, LazyMemmapStorage) and storage.scratch_dir is not None:
        return Path(storage.scratch_dir)
    return None


def buffer_state(rb: ReplayBuffer) -> dict[str, Any]:
    """The buffer's state for a checkpoint: length and cursor only when its items live on disk."""
    state = dict(rb.state_dict())
    state.pop("_transforms", None)  # a write-path transform is rebuilt by its owner, not restored
    directory = _on_disk(rb)
    if directory is not None:
        if rb.storage.initialized and not (directory / _METADATA).exists():
            rb.storage.dumps(directory)  # once: the file layout TorchRL's ``loads`` reads back
        state["_storage"] = {**state["_storage"], "_storage": {}}
    return state


def load_buffer_state(rb: ReplayBuffer, state: dict[str, Any]) -> None:
    """Restore :func:`buffer_state` into a buffer built the same way (same storage directory)."""
    directory = _on_disk(rb)
    if directory is not None and state["_storage"]["initialized"]:
        if not (directory / _METADATA).exists():
            raise FileNotFoundError(f"the checkpoint holds {state['_storage']['_len']} items stored under {directory}, but that directory has no {_METADATA}")
        rb.storage.loads(directory)
    rb.load_state_dict({**state, "_transforms": rb.state_dict()["_transforms"]})
