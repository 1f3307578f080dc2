"""Worker processes: whether one can be spawned from here, and the error a dead one surfaces as.

A process started with ``spawn`` (the evaluation worker, the ``"process"`` backend's
collectors) first imports the caller's ``__main__`` script again. A script that starts a
session at its top level, outside an ``if __name__ == "__main__":`` block, would start a
second session in every worker, which dies on the run lock or spawns workers of its own.
:func:`unguarded_main` finds that case before any worker is started, from the call stack
and the script's syntax tree (the script is parsed, never run).
"""

from __future__ import annotations

import ast
import inspect
import sys
from pathlib import Path

GUARD_HINT = 'put the script\'s top-level code under `if __name__ == "__main__":`'


class WorkerDied(RuntimeError):
    """A worker process ended without its result; one line saying which and what was kept."""


def unguarded_main() -> str | None:
    """The path of the ``__main__`` script when this call runs in its top-level code outside an
    ``if __name__ == "__main__":`` block (a spawned worker would run that code again), else ``None``.

    ``python -c``, an interactive interpreter or a notebook (no script file) return ``None``:
    a spawned worker re-runs nothing of theirs.
    """
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if main is None or path is None or not str(path).endswith(".py"):
        return None
    frame = inspect.currentframe()
    lines = []
    while frame is not None:
        if frame.f_code.co_name == "<module>" and frame.f_globals is vars(main):
            lines.append(frame.f_lineno)
        frame = frame.f_back
    if not lines:
        return None
    try:
        tree = ast.parse(_script_source(str(path)))
    except (OSError, SyntaxError, ValueError):
        return None
    guarded = [range(node.body[0].lineno, (node.body[-1].end_lineno or node.body[-1].lineno) + 1) for node in ast.walk(tree) if isinstance(node, ast.If) and _is_main_test(node.test)]
    return None if all(any(line in span for span in guarded) for line in lines) else str(path)


_SOURCES: dict[str, str] = {}


def _script_source(path: str) -> str:
    """The script's text as first read in this process: the stack's line numbers are those of the code that runs,
    so a script edited while its session goes on is still read as it started."""
    if path not in _SOURCES:
        _SOURCES[path] = Path(path).read_text(encoding="utf-8", errors="replace")
    return _SOURCES[path]


def _is_main_test(test: ast.expr) -> bool:
    """``__name__ == "__main__"`` (either side)."""
    if not (isinstance(test, ast.Compare) and len(test.ops) == 1 and isinstance(test.ops[0], ast.Eq)):
        return False
    sides = [test.left, test.comparators[0]]
    return any(isinstance(s, ast.Name) and s.id == "__name__" for s in sides) and any(isinstance(s, ast.Constant) and s.value == "__main__" for s in sides)
