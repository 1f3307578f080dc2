"""Replay-buffer storages in memory or on disk, their state for a resumable session, and a reader that runs no code.

A buffer built with ``make_storage(capacity, directory)`` keeps its items in a
TorchRL :class:`~torchrl.data.LazyMemmapStorage` under ``directory``: every
``extend`` writes straight into memory-mapped files (tensordict's layout:
``meta.json`` plus one raw ``<key>.memmap`` file per tensor, a sub-directory per
nested tensordict). The session's checkpoint records the buffer's length and
write cursor, and (:func:`buffer_state`) the directory's layout (every key's
dtype and shape) and a SHA-256 of its first ``length`` rows. Rows written after
the last checkpoint lie beyond that length, so :func:`load_buffer_state` after a
crash restores exactly the checkpointed buffer and the next ``extend``
overwrites them. This holds while the buffer has not wrapped around its
capacity (a wrapped buffer overwrites checkpointed rows in place, so its rows
carry no checksum; size ``capacity`` above a session's corrections).

A run directory may come from someone else, so it is never loaded with
tensordict's or TorchRL's memmap loaders (they unpickle non-tensor entries):
:func:`read_layout` parses ``meta.json`` as JSON and accepts plain tensors and
nested tensordicts only, with every file's byte size matching its dtype and
shape and no other file beside them; :func:`read_rows` then reads raw bytes
with ``open(..., "rb")``, so reading never writes. Any mismatch raises
:class:`~fdtorchrl.io.RunDirError`, one line naming the file.
"""
from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any, Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.storages import Storage

from fdtorchrl.io import RunDirError, read_json

META = "meta.json"
_LEGACY = "storage_metadata.json"  # written by TorchRL's ``dumps`` in run directories of earlier versions; never read
_STATE = "fdtorchrl"  # the entry of :func:`buffer_state` that describes the directory
_TD_TYPE, _TD_CLASS = "<class 'tensordict._td.TensorDict'>", "tensordict:TensorDict"
_NAME = re.compile(r"[A-Za-z0-9_]+\Z")  # a key that is its own file name: no dots, slashes or encodings
DTYPES = {
    str(d): d
    for d in (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)
}

#: ``{key: (dtype, shape)}``; nested keys are joined with ``"/"`` (``"next/observation"``).
Layout = dict[str, tuple[torch.dtype, tuple[int, ...]]]


def make_storage(capacity: int, directory: str | Path | None = None) -> Storage:
    """A memory-mapped storage under ``directory``, or an in-memory one when it is ``None``."""
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if directory is None:
        return LazyTensorStorage(capacity)
    # existsok: files a killed process created before its first checkpoint are written over
    return LazyMemmapStorage(capacity, scratch_dir=Path(directory), auto_cleanup=False, existsok=True)


# --- reading a memory-mapped directory, tensors only ---------------------------
def read_layout(directory: str | Path) -> tuple[int, Layout]:
    """``(rows, layout)`` of the tensordict memmap directory ``directory``, checked without loading anything.

    Accepted: a ``meta.json`` of a plain ``TensorDict`` whose entries are CPU tensors of the dtypes in
    :data:`DTYPES` (one ``<key>.memmap`` file each, of exactly ``numel * itemsize`` bytes) or nested
    plain tensordicts (a sub-directory each), and no other file or link. Everything else raises.

    Args:
        directory: the directory ``TensorDict.memmap`` or a ``LazyMemmapStorage`` wrote.

    Raises:
        RunDirError: naming the file and what is wrong with it.
    """
    directory = Path(directory)
    layout: Layout = {}
    rows = _read_level(directory, "", None, layout)
    return rows, layout


def _read_level(directory: Path, prefix: str, rows: int | None, layout: Layout) -> int:
    if directory.is_symlink() or not directory.is_dir():
        raise RunDirError(directory, "missing, or not a directory")
    meta_path = directory / META
    meta = read_json(meta_path)
    if not isinstance(meta, dict):
        raise RunDirError(meta_path, f"expected a JSON object, got {type(meta).__name__}")
    if meta.get("_type") != _TD_TYPE or meta.get("_class", _TD_CLASS) != _TD_CLASS:
        raise RunDirError(meta_path, f"describes a {meta.get('_type')!r}; only plain tensordicts ({_TD_TYPE}) are read")
    shape = meta.get("shape")
    if not _int_list(shape) or len(shape) != 1 or (rows is not None and shape != [rows]):
        raise RunDirError(meta_path, f"batch shape {shape!r}, expected [rows]" + ("" if rows is None else f" = [{rows}] as its parent"))
    rows = shape[0]
    if meta.get("device") not in ("cpu", None, "None"):
        raise RunDirError(meta_path, f"device {meta.get('device')!r}, expected 'cpu'")
    expected_files = {META, _LEGACY}
    for key, entry in meta.items():
        if key in ("shape", "device", "_type", "_class", "_format_version"):
            continue
        if not _NAME.match(key) or not isinstance(entry, dict):
            raise RunDirError(meta_path, f"unexpected entry {key!r}: {entry!r}")
        if entry == {"type": "TensorDict"}:
            _read_level(directory / key, f"{prefix}{key}/", rows, layout)
            expected_files.add(key)
            continue
        if set(entry) != {"device", "shape", "dtype", "is_nested"} or entry["is_nested"] is not False or entry["dtype"] not in DTYPES or entry["device"] != "cpu":
            raise RunDirError(meta_path, f"entry {key!r} is not a plain CPU tensor of a known dtype ({entry!r}); non-tensor entries are never loaded")
        if not _int_list(entry["shape"]) or entry["shape"][:1] != [rows]:
            raise RunDirError(meta_path, f"entry {key!r} has shape {entry['shape']!r}, expected [{rows}, ...]")
        dtype, tshape = DTYPES[entry["dtype"]], tuple(entry["shape"])
        file = directory / f"{key}.memmap"
        nbytes = _numel(tshape) * dtype.itemsize
        if nbytes and (file.is_symlink() or not file.is_file()):
            raise RunDirError(file, f"missing: {META} lists {key!r} ({list(tshape)} {dtype}); the buffer is incomplete")
        size = file.stat().st_size if file.is_file() else 0
        if size != nbytes:
            raise RunDirError(file, f"has {size} bytes, expected {nbytes} ({list(tshape)} {dtype}); the file is truncated or damaged")
        layout[prefix + key] = (dtype, tshape)
        expected_files.add(file.name)
    for extra in sorted(p.name for p in directory.iterdir() if p.name not in expected_files):
        raise RunDirError(directory / extra, f"unexpected file in a memory-mapped buffer (not listed in {META}); refusing to read the directory")
    if (directory / _LEGACY).is_symlink():
        raise RunDirError(directory / _LEGACY, "is a link")
    return rows


def _int_list(x: Any) -> bool:
    return isinstance(x, list) and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in x)


def _numel(shape: Iterable[int]) -> int:
    n = 1
    for s in shape:
        n *= s
    return n


def check_layout(directory: str | Path, layout: Layout, expected: Layout) -> None:
    """Raise :class:`RunDirError` unless ``layout`` (read from ``directory``) has exactly the keys, dtypes and shapes of ``expected``."""
    if layout == expected:
        return
    missing, extra = sorted(set(expected) - set(layout)), sorted(set(layout) - set(expected))
    if missing or extra:
        raise RunDirError(Path(directory) / META, f"holds keys {sorted(layout)}, expected {sorted(expected)} (missing {missing}, unexpected {extra})")
    key = next(k for k in sorted(expected) if layout[k] != expected[k])
    raise RunDirError(Path(directory) / META, f"entry {key!r} is {layout[key][0]} {list(layout[key][1])}, expected {expected[key][0]} {list(expected[key][1])}")


def read_rows(directory: str | Path, layout: Layout, rows: int) -> TensorDict:
    """The first ``rows`` rows of every tensor in ``layout`` (checked by :func:`read_layout`), copied into memory.

    Files are opened read-only and never mapped, so a damaged or shrinking file can neither be
    written to nor crash the process.
    """
    directory = Path(directory)
    out = TensorDict({}, batch_size=[rows])
    for key, (dtype, shape) in layout.items():
        row_numel = _numel(shape[1:])
        if rows > shape[0]:
            raise RunDirError(directory / f"{key}.memmap", f"holds {shape[0]} rows, the checkpoint expects {rows}")
        nbytes = rows * row_numel * dtype.itemsize
        file = directory / f"{key}.memmap"
        data = bytearray(nbytes)
        if nbytes:
            with open(file, "rb") as f:
                got = f.readinto(data)
            if got != nbytes:
                raise RunDirError(file, f"ended after {got} bytes, expected at least {nbytes}")
        flat = torch.frombuffer(data, dtype=dtype) if nbytes else torch.empty(0, dtype=dtype)
        out.set(tuple(key.split("/")), flat.view(rows, *shape[1:]))
    return out


def rows_digest(td: TensorDictBase) -> str:
    """SHA-256 over the raw bytes of every tensor of ``td``, keys in sorted order (the checksum the checkpoint keeps)."""
    h = hashlib.sha256()
    for key in sorted(td.keys(include_nested=True, leaves_only=True), key=_key_name):
        t = td.get(key).detach().contiguous()
        h.update(_key_name(key).encode() + b"\0" + str(t.dtype).encode() + str(list(t.shape)).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _key_name(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else "/".join(key)


# --- a buffer's state in a checkpoint ------------------------------------------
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
        if rb.storage.initialized:
            n = len(rb.storage)
            capacity, layout = read_layout(directory)
            wrapped = n >= capacity  # rows are overwritten in place from here on: no checksum
            rows = None if wrapped else rb.storage.get(slice(0, n))
            state[_STATE] = {
                "dir": directory.name,
                "layout": {k: [str(d), list(s)] for k, (d, s) in layout.items()},
                "rows": n,
                "sha256": None if rows is None else rows_digest(rows),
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
    n = state["_storage"]["_len"]
    if not state["_storage"]["initialized"] or n == 0:
        return None
    if not (directory / META).is_file():
        raise RunDirError(directory / META, f"missing: the checkpoint holds {n} items stored under {directory}")
    capacity, layout = read_layout(directory)
    info = state.get(_STATE)
    if info is not None:
        expected = {k: (DTYPES.get(d), tuple(s)) for k, (d, s) in info["layout"].items()}
        check_layout(directory, layout, expected)
    if n > capacity:
        raise RunDirError(directory / META, f"holds {capacity} rows, the checkpoint expects {n}")
    rows = read_rows(directory, layout, n)
    digest = None if info is None else info["sha256"]
    if digest is not None and rows_digest(rows) != digest:
        raise RunDirError(directory, f"the first {n} rows do not match the checkpoint's SHA-256; a buffer file was changed after the checkpoint was written")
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
        if not _NAME.match(name):
            raise RunDirError(Path(storage_dir), f"the checkpoint names a buffer directory {name!r}")
        check_buffer_state(Path(storage_dir) / name, state)
