"""Read a tensordict memory-mapped directory tensors-only: no code runs, nothing is written.

tensordict's layout is ``meta.json`` (the batch shape, and each entry's dtype and
shape) plus one raw ``<key>.memmap`` file per tensor and a sub-directory per nested
tensordict; a non-tensor entry is a sub-directory holding a pickle. tensordict's
``load_memmap`` and TorchRL's storage ``loads`` unpickle those, so a directory
someone else wrote can run code on load. Here :func:`read_layout` parses
``meta.json`` as JSON and accepts plain CPU tensors and nested plain tensordicts
only, with every file's byte size matching its dtype and shape and no other file or
link beside them; :func:`read_rows` then reads raw bytes with ``open(..., "rb")``
(never a memory map, so a damaged file can neither be grown nor crash the process).
Any mismatch raises :class:`~fdtorchrl.io.RunDirError`, one line naming the file.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> path = tempfile.mkdtemp() + "/td"
    >>> _ = TensorDict({"x": torch.arange(6.0).view(3, 2)}, [3]).memmap(path)
    >>> rows, layout = read_layout(path)
    >>> rows, layout
    (3, {'x': (torch.float32, (3, 2))})
    >>> read_rows(path, layout, 2)["x"].tolist()
    [[0.0, 1.0], [2.0, 3.0]]
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl.io import RunDirError, read_json

META = "meta.json"
_LEGACY = "storage_metadata.json"  # written by TorchRL's ``dumps`` in run directories of earlier versions; never read
_TD_TYPE, _TD_CLASS = "<class 'tensordict._td.TensorDict'>", "tensordict:TensorDict"
NAME = re.compile(r"[A-Za-z0-9_]+\Z")  # a key that is its own file name: no dots, slashes or encodings
DTYPES = {str(d): d for d in (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)}

#: ``{key: (dtype, shape)}``; nested keys are joined with ``"/"`` (``"next/observation"``).
Layout = dict[str, tuple[torch.dtype, tuple[int, ...]]]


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
        if not NAME.match(key) or not isinstance(entry, dict):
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
    for entry in sorted(directory.iterdir()):
        if entry.name not in expected_files or entry.is_symlink():
            raise RunDirError(entry, f"unexpected file or link in a memory-mapped directory (not listed in {META}); refusing to read it")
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
            raise RunDirError(directory / f"{key}.memmap", f"holds {shape[0]} rows, expected at least {rows}")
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
    for key in sorted(td.keys(include_nested=True, leaves_only=True), key=key_name):
        t = td.get(key).detach().contiguous()
        h.update(key_name(key).encode() + b"\0" + str(t.dtype).encode() + str(list(t.shape)).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def key_name(key: str | tuple[str, ...]) -> str:
    """A tensordict key as :data:`Layout` spells it (nested keys joined with ``"/"``)."""
    return key if isinstance(key, str) else "/".join(key)
