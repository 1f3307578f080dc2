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
"""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys
from fdtorchrl.io import CHECKPOINT, CONFIG, safe_torch_load

RAW_KEYS = (keys.OBS, keys.EXPERT_CHUNK, keys.PROPOSED_ACTION, keys.EPISODE, keys.STEP, keys.TIMESTAMP)
INFO = "info.json"


def _session(run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(checkpoint, info)`` of the session in ``run_dir``, each read once."""
    state = safe_torch_load(run_dir / CHECKPOINT)
    cfg = json.loads((run_dir / CONFIG).read_text())
    return state, {"task": cfg["task"], "base_fingerprint": state["base_fingerprint"], "noise_shape": state["noise_shape"]}


def _stored_corrections(run_dir: Path, state: dict[str, Any]) -> TensorDict:
    if "corrections" not in state["adapter"]["objects"]:
        raise ValueError(f"the {state['algorithm']!r} session in {run_dir} records no raw corrections (FlowDAgger does)")
    n = state["adapter"]["objects"]["corrections"]["_storage"]["_len"]
    if n == 0:
        return TensorDict({}, [0])
    stored = TensorDict.load_memmap(run_dir / "buffers" / "corrections")
    return stored[:n].select(*RAW_KEYS).clone()


def session_corrections(run_dir: str | Path) -> TensorDict:
    """The raw corrections of the session in ``run_dir`` as of its last checkpoint (in memory)."""
    run_dir = Path(run_dir)
    return _stored_corrections(run_dir, safe_torch_load(run_dir / CHECKPOINT))


def export_corrections(run_dir: str | Path, out: str | Path) -> Path:
    """Write the session's corrections to ``out`` (a new directory, written whole or not at all)."""
    run_dir, out = Path(run_dir), Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; export into a new directory")
    state, info = _session(run_dir)
    td = _stored_corrections(run_dir, state)
    info = {"format": "fdtorchrl-corrections/1", **info, "rows": td.batch_size[0], "keys": list(RAW_KEYS)}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        td.memmap(tmp / "data")
        (tmp / INFO).write_text(json.dumps(info, indent=2))
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def load_corrections(path: str | Path) -> tuple[TensorDict, dict[str, Any]]:
    """``(corrections, info)`` from an exported dataset or a session directory."""
    path = Path(path)
    if (path / CHECKPOINT).exists():
        state, info = _session(path)
        return _stored_corrections(path, state), info
    if not (path / INFO).is_file():
        raise FileNotFoundError(f"{path} is neither a session directory ({CHECKPOINT}) nor exported corrections ({INFO})")
    info = json.loads((path / INFO).read_text())
    td = TensorDict.load_memmap(path / "data") if info["rows"] else TensorDict({}, [0])
    return td, info


def check_rows(td: TensorDictBase) -> None:
    missing = [k for k in RAW_KEYS if k not in td.keys()]
    if td.batch_size[0] and missing:
        raise ValueError(f"corrections lack the keys {missing}; expected {list(RAW_KEYS)}")
