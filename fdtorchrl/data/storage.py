"""Replay-buffer storages in memory or on disk, and their state for a resumable session.

A buffer built with ``make_storage(capacity, directory)`` keeps its items in a
TorchRL :class:`~torchrl.data.LazyMemmapStorage` under ``directory``: every
``extend`` writes straight into memory-mapped files. The session's checkpoint
records the buffer's length and write cursor and (:func:`buffer_state`) the
directory's layout (every key's dtype and shape) and a SHA-256 of its first
``length`` rows. Rows written after the last checkpoint lie beyond that length,
so :func:`load_buffer_state` after a crash restores exactly the checkpointed
buffer and the next ``extend`` overwrites them. This holds while the buffer has
not wrapped around its capacity (a wrapped buffer overwrites checkpointed rows in
place, so its rows carry no checksum; size ``capacity`` above a session's corrections).

A run directory may come from someone else: its buffers are read tensors-only
(:mod:`fdtorchrl.data.memmap`) and checked against the checkpoint
(:func:`check_buffer_state`, :func:`check_buffers`) before anything is written.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.storages import Storage

from fdtorchrl.data.memmap import DTYPES, META, NAME, check_layout, key_name, read_layout, read_rows, rows_digest
from fdtorchrl.io import RunDirError

_STATE = "fdtorchrl"  # the entry of :func:`buffer_state` that describes the directory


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
    """The buffer's state for a checkpoint; on disk: its length, cursor, layout and a checksum of its rows."""
    state = dict(rb.state_dict())
    state.pop("_transforms", None)  # a write-path transform is rebuilt by its owner, not restored
    directory = _on_disk(rb)
    if directory is not None:
        state["_storage"] = {**state["_storage"], "_storage": {}}
        if rb.storage.initialized:  # described from memory: a stray file under ``directory`` cannot fail a save
            n, capacity = len(rb.storage), rb.storage.max_size
            leaves = rb.storage.get(slice(0, 0)).items(include_nested=True, leaves_only=True)
            wrapped = n >= capacity  # rows are overwritten in place from here on: no checksum
            state[_STATE] = {
                "dir": directory.name,
                "layout": {key_name(k): [str(v.dtype), [capacity, *v.shape[1:]]] for k, v in leaves},
                "rows": n,
                "sha256": None if wrapped else rows_digest(rb.storage.get(slice(0, n))),
            }
    return state


def check_buffer_state(directory: str | Path, state: dict[str, Any]) -> TensorDict | None:
    """Check the buffer files under ``directory`` against the checkpointed :func:`buffer_state`; returns its rows.

    Reads only. ``None`` when the checkpoint holds no rows on disk. A checkpoint of an earlier
    version (no layout recorded) is checked against the directory's own ``meta.json``.

    Raises:
        RunDirError: the files do not hold what the checkpoint expects (a missing or extra key,
            another dtype or shape, a wrong byte size, rows that do not match its checksum).
    """
    directory = Path(directory)
    try:
        n, initialized, info = int(state["_storage"]["_len"]), bool(state["_storage"]["initialized"]), state.get(_STATE)
        expected = None if info is None else {k: (DTYPES.get(d), tuple(s)) for k, (d, s) in info["layout"].items()}
        digest = None if info is None else info["sha256"]
    except (KeyError, TypeError, ValueError, AttributeError):
        raise RunDirError(directory, "the checkpoint holds no valid state for this buffer") from None
    if not initialized or n == 0:
        return None
    if info is not None and info.get("dir") != directory.name:
        raise RunDirError(directory, f"the checkpoint describes the buffer {info.get('dir')!r}, not this one")
    if not (directory / META).is_file():
        raise RunDirError(directory / META, f"missing: the checkpoint holds {n} items stored under {directory}")
    capacity, layout = read_layout(directory)
    if expected is not None:
        check_layout(directory, layout, expected)
    if n > capacity:
        raise RunDirError(directory / META, f"holds {capacity} rows, the checkpoint expects {n}")
    rows = read_rows(directory, layout, n)
    if digest is not None and rows_digest(rows) != digest:
        raise RunDirError(directory, f"the first {n} rows do not match the checkpoint's SHA-256; a buffer file was changed after the checkpoint was written (by another program, or a killed reinvert)")
    return rows


def load_buffer_state(rb: ReplayBuffer, state: dict[str, Any]) -> None:
    """Restore :func:`buffer_state` into a buffer built the same way (same storage directory).

    The files are checked (:func:`check_buffer_state`) before anything is written; then the checked
    rows are written back in place, which leaves their bytes as they were.
    """
    directory = _on_disk(rb)
    rows = check_buffer_state(directory, state) if directory is not None else None
    state = {k: v for k, v in state.items() if k != _STATE}
    if directory is not None:
        if rows is not None and rows.batch_size[0] and state["_storage"]["initialized"]:
            capacity = rb.storage.max_size
            if capacity < rows.batch_size[0]:
                raise RunDirError(directory, f"holds {rows.batch_size[0]} checkpointed rows, more than this buffer's capacity {capacity}")
            rb.storage.set(slice(0, rows.batch_size[0]), rows, set_cursor=False)  # maps the existing files (existsok)
        else:  # nothing stored yet: the first extend lays the files out again
            state = {**state, "_storage": {**state["_storage"], "initialized": False}}
    rb.load_state_dict({**state, "_transforms": rb.state_dict()["_transforms"]})


def buffer_directories(state: Any) -> list[tuple[str, dict[str, Any]]]:
    """Every on-disk buffer a checkpointed adapter state names: ``(directory name, buffer state)`` pairs."""
    found = []
    if isinstance(state, dict):
        if isinstance(state.get(_STATE), dict) and "_storage" in state:
            found.append((state[_STATE]["dir"], state))
        for v in state.values():
            found.extend(buffer_directories(v))
    return found


def check_buffers(storage_dir: str | Path, adapter_state: dict[str, Any]) -> None:
    """Check every on-disk buffer of a checkpointed adapter state under ``storage_dir`` (reads only).

    For a session to call before it writes anything; :func:`load_buffer_state` checks each buffer
    again as it loads it.
    """
    for name, state in buffer_directories(adapter_state):
        if not NAME.match(name):
            raise RunDirError(Path(storage_dir), f"the checkpoint names a buffer directory {name!r}")
        check_buffer_state(Path(storage_dir) / name, state)
