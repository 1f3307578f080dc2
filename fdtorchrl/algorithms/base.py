"""One registry of algorithms: each is a config dataclass plus a builder returning an :class:`Adapter`.

The adaptation loop only talks to an :class:`Adapter`, so it never branches
on the algorithm's name. Add an algorithm with :func:`register`::

    @dataclass
    class MyConfig:
        lr: float = 1e-3

    @register("mine", MyConfig)
    def build_mine(config: MyConfig, base: GenerativePolicy, *, obs_dim: int) -> Adapter:
        ...
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from typing import Any, Callable

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from fdtorchrl.policies.base import GenerativePolicy


COLLECTS = ("intervention", "autonomous", "demonstration")


class Adapter(ABC):
    """What an algorithm builder returns: what acts, what is stored, what is optimised, how it updates.

    Attributes:
        actor: chunk policy (writes ``"action_chunk"`` and ``"noise"``) deployed during
            adaptation and evaluation.
        collects: how adaptation rollouts are collected, one of :data:`COLLECTS`:
            ``"intervention"`` (the actor with the operator gated in, DAgger-style),
            ``"autonomous"`` (the actor alone, e.g. RL or no adaptation), or
            ``"demonstration"`` (the operator alone, e.g. offline-demo fine-tuning).
    """

    actor: TensorDictModuleBase
    collects: str = "intervention"

    @abstractmethod
    def observe(self, rollout: TensorDictBase) -> dict[str, float]:
        """Store what the algorithm learns from one collected rollout ``[B, T]``; returns counters."""

    @abstractmethod
    def update(self) -> dict[str, float]:
        """Run this round's optimiser steps; returns metrics (``"updates"``: steps taken)."""

    def checkpoints(self) -> dict[str, dict]:
        """What to save after a run, by file stem: dicts of plain types and tensors."""
        return {}


Builder = Callable[..., Adapter]


@dataclass
class _Entry:
    config_cls: type
    builder: Builder


ALGORITHMS: dict[str, _Entry] = {}


def register(name: str, config_cls: type) -> Callable[[Builder], Builder]:
    """Decorator: register ``builder(config, base, *, obs_dim) -> Adapter`` under ``name``."""

    def deco(builder: Builder) -> Builder:
        if name in ALGORITHMS:
            raise ValueError(f"algorithm {name!r} is already registered")
        ALGORITHMS[name] = _Entry(config_cls, builder)
        return builder

    return deco


def _entry(name: str) -> _Entry:
    if name not in ALGORITHMS:
        raise KeyError(f"unknown algorithm {name!r}; known algorithms: {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]


def make_config(name: str, **overrides) -> Any:
    """The config dataclass of algorithm ``name`` with ``overrides`` applied (unknown fields raise)."""
    cls = _entry(name).config_cls
    known = {f.name for f in fields(cls)}
    unknown = set(overrides) - known
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {sorted(unknown)}; fields: {sorted(known)}")
    return cls(**overrides)


def build(name: str, base: GenerativePolicy, *, obs_dim: int, config: Any | None = None) -> Adapter:
    """Build algorithm ``name`` around the frozen ``base`` (``config`` defaults to its dataclass defaults)."""
    entry = _entry(name)
    config = entry.config_cls() if config is None else config
    if not isinstance(config, entry.config_cls):
        raise TypeError(f"algorithm {name!r} expects a {entry.config_cls.__name__}, got {type(config).__name__}")
    adapter = entry.builder(config, base, obs_dim=obs_dim)
    if adapter.collects not in COLLECTS:
        raise ValueError(f"algorithm {name!r} collects {adapter.collects!r}; expected one of {COLLECTS}")
    return adapter
