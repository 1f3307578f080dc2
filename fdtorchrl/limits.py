"""Range checks of settings, and the one way an error quotes a value a user (or a file) gave.

Every numeric setting of :class:`~fdtorchrl.experiment.ExperimentConfig`,
:class:`~fdtorchrl.pretrain.PretrainConfig` and the algorithms' config dataclasses has a documented
range (:func:`check_ranges`), checked when the config is built: from the command line, from Python
and from a resumed session's untrusted ``config.json`` alike, before anything is written. The upper
limits are far above any setting these small networks and envs use, and low enough that a value
cannot exhaust memory or stall the loop before it is refused.

Examples:
    >>> cut("x" * 1000)[-38:]
    'xxxxxxxxxxxxxxxxx... (1000 characters)'
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class C:
    ...     n: int = 1
    ...     def __post_init__(self):
    ...         check_ranges(self, {"n": (1, 10)})
    >>> C(n=11)
    Traceback (most recent call last):
    ...
    ValueError: C.n must be an integer in [1, 10], got 11
"""

from __future__ import annotations

import difflib
import math
import types
import typing
from typing import Any

#: seeds: the env's and numpy's generators take 32-bit seeds (and the session adds offsets to them)
SEED = (0, 2**31 - 1)
#: batch sizes and replay-buffer capacities, in items
BATCH, CAPACITY = (1, 2**20), (1, 10**7)
#: MLP widths and depths
WIDTH, DEPTH = (1, 2**14), (1, 64)
#: a learning rate: finite, > 0
LR = (0, 10.0, "open")
#: steps of one episode, and a count of episodes, updates or iterations
STEPS, COUNT = (1, 10**5), (0, 10**6)
#: strings: a name (task, algorithm, ...) and a path
NAME_CHARS, PATH_CHARS = 256, 4096


def cut(value: Any, n: int = 80) -> str:
    """``repr(value)``, cut to ``n`` characters with its full length named: an error never echoes megabytes."""
    if isinstance(value, int) and value.bit_length() > 4 * n:  # repr of a huge int is slow, or refused past 4300 digits
        return f"an integer of {value.bit_length()} bits"
    text = repr(value) if not isinstance(value, str) or len(value) < 10 * n else repr(value[: n + 1])
    if len(text) <= n:
        return text
    size = f"{len(value)} characters" if isinstance(value, str) else f"{len(text)} characters of repr"
    return f"{text[:n]}... ({size})"


def closest(name: Any, known: Any, *, listed_by: str | None = None) -> str:
    """What an error about an unknown ``name`` says of the ``known`` names: the closest (``difflib``) and
    how many there are, never a kilobyte of names; all of them when they are few, or when none is
    close and nothing else lists them.

    Args:
        name: the name given.
        known: the names it should have been one of.

    Keyword Args:
        listed_by: what lists every name (e.g. a function), named in the message.

    Examples:
        >>> closest("hammr", ["hammer", "reach"])
        "expected one of ['hammer', 'reach']"
        >>> closest("drawer-clos-v3", [f"t{i}" for i in range(20)] + ["drawer-close-v3", "drawer-open-v3"])
        "did you mean 'drawer-close-v3' or 'drawer-open-v3'? (22 known)"
    """
    known = sorted(known)
    near = difflib.get_close_matches(name, known, n=3) if isinstance(name, str) and len(name) <= NAME_CHARS else []
    if len(known) <= 8 or not (near or listed_by):
        return f"expected one of {known}"
    ask = f"did you mean {' or '.join(', '.join(map(repr, near)).rsplit(', ', 1))}? " if near else ""
    return f"{ask}({len(known)} known{f'; {listed_by} lists them' if listed_by else ''})"


def check_ranges(obj: Any, limits: dict[str, tuple] | None = None) -> None:
    """Raise ``ValueError``, one line naming the field, the (cut) value and its range, for the first field out of it.

    Args:
        obj: a dataclass instance.
        limits: ``{field: (low, high)}``, both inclusive, or ``(low, high, "open")`` for ``low < value <= high``.
            An ``int`` field must hold an ``int``; a ``float`` one a finite number. ``None`` passes
            where the field's annotation allows it. Default: the ``LIMITS`` class attributes of
            ``obj``'s class and its bases, merged (a config dataclass declares its ranges there).
    """
    if limits is None:
        limits = {k: v for cls in reversed(type(obj).__mro__) for k, v in vars(cls).get("LIMITS", {}).items()}
    hints = typing.get_type_hints(type(obj))
    for name, (low, high, *open_) in limits.items():
        value, hint = getattr(obj, name), hints[name]
        args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
        optional, integer = type(None) in args, float not in args
        if value is None and optional:
            continue
        number = isinstance(value, int) if integer else isinstance(value, (int, float)) and (isinstance(value, int) or math.isfinite(value))
        if number and not isinstance(value, bool) and (low < value if open_ else low <= value) and value <= high:
            continue
        kind = "an integer" if integer else "a finite number"
        raise ValueError(f"{type(obj).__name__}.{name} must be {kind} in {'(' if open_ else '['}{low}, {high}]{' or None' if optional else ''}, got {cut(value)}")


def check_lengths(obj: Any, names: tuple[str, ...] = (), *, paths: tuple[str, ...] = ()) -> None:
    """Raise ``ValueError`` for the first string field of ``names`` longer than :data:`NAME_CHARS` (of ``paths``: :data:`PATH_CHARS`)."""
    for limit, fields in ((NAME_CHARS, names), (PATH_CHARS, paths)):
        for name in fields:
            value = getattr(obj, name)
            if isinstance(value, str) and len(value) > limit:
                raise ValueError(f"{type(obj).__name__}.{name} must be at most {limit} characters, got {cut(value)}")
