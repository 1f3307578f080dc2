"""Command-line overrides for config dataclasses: ``--episodes 20 --base.num_demos 5 --algo.lr 3e-4``."""
from __future__ import annotations

import dataclasses
import typing
from typing import Any


def _convert(text: str, annotation: Any, name: str) -> Any:
    origin = typing.get_origin(annotation)
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if origin is typing.Union or (origin is not None and type(None) in typing.get_args(annotation)):
        if text.lower() == "none":
            return None
        return _convert(text, args[0], name)
    if annotation is bool:
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"--{name} expects true/false, got {text!r}")
    if origin is tuple:
        return tuple(_literal(part) for part in text.split(","))
    if annotation in (int, float, str):
        try:
            return annotation(text)
        except ValueError:
            raise ValueError(f"--{name} expects {annotation.__name__}, got {text!r}") from None
    return _literal(text)


def _literal(text: str) -> Any:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def apply_overrides(config: Any, argv: list[str]) -> Any:
    """Return ``config`` with ``--field value`` pairs applied; nested dataclasses and dicts via dots."""
    if len(argv) % 2:
        raise ValueError(f"overrides come in '--name value' pairs, got {argv}")
    for flag, text in zip(argv[::2], argv[1::2]):
        if not flag.startswith("--"):
            raise ValueError(f"expected an option like --episodes, got {flag!r}")
        config = _set(config, flag[2:].replace("-", "_").split("."), text, flag[2:])
    return config


def _set(obj: Any, path: list[str], text: str, full: str) -> Any:
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        value = _set(obj.get(head, {}), rest, text, full) if rest else _literal(text)
        return {**obj, head: value}
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj)]
    if head not in names:
        raise ValueError(f"unknown option --{full}: {type(obj).__name__} has fields {names}")
    value = _set(getattr(obj, head), rest, text, full) if rest else _convert(text, hints[head], full)
    return dataclasses.replace(obj, **{head: value})
