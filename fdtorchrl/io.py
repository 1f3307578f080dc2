"""Files of a run directory: atomic writes, loads that execute no code, checked configs, a run lock."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import re
import tempfile
import types
import typing
from pathlib import Path
from typing import Any

import torch

from fdtorchrl.limits import cut

# The files of a session's run directory (see :mod:`fdtorchrl.session`).
CHECKPOINT = "session.pt"
CONFIG = "config.json"
#: the largest JSON file of a run directory or an export that is read (config.json, info.json, meta.json)
JSON_MAX_BYTES = 16 * 2**20
#: the most entries :func:`refuse_links` looks at: a run directory holds a few dozen
WALK_MAX_ENTRIES = 100_000


class RunDirError(ValueError):
    """A run directory or an export that fdtorchrl refuses to read: one line naming the file and what is wrong."""

    def __init__(self, path: str | Path, problem: str):
        self.path, self.problem = Path(path), problem
        super().__init__(f"{path}: {problem}".replace("\n", " "))

    def __reduce__(self):  # picklable across processes despite the two-argument constructor
        return type(self), (self.path, self.problem)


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


def refuse_links(root: str | Path) -> None:
    """Raise :class:`RunDirError` naming the first symbolic or hard link under the directory ``root``.

    A run directory or an export may come from someone else: a link inside it (``buffers/``, a
    buffer's folder, ``session.pt``, ``episodes.jsonl``, ``logs/``, an export's ``data/``, ...)
    would make a session write, or a reader read, a file outside it. ``root`` itself may be
    reached through a link (the path is the user's); nothing below it may be one, and no regular
    file below it may have a second name (a hard link: a buffer's memory map is written in place).
    The walk reads only, follows no link and stops after :data:`WALK_MAX_ENTRIES` entries.
    """
    root, seen, stack = Path(root), 0, [Path(root)]
    while stack:
        directory = stack.pop()
        try:
            entries = list(os.scandir(directory))
        except OSError as err:
            raise RunDirError(directory, f"cannot be listed ({err.strerror})") from None
        for entry in entries:
            seen += 1
            if seen > WALK_MAX_ENTRIES:
                raise RunDirError(root, f"holds more than {WALK_MAX_ENTRIES} files; not a run directory or an export")
            if entry.is_symlink():
                raise RunDirError(entry.path, f"is a symbolic link (to {cut(os.readlink(entry.path))}): refusing to follow it out of {root}")
            if entry.is_dir(follow_symlinks=False):
                stack.append(Path(entry.path))
            elif entry.is_file(follow_symlinks=False) and entry.stat(follow_symlinks=False).st_nlink > 1:
                raise RunDirError(entry.path, "is a hard link (the file has another name elsewhere): refusing to write or read it through this one")


def append_line(path: str | Path, line: str) -> None:
    """Append ``line`` and a newline to the file ``path`` (created if needed), never through a symbolic link."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0), 0o644)
    with os.fdopen(fd, "ab") as f:
        f.write(line.encode() + b"\n")


def safe_torch_load(path: str | Path) -> Any:
    """Load a checkpoint with ``weights_only=True``; a missing, linked, corrupt or pickling file raises a named error.

    A file holding anything but tensors and plain containers (a pickled object, whose loading could
    run code) is refused as untrusted: fdtorchrl never loads it any other way.
    """
    path = Path(path)
    if path.is_symlink():
        raise RunDirError(path, "is a symbolic link: refusing to load a checkpoint through it")
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:  # torch's weights-only unpickler met more than tensors and plain containers
        found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(err))
        opcode = re.search(r"Unsupported operand \w+", str(err))
        what = f"holds a pickled object ({cut(found.group(1), 120)}), not only tensors" if found else f"is not a plain-tensor checkpoint ({opcode.group(0) if opcode else 'pickle data'})"
        raise RunDirError(path, f"checkpoint could not be loaded: it {what}; the file is not trusted and will not be loaded") from None
    except Exception as err:
        first = next((ln.strip() for ln in str(err).splitlines() if ln.strip()), type(err).__name__).split(". ")[0]
        reason = "" if "weights_only" in first else f": {first[:200]}"
        raise RunDirError(path, f"checkpoint could not be loaded (corrupt, truncated or not a safe checkpoint){reason}") from None


def read_json(path: str | Path) -> Any:
    """Parse the JSON file at ``path``; a missing, non-UTF-8 or malformed file raises :class:`RunDirError`."""
    path = Path(path)
    if not path.is_file() or path.is_symlink():
        raise RunDirError(path, "missing (or not a regular file)")
    if path.stat().st_size > JSON_MAX_BYTES:
        raise RunDirError(path, f"is {path.stat().st_size} bytes, more than the {JSON_MAX_BYTES} a JSON file of fdtorchrl's may hold")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise RunDirError(path, f"not UTF-8 text (byte {data[err.start]:#04x} at offset {err.start}); the file is damaged") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise RunDirError(path, f"not valid JSON ({err.msg} at line {err.lineno} column {err.colno}); the file is damaged or truncated") from None
    except RecursionError:
        raise RunDirError(path, "nests its JSON too deeply to be read; the file is damaged or hostile") from None
    except ValueError as err:  # e.g. an integer of more than 4300 digits
        raise RunDirError(path, f"not valid JSON ({str(err)[:120]})") from None


def dataclass_problem(cls: type, value: Any, where: str, *, partial: bool = False) -> str | None:
    """What is wrong with ``value`` as the JSON of dataclass ``cls`` (``partial``: overrides of some fields), or ``None``."""
    if not isinstance(value, dict):
        return f"{where.rstrip('.') or 'the file'} should be a JSON object of {cls.__name__}'s fields, got {type(value).__name__}"
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    missing, extra = [n for n in names if n not in value and not partial], sorted(set(value) - set(names))
    if missing:
        return f"missing key(s) {[where + n for n in missing]} of {cls.__name__}"
    if extra:
        return f"unexpected key(s) {cut([where + n for n in extra], 200)}; {cls.__name__} has no such field"
    for name in (n for n in names if n in value):
        problem = _type_problem(hints[name], value[name], f"{where}{name}")
        if problem:
            return problem
    return None


def _type_problem(hint: Any, value: Any, where: str) -> str | None:
    """``None`` when the JSON ``value`` fits the annotation ``hint``, else what is wrong."""
    if dataclasses.is_dataclass(hint):
        return dataclass_problem(hint, value, where + ".")
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if any(_type_problem(a, value, where) is None for a in args):
            return None
        return f"key {where!r} is {cut(value)} ({_json_type(value)}), expected {_hint_name(hint)}"
    ok = {
        type(None): value is None,
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        str: isinstance(value, str),
        typing.Any: True,
    }.get(hint)
    if ok is None and origin is tuple and len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]
        ok = isinstance(value, list) and all(_type_problem(args[0], v, where) is None for v in value)
    elif ok is None and origin is tuple:
        ok = isinstance(value, list) and len(value) == len(args) and all(_type_problem(a, v, where) is None for a, v in zip(args, value))
    elif ok is None and origin is dict:
        ok = isinstance(value, dict)
    elif ok is None and origin is list:
        ok = isinstance(value, list)
    if ok is None:
        raise TypeError(f"dataclass_problem cannot check the annotation {hint!r} of {where!r}")
    return None if ok else f"key {where!r} is {cut(value)} ({_json_type(value)}), expected {_hint_name(hint)}"


def _hint_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) if typing.get_origin(hint) is None else str(hint).replace("typing.", "")


def _json_type(value: Any) -> str:
    return {dict: "object", list: "array", str: "string", bool: "boolean", int: "number", float: "number", type(None): "null"}.get(type(value), type(value).__name__)


class RunLock:
    """An exclusive OS lock on a run directory (``fcntl.flock`` on ``<run_dir>/session.lock``), holding the pid.

    One process at a time holds it; another gets :class:`RunDirError` naming the holder's pid. The kernel
    drops the lock when its process dies however it dies (``kill -9`` included), so a lock file left by a
    killed process is simply taken over. The file is never deleted (deleting a lock file races with a
    process that has just opened it); it is emptied on :meth:`release`.

    Args:
        run_dir: the directory to lock (created if needed).

    Examples:
        >>> import tempfile
        >>> with RunLock(tempfile.mkdtemp()) as lock:
        ...     lock.held
        True
    """

    FILE = "session.lock"

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / self.FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunLock:
        """Take the lock or raise :class:`RunDirError` naming the process that holds it."""
        import fcntl

        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0), 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise RunDirError(self.path, f"the run directory is in use by process {holder}; wait for it to finish or stop it") from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Empty the file and drop the lock (a no-op when not held)."""
        import fcntl

        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
