"""Replay-buffer storages in memory or on disk, and their state for a resumable session.

A buffer built with ``make_storage(capacity, directory)`` keeps its items in a
TorchRL :class:`~torchrl.data.LazyMemmapStorage` under ``directory``: every
``extend`` writes straight into memory-mapped files. The session's checkpoint
records the buffer's length and write cursor and (:func:`buffer_state`) the
directory's name and layout (every key's dtype and shape, so its capacity) and a
SHA-256 of its first ``length`` rows. Rows written after the last checkpoint lie
beyond that length, so :func:`load_buffer_state` after a crash restores exactly the
checkpointed buffer and the next ``extend`` overwrites them.

A buffer of a person's work (raw corrections, their inverted targets, a supervised
baseline's chunks) never overwrites a row: :func:`make_room` is called before each
``extend`` and grows it when full, to twice its capacity (or what the batch needs),
in a new directory beside the first one (``corrections`` -> ``corrections_x2048``),
the rows copied over; the old directory stays until a checkpoint naming the new one
is on disk (:func:`prune_buffers`), so a kill at any moment leaves the checkpointed
rows where the checkpoint says. Past ``limit`` rows it raises :class:`BufferFull`
before anything is written. A ring buffer (successful autonomous chunks, DSRL's
transitions: nothing a person made) keeps overwriting its oldest rows once full; a
wrapped ring rewrites checkpointed rows in place, so its checkpoint records
``"wrapped": True`` and no checksum (a resume after a kill finds the rows the
episode in progress overwrote), its layout and sizes are still checked, and a
warning says so when it first wraps.

A run directory may come from someone else: its buffers are read tensors-only
(:mod:`fdtorchrl.data.memmap`) and checked against the checkpoint
(:func:`check_buffer_state`, :func:`check_buffers`) before anything is written.

A buffer's checkpoint is made of TorchRL's public pieces: its writer's and sampler's own
``state_dict()``; its rows are restored by the storage's public ``set`` (in memory the
checkpoint holds them). It does not use TorchRL's ``ReplayBuffer.dumps``/``loads`` (or the
``TensorStorageCheckpointer`` under them): ``loads`` unpickles what the directory holds
(``prefetch.pkl``, which ``dumps`` writes, by ``pickle.load``; the storage by
``TensorDict.load_memmap(..., allow_pickle=True)``), so a file planted in a run directory would
run code; ``dumps`` copies the whole storage unless it lies where the dump goes; and it writes
each buffer's cursor and length in files of their own, apart from the session's one
checkpoint file, so a kill between the two would leave them out of step. Checkpoints written
before 2026-12-23 hold TorchRL's private ``ReplayBuffer.state_dict()`` layout instead;
:func:`_from_torchrl_layout` reads them.
"""

from __future__ import annotations

import logging
import re
import shutil
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.storages import Storage

from fdtorchrl.data.memmap import DTYPES, META, NAME, check_layout, key_name, read_layout, read_rows, rows_digest
from fdtorchrl.io import RunDirError

log = logging.getLogger(__name__)

_STATE = "fdtorchrl"  # the entry of :func:`buffer_state` that describes the buffer (rows, capacity; on disk its directory)
_FORMAT = 2  # the layout of :func:`buffer_state`: 2 from 2026-12-23 (public TorchRL pieces), 1 before (:func:`_from_torchrl_layout`)
_GROWN = re.compile(r"(?P<base>[A-Za-z0-9_]+?)_x(?P<capacity>[0-9]+)\Z")  # a grown buffer's directory: <base>_x<capacity>
_GROWING: weakref.WeakSet[Storage] = weakref.WeakSet()  # storages made with grow=True: they never wrap
_warned_wrap: weakref.WeakSet[Storage] = weakref.WeakSet()


class BufferFull(ValueError):
    """A buffer that must not overwrite its rows would pass its size limit; nothing was written."""


def make_storage(capacity: int, directory: str | Path | None = None, *, grow: bool = False) -> Storage:
    """A memory-mapped storage under ``directory``, or an in-memory one when it is ``None``.

    ``grow=True``: the buffer never wraps (its owner calls :func:`make_room` before each
    ``extend``), so a full one still checkpoints a checksum of its rows.
    """
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if directory is None:
        storage = LazyTensorStorage(capacity)
    else:  # existsok: files a killed process created before its first checkpoint are written over
        storage = LazyMemmapStorage(capacity, scratch_dir=Path(directory), auto_cleanup=False, existsok=True)
    if grow:
        _GROWING.add(storage)
    return storage


def _on_disk(rb: ReplayBuffer) -> Path | None:
    storage = rb.storage
    if isinstance(storage, LazyMemmapStorage) and storage.scratch_dir is not None:
        return Path(storage.scratch_dir)
    return None


def base_name(name: str) -> str:
    """The name a buffer's directory had before it grew (``corrections_x2048`` -> ``corrections``)."""
    m = _GROWN.match(name)
    return m["base"] if m else name


def check_room(buffers: Sequence[ReplayBuffer], n: int, *, limit: int, what: str) -> None:
    """Raise :class:`BufferFull` when one of ``buffers`` cannot take ``n`` more rows within ``limit``; writes nothing."""
    for rb in buffers:
        if len(rb.storage) + n > limit:
            raise BufferFull(
                f"the {what} buffer holds {len(rb.storage)} rows and may grow to max_capacity={limit}: {n} more could pass it, so none "
                f"was stored and no stored row was overwritten; raise max_capacity (--algo.max_capacity; for a run, algo.max_capacity in its config.json, then resume)"
            )


def make_room(buffers: Sequence[ReplayBuffer], n: int, *, limit: int, what: str) -> None:
    """Make each of ``buffers`` hold ``n`` more rows without overwriting one: grow the full ones.

    All are checked before any grows: when one would pass ``limit`` rows, :class:`BufferFull`
    is raised and nothing is written. A buffer grows to ``max(2 * capacity, length + n)``
    rows (at most ``limit``): a new storage of that capacity, in memory or in the directory
    ``<base>_x<capacity>`` beside its own, with its rows copied in (TorchRL's public
    ``ReplayBuffer.set_storage``, ``set_writer`` and ``extend``); the writer goes on after the copied rows.

    Args:
        buffers: replay buffers that never wrap (a person's corrections and what mirrors them).
        n: rows about to be extended.
        limit: the most rows a buffer may hold (``max_capacity``).
        what: what they hold, for the message.
    """
    check_room(buffers, n, limit=limit, what=what)
    for rb in buffers:
        storage, length = rb.storage, len(rb.storage)
        if length + n <= storage.max_size:
            continue
        capacity = min(limit, max(2 * storage.max_size, length + n))
        directory = _on_disk(rb)
        target = None if directory is None else directory.parent / f"{base_name(directory.name)}_x{capacity}"
        if target is not None and (target.exists() or target.is_symlink()):  # left by a process killed before its next checkpoint: ours, unused
            target.unlink() if target.is_symlink() or not target.is_dir() else shutil.rmtree(target)
        rows = storage.get(slice(0, length)).clone() if length else None
        rb.set_storage(make_storage(capacity, target, grow=True))
        rb.set_writer(type(rb.writer)())  # a fresh writer: the rows go back in by extend, and it goes on after them
        if rows is not None:
            rb.extend(rows)
        log.info("grew the %s buffer to %d rows%s", what, capacity, "" if target is None else f" ({target})")


def prune_buffers(storage_dir: str | Path, adapter_state: dict[str, Any]) -> None:
    """Remove the directories under ``storage_dir`` of buffers that grew, now that ``adapter_state`` is on disk.

    For a session to call after its checkpoint is written: only a directory whose name is that
    of a buffer the checkpoint names, or a grown one of it (``<base>_x<capacity>``), and that the
    checkpoint does not name, is removed; any other file is left alone.
    """
    named = {name for name, _ in buffer_directories(adapter_state)}
    bases = {base_name(name) for name in named}
    storage_dir = Path(storage_dir)
    for entry in sorted(storage_dir.iterdir()) if storage_dir.is_dir() else []:
        if entry.name not in named and base_name(entry.name) in bases and entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)


def buffer_state(rb: ReplayBuffer) -> dict[str, Any]:
    """The buffer's state for a checkpoint, from TorchRL's public pieces.

    ``"writer"`` and ``"sampler"``: the writer's and the sampler's own ``state_dict()`` (its
    cursor, a sampler's priorities); ``"fdtorchrl"``: the number of rows and the capacity, and
    on disk the directory's name, its layout and a checksum of its rows; in memory, ``"rows"``:
    the stored rows, a nested dict of tensors.
    """
    storage = rb.storage
    n, capacity, directory = len(storage), storage.max_size, _on_disk(rb)
    info = {"format": _FORMAT, "rows": n, "capacity": capacity, "dir": None, "layout": None, "wrapped": False, "sha256": None}
    state = {_STATE: info, "writer": rb.writer.state_dict(), "sampler": rb.sampler.state_dict()}
    if directory is None:
        if n:
            state["rows"] = storage.get(slice(0, n)).clone().to_dict()
        return state
    info["dir"] = directory.name
    if storage.initialized:  # described from memory: a stray file under ``directory`` cannot fail a save
        leaves = storage.get(slice(0, 0)).items(include_nested=True, leaves_only=True)
        wrapped = n >= capacity and storage not in _GROWING  # a full ring rewrites checkpointed rows in place: no checksum
        if wrapped and storage not in _warned_wrap:
            _warned_wrap.add(storage)
            log.warning("the buffer in %s is full (%d rows) and overwrites its oldest rows from now on; its rows are no longer checksummed", directory, capacity)
        info.update(
            layout={key_name(k): [str(v.dtype), [capacity, *v.shape[1:]]] for k, v in leaves},
            wrapped=wrapped,
            sha256=None if wrapped else rows_digest(storage.get(slice(0, n))),
        )
    return state


def _current(state: Any, where: Path) -> dict[str, Any]:
    """``state`` in the layout :func:`buffer_state` writes (one of the old layout read by :func:`_from_torchrl_layout`), checked for form."""
    try:
        if isinstance(state, dict) and "_storage" in state:
            state = _from_torchrl_layout(state)
        info = state[_STATE]
        n, capacity, name, layout = int(info["rows"]), info["capacity"], info["dir"], info["layout"]
        valid = n >= 0 and (capacity is None or int(capacity) >= 1) and (name is None or isinstance(name, str)) and (layout is None or isinstance(layout, dict))
        valid = valid and isinstance(state["writer"], dict) and isinstance(state["sampler"], dict) and isinstance(info["sha256"], (str, type(None)))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError):
        valid = False
    if not valid:
        raise RunDirError(where, "the checkpoint holds no valid state for this buffer")
    return state


def _from_torchrl_layout(state: dict[str, Any]) -> dict[str, Any]:
    """Read a buffer state of the OLD LAYOUT, written before 2026-12-23, into the current one.

    The old layout was TorchRL's private ``ReplayBuffer.state_dict()`` layout: ``"_storage"``
    holding ``"_storage"`` (the tensors in memory, ``{}`` on disk), ``"initialized"`` and
    ``"_len"``, beside ``"_writer"`` and ``"_sampler"`` (and ``"fdtorchrl"`` on disk, from the
    version that recorded layouts on). Kept so that run directories written before then still
    resume; nothing else reads that layout.
    """
    storage = state["_storage"]
    n = int(storage["_len"]) if storage["initialized"] else 0
    old = state.get(_STATE)
    info = {"format": 1, "rows": n, "capacity": None, "dir": None, "layout": None, "wrapped": False, "sha256": None}
    new = {_STATE: info, "writer": state["_writer"], "sampler": state["_sampler"]}
    if old is not None:  # on disk
        capacities = {int(shape[0]) for _, shape in old["layout"].values()}
        info.update(dir=old["dir"], layout=old["layout"], wrapped=bool(old.get("wrapped", False)), sha256=old["sha256"], capacity=capacities.pop() if len(capacities) == 1 else None)
    elif storage["initialized"] and storage["_storage"]:  # in memory: the storage's tensors, all its capacity
        tensors = TensorDict(storage["_storage"], [])
        capacities = {t.shape[0] for t in tensors.values(True, True) if isinstance(t, torch.Tensor) and t.ndim}
        if len(capacities) == 1:
            info["capacity"] = capacities.pop()
            new["rows"] = TensorDict(storage["_storage"], [info["capacity"]])[:n].to_dict()
    return new


def check_buffer_state(directory: str | Path, state: dict[str, Any]) -> TensorDict | None:
    """Check the buffer files under ``directory`` against the checkpointed :func:`buffer_state`; returns its rows.

    Reads only. ``None`` when the checkpoint holds no rows on disk. A checkpoint of an earlier
    version (no layout recorded) is checked against the directory's own ``meta.json``.

    Raises:
        RunDirError: the files do not hold what the checkpoint expects (a missing or extra key,
            another dtype or shape, a wrong byte size, rows that do not match its checksum).
    """
    directory = Path(directory)
    info = _current(state, directory)[_STATE]
    n, name, digest = int(info["rows"]), info["dir"], info["sha256"]
    try:
        expected = None if info["layout"] is None else {k: (DTYPES.get(d), tuple(s)) for k, (d, s) in info["layout"].items()}
    except (TypeError, ValueError, AttributeError):
        raise RunDirError(directory, "the checkpoint holds no valid state for this buffer") from None
    if n == 0:
        return None
    if name is not None and name != directory.name:
        raise RunDirError(directory, f"the checkpoint describes the buffer {name!r}, not this one")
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


def _memory_rows(state: dict[str, Any]) -> TensorDict | None:
    """The rows an in-memory buffer's state holds, checked: a nested dict of tensors of ``rows`` rows each."""
    n, rows = int(state[_STATE]["rows"]), state.get("rows")
    if n == 0:
        return None

    def tensors(d: Any) -> bool:
        return isinstance(d, dict) and all(isinstance(v, torch.Tensor) and v.ndim and v.shape[0] == n or tensors(v) for v in d.values())

    if not tensors(rows):
        raise RunDirError(Path("."), f"the checkpoint records {n} rows in memory for this buffer but holds no tensors of {n} rows")
    return TensorDict(rows, [n])


def load_buffer_state(rb: ReplayBuffer, state: dict[str, Any]) -> None:
    """Restore :func:`buffer_state` (or one of the old layout) into a buffer built the same way (same storage directory).

    A buffer that grew is restored at the capacity and in the directory the checkpoint records
    (``<base>_x<capacity>`` beside the one ``rb`` was built with; no other name is accepted).
    The files are checked (:func:`check_buffer_state`) before anything is written; then, through
    TorchRL's public API, the buffer is emptied, the checked rows are written back in place
    (``storage.set``, which leaves their bytes as they were) and the writer's and sampler's
    states are loaded.
    """
    state = _current(state, _on_disk(rb) or Path("."))
    _use_recorded_storage(rb, state)
    directory = _on_disk(rb)
    rows = check_buffer_state(directory, state) if directory is not None else _memory_rows(state)
    if rows is not None and rows.batch_size[0] > rb.storage.max_size:
        raise RunDirError(directory or Path("."), f"holds {rows.batch_size[0]} checkpointed rows, more than this buffer's capacity {rb.storage.max_size}")
    rb.empty()
    if rows is not None:
        rb.storage.set(slice(0, rows.batch_size[0]), rows)  # on disk: maps the existing files (existsok); its length is set
    rb.writer.load_state_dict(state["writer"])
    rb.sampler.load_state_dict(state["sampler"])


def _use_recorded_storage(rb: ReplayBuffer, state: dict[str, Any]) -> None:
    """Give ``rb`` a storage of the checkpointed capacity (and directory) where they differ from its own."""
    directory, storage, info = _on_disk(rb), rb.storage, state[_STATE]
    capacity, name = info["capacity"], info["dir"]
    if capacity is None or not info["rows"]:
        return  # not recorded (a checkpoint of an earlier version), or nothing stored: the buffer as built
    capacity = int(capacity)
    if directory is not None:
        base = base_name(directory.name)
        if name not in (base, f"{base}_x{capacity}"):
            raise RunDirError(directory, f"the checkpoint describes the buffer {str(name)[:80]!r} of capacity {capacity}, expected {base!r} or {base + '_x' + str(capacity)!r}")
        if name == directory.name and capacity == storage.max_size:
            return
    elif capacity == storage.max_size:
        return
    recorded = make_storage(capacity, None if directory is None else directory.parent / name, grow=storage in _GROWING)
    rb.set_storage(recorded)
    rb.set_writer(rb.writer)
    recorded.attach(rb)


def buffer_directories(state: Any) -> list[tuple[str, dict[str, Any]]]:
    """Every on-disk buffer a checkpointed adapter state names: ``(directory name, buffer state)`` pairs."""
    found = []
    if isinstance(state, dict):
        info = state.get(_STATE)
        if isinstance(info, dict) and ("_storage" in state or "writer" in state) and (info.get("dir") is not None or "_storage" in state):
            found.append((info["dir"], state))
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
