"""A session's recorded corrections as a dataset: load, export, load back.

Format: a tensordict memory-mapped directory (TorchRL's on-disk storage
layout), one row per correction chunk with ``"observation"``, ``"expert_chunk"``
``[H, A]``, ``"proposed_action"`` ``[H, A]``, ``"episode"``, ``"step"`` and
``"timestamp"``, plus ``info.json`` (task, base fingerprint, noise shape). Any
TorchRL user reads it with ``TensorDict.load_memmap(path)`` (zero-copy) or
into a ``LazyMemmapStorage``; no extra dependency. A LeRobot dataset stores
per-step frames in parquet with videos and needs the ``lerobot`` package (and
its own torch pins); it has no place for chunk-level fields such as the
proposed chunk, so fdtorchrl keeps TorchRL's format.

Reading runs no code and writes nothing: a session's buffer and an export are
read tensors-only (:mod:`fdtorchrl.data.memmap`), checked against the
checkpoint's layout and checksum (a session) or ``info.json``'s row count and
SHA-256 (an export), and refused with :class:`~fdtorchrl.io.RunDirError`, one
line naming the file, when they do not match. ``info.json`` records the
SHA-256 of the rows; exports written before it existed are read without it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys
from fdtorchrl.data.memmap import NAME, Layout, read_layout, read_rows, rows_digest
from fdtorchrl.data.storage import _STATE, base_name, check_buffer_state
from fdtorchrl.io import CHECKPOINT, CONFIG, RunDirError, read_json, refuse_links, safe_torch_load

RAW_KEYS = (keys.OBS, keys.EXPERT_CHUNK, keys.PROPOSED_ACTION, keys.EPISODE, keys.STEP, keys.TIMESTAMP)
INFO = "info.json"
FORMAT = "fdtorchrl-corrections/1"
BUFFER = Path("buffers") / "corrections"  # where a FlowDAgger session keeps them, under its run directory
#: dtype and number of dims of each raw field (what :func:`fdtorchrl.algorithms.flowdagger.raw_record` writes)
RAW_LAYOUT = {
    keys.OBS: (torch.float32, 2),
    keys.EXPERT_CHUNK: (torch.float32, 3),
    keys.PROPOSED_ACTION: (torch.float32, 3),
    keys.EPISODE: (torch.int64, 1),
    keys.STEP: (torch.int64, 1),
    keys.TIMESTAMP: (torch.float64, 1),
}
_INFO_FIELDS = {"format": str, "task": str, "base_fingerprint": str, "noise_shape": list, "rows": int, "keys": list, "sha256": str}


#: what an entry of a multi-modal observation may be: float32 (state) or uint8 (images), at least [N, d]
_OBS_ENTRY = (torch.float32, torch.uint8)


def _check_raw_layout(directory: Path, layout: Layout, *, extra: tuple[str, ...] = ()) -> None:
    """Raise unless ``layout`` holds exactly the raw fields (plus ``extra``) with their dtypes and shapes.

    The observation is one float32 ``[N, D]`` entry, or a dict's entries (``observation/state``,
    ``observation/images/<camera>``: float32 or uint8, each at least ``[N, d]``)."""
    prefix = keys.OBS + "/"
    entries = {k: v for k, v in layout.items() if k.startswith(prefix)}
    for key, (dtype, shape) in entries.items():
        if dtype not in _OBS_ENTRY or len(shape) < 2:
            raise RunDirError(directory / f"{key}.memmap", f"is {dtype} {list(shape)}, expected an observation entry of {[str(d) for d in _OBS_ENTRY]} with at least 2 dims")
    if entries:
        layout = {k: v for k, v in layout.items() if k not in entries}
        layout[keys.OBS] = (torch.float32, (0, 0))  # checked above, entry by entry
    if set(layout) - set(extra) != set(RAW_KEYS):
        raise RunDirError(directory / "meta.json", f"holds keys {sorted(layout)}, expected the raw correction fields {list(RAW_KEYS)}")
    for key, (dtype, ndim) in RAW_LAYOUT.items():
        got_dtype, shape = layout[key]
        if got_dtype != dtype or len(shape) != ndim:
            raise RunDirError(directory / f"{key}.memmap", f"is {got_dtype} {list(shape)}, expected {dtype} with {ndim} dims")
    if layout[keys.PROPOSED_ACTION][1] != layout[keys.EXPERT_CHUNK][1]:
        raise RunDirError(
            directory / f"{keys.PROPOSED_ACTION}.memmap", f"has shape {list(layout[keys.PROPOSED_ACTION][1])}, expected that of {keys.EXPERT_CHUNK!r}, {list(layout[keys.EXPERT_CHUNK][1])}"
        )


def _session(run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(checkpoint, info)`` of the session in ``run_dir``, each read once (no link inside it is followed)."""
    refuse_links(run_dir)
    state = safe_torch_load(run_dir / CHECKPOINT)
    cfg = read_json(run_dir / CONFIG)  # only its task is read here
    if not (isinstance(cfg, dict) and isinstance(cfg.get("task"), str)):
        raise RunDirError(run_dir / CONFIG, "holds no task name (key 'task', a string)")
    try:
        info = {"task": cfg["task"], "base_fingerprint": str(state["base_fingerprint"]), "noise_shape": [int(v) for v in state["noise_shape"]]}
    except (KeyError, TypeError, ValueError) as err:
        raise RunDirError(run_dir / CHECKPOINT, f"is not a session checkpoint (no valid {err})") from None
    return state, info


def _stored_corrections(run_dir: Path, state: dict[str, Any]) -> TensorDict:
    try:
        objects, algorithm = state["adapter"]["objects"], state["algorithm"]
    except (KeyError, TypeError):
        raise RunDirError(run_dir / CHECKPOINT, "is not a session checkpoint (no adapter state)") from None
    if "corrections" not in objects:
        raise ValueError(f"the {algorithm!r} session in {run_dir} records no raw corrections (FlowDAgger does)")
    try:
        name = (objects["corrections"].get(_STATE) or {}).get("dir", BUFFER.name)  # "corrections_x<capacity>" once it grew
    except (AttributeError, TypeError):
        raise RunDirError(run_dir / CHECKPOINT, "holds no valid state for the corrections buffer") from None
    if not isinstance(name, str) or not NAME.match(name) or base_name(name) != BUFFER.name:
        raise RunDirError(run_dir / CHECKPOINT, f"names the corrections buffer {str(name)[:80]!r}, expected {BUFFER.name!r} or {BUFFER.name + '_x<capacity>'!r}")
    directory = run_dir / BUFFER.parent / name
    try:
        rows = check_buffer_state(directory, objects["corrections"])
    except (KeyError, TypeError):
        raise RunDirError(run_dir / CHECKPOINT, "holds no valid state for the corrections buffer") from None
    if rows is None:
        return TensorDict({}, [0])
    _check_raw_layout(directory, {"/".join(k) if isinstance(k, tuple) else k: (v.dtype, tuple(v.shape)) for k, v in rows.items(True, True)}, extra=("index",))
    return rows.select(*RAW_KEYS)


def session_corrections(run_dir: str | Path) -> TensorDict:
    """The raw corrections of the session in ``run_dir`` as of its last checkpoint (in memory; reads only)."""
    run_dir = Path(run_dir)
    refuse_links(run_dir)
    return _stored_corrections(run_dir, safe_torch_load(run_dir / CHECKPOINT))


def export_corrections(run_dir: str | Path, out: str | Path) -> Path:
    """Write the session's corrections to ``out`` (a new directory, written whole or not at all).

    Nothing under ``run_dir`` is written; its files are checked first (see the module's docstring).
    ``out`` may not lie inside ``run_dir`` (symlinks and ``..`` resolved): a run directory holds
    what its session wrote and nothing else. The export is written into a temporary directory
    beside ``out``, ``.<name>.export-<pid>-<random>``, then renamed into place; one left by an
    export that was killed (its process is gone) is removed by the next export into ``out``, and
    while another live process writes ``out`` the export is refused, as is one that loses the race
    to rename: ``FileExistsError``, one line, nothing written.
    """
    run_dir, out = Path(run_dir), Path(out)
    if out.exists() or out.is_symlink():
        raise FileExistsError(f"{out} exists; export into a new directory")
    inside = run_dir.resolve()
    if out.resolve() == inside or inside in out.resolve().parents:
        raise ValueError(f"{out} is inside the run directory {run_dir}; export into a new directory outside it")
    state, info = _session(run_dir)
    td = _stored_corrections(run_dir, state)
    info = {"format": FORMAT, **info, "rows": td.batch_size[0], "keys": list(RAW_KEYS), "sha256": rows_digest(td)}
    out.parent.mkdir(parents=True, exist_ok=True)
    _clear_stale_exports(out)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.export-{os.getpid()}-"))
    try:
        td.memmap(tmp / "data")
        (tmp / INFO).write_text(json.dumps(info, indent=2))
        try:
            tmp.rename(out)
        except OSError:
            if out.exists():  # another export renamed first
                raise FileExistsError(f"{out} exists (another export wrote it first); export into a new directory") from None
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _clear_stale_exports(out: Path) -> None:
    """Remove the temporary copies of exports into ``out`` whose process is gone; refuse while a live one writes.

    Only a directory (not a link) named ``.<out name>.export-<pid>-<random>`` holding nothing but what an
    export writes (``data/``, ``info.json``) is ever removed.
    """
    pattern = re.compile(re.escape(f".{out.name}.export-") + r"(?P<pid>[0-9]+)-[A-Za-z0-9_]+\Z")
    for entry in sorted(out.parent.iterdir()):
        m = pattern.match(entry.name)
        if m is None or entry.is_symlink() or not entry.is_dir() or not {p.name for p in entry.iterdir()} <= {"data", INFO}:
            continue
        pid = int(m["pid"])
        if pid != os.getpid() and _alive(pid):
            raise FileExistsError(f"another export (process {pid}) is writing {out}; export into a new directory")
        if pid != os.getpid():
            shutil.rmtree(entry)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # another user's process, or not a pid: left alone
    return True


def _read_info(path: Path) -> dict[str, Any]:
    info = read_json(path)
    if not isinstance(info, dict):
        raise RunDirError(path, f"expected a JSON object, got {type(info).__name__}")
    for name, kind in _INFO_FIELDS.items():
        if not isinstance(info.get(name), kind) or isinstance(info.get(name), bool):
            raise RunDirError(path, f"key {name!r} is {info.get(name)!r}, expected a {kind.__name__}")
    if info["format"] != FORMAT:
        raise RunDirError(path, f"format {info['format']!r}, expected {FORMAT!r}")
    if info["keys"] != list(RAW_KEYS) or info["rows"] < 0:
        raise RunDirError(path, f"describes keys {info['keys']!r} and {info['rows']!r} rows, expected keys {list(RAW_KEYS)} and rows >= 0")
    return info


def load_corrections(path: str | Path) -> tuple[TensorDict, dict[str, Any]]:
    """``(corrections, info)`` from an exported dataset or a session directory (in memory; reads only).

    Raises:
        RunDirError: a file is not what the checkpoint or ``info.json`` says (see the module's docstring).
    """
    path = Path(path)
    if path.is_dir():
        refuse_links(path)  # no file is read through a link out of the directory
    if (path / CHECKPOINT).exists():
        state, info = _session(path)
        return _stored_corrections(path, state), info
    if not (path / INFO).is_file():
        raise FileNotFoundError(f"{path} is neither a session directory ({CHECKPOINT}) nor exported corrections ({INFO})")
    info = _read_info(path / INFO)
    data = path / "data"
    rows, layout = read_layout(data)
    if rows != info["rows"]:
        raise RunDirError(data / "meta.json", f"holds {rows} rows, {INFO} says {info['rows']}")
    if not rows:
        return TensorDict({}, [0]), info
    _check_raw_layout(data, layout)
    td = read_rows(data, layout, rows)
    if rows_digest(td) != info["sha256"]:
        raise RunDirError(data, f"the rows do not match the SHA-256 in {INFO}; a file was changed after the export")
    return td, info


def check_rows(td: TensorDictBase) -> None:
    """Raise a ``ValueError`` naming the key unless ``td`` holds every raw field, each finite.

    A proposed chunk that is NaN whole is the mark of one not given (``raw_record``); any other
    NaN or inf, in any float field, is refused.
    """
    missing = [k for k in RAW_KEYS if k not in td.keys()]
    if td.batch_size[0] and missing:
        raise ValueError(f"corrections lack the keys {missing}; expected {list(RAW_KEYS)}")
    for key in (keys.OBS, keys.EXPERT_CHUNK, keys.PROPOSED_ACTION, keys.TIMESTAMP):
        value = td.get(key, None)
        if not isinstance(value, torch.Tensor) or not value.is_floating_point() or not value.numel():
            continue
        rows = value.reshape(value.shape[0], -1)
        ok = torch.isfinite(rows).all(1)
        if key == keys.PROPOSED_ACTION:
            ok |= torch.isnan(rows).all(1)  # not given
        if not bool(ok.all()):
            row = int((~ok).nonzero()[0])
            raise ValueError(f"corrections: {key!r} holds a NaN or inf at row {row}; expected finite values")
