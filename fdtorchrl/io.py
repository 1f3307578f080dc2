"""Checkpoint files: atomic writes and loads that execute no code."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

# The files of a session's run directory (see :mod:`fdtorchrl.session`).
CHECKPOINT = "session.pt"
CONFIG = "config.json"


def atomic_write(path: Path, write) -> None:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync it, then rename it onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temporary file, then rename: a crash leaves the old file intact."""
    atomic_write(Path(path), lambda f: torch.save(obj, f))


def atomic_json_dump(obj: Any, path: str | Path) -> None:
    atomic_write(Path(path), lambda f: f.write(json.dumps(obj, indent=2, default=str).encode()))


def safe_torch_load(path: str | Path) -> Any:
    """Load a checkpoint with ``weights_only=True``; a missing or corrupt file raises a named error."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"checkpoint {path} could not be loaded (corrupt, truncated or not a safe checkpoint): {err}") from err
