"""One registry of algorithms: each is a config dataclass plus a builder returning an :class:`Adapter`.

The adaptation loop only talks to an :class:`Adapter`, so it never branches
on the algorithm's name. Add an algorithm with ``ALGORITHMS.register``::

    @dataclass
    class MyConfig:
        lr: float = 1e-3

    @ALGORITHMS.register("mine", config=MyConfig)
    def build_mine(config: MyConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir=None) -> Adapter:
        ...

An adapter is resumable when :meth:`Adapter.stateful` names what it trains
and draws from, and :attr:`Adapter.counters` its counters: the session saves
:meth:`Adapter.state_dict` after every episode.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import reduce
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import ReplayBuffer

from fdtorchrl.bounds import ActionBounds
from fdtorchrl.checkpoints import cut, mapping, state_problem, tensor
from fdtorchrl.data.storage import buffer_state, load_buffer_state
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.registry import Registry

COLLECTS = ("intervention", "autonomous", "demonstration")


def make_adam(params, lr: float) -> torch.optim.Adam:
    """The adapters' optimiser: Adam with its fused kernel (one kernel per step for all parameters
    instead of a loop over them), 20% off a default noise-policy update on one CPU thread
    (``benchmarks/results/loop_profile_sampling.md``), the same update rule."""
    return torch.optim.Adam(params, lr=lr, fused=True)


class Adapter(ABC):
    """What an algorithm builder returns: what acts, what is stored, what is optimised, how it updates.

    Attributes:
        actor: chunk policy (writes ``"action_chunk"`` and ``"noise"``) deployed during
            adaptation and evaluation.
        trained_part: what collector workers must receive after an update (see the class attribute).
        collects: how adaptation rollouts are collected, one of :data:`COLLECTS`:
            ``"intervention"`` (the actor with the operator gated in, DAgger-style),
            ``"autonomous"`` (the actor alone, e.g. RL or no adaptation), or
            ``"demonstration"`` (the operator alone, e.g. offline-demo fine-tuning).
    """

    actor: TensorDictModuleBase
    collects: str = "intervention"
    #: the submodule of :attr:`actor` that training changes, as a dotted path inside it (``""``:
    #: the whole actor, ``None``: nothing). Collector workers receive its weights after every
    #: update (TorchRL weight sync), so a small noise policy travels instead of the whole base.
    trained_part: str | None = ""
    #: where the adapter's networks run and its batches are trained (:meth:`to`); data stays on the CPU.
    device: torch.device = torch.device("cpu")
    #: the env's action bounds (:class:`~fdtorchrl.bounds.ActionBounds`, from its action spec): :func:`build`
    #: sets them from its ``bounds`` (the session passes its env's), before any data is observed; ``None``: not known.
    bounds: ActionBounds | None = None

    def to(self, device: torch.device | str) -> Adapter:
        """Move every network the adapter holds (the actor with its base, the trained modules, the losses) to ``device``.

        Parameters move in place, so optimisers keep their references; replay buffers and
        generators stay on the CPU (:mod:`fdtorchrl.devices`).
        """
        self.device = torch.device(device)
        for value in vars(self).values():
            if isinstance(value, torch.nn.Module):
                value.to(self.device)
        return self

    @abstractmethod
    def observe(self, rollout: TensorDictBase) -> dict[str, float]:
        """Store what the algorithm learns from one collected rollout ``[B, T]``; returns counters."""

    def check_room(self, rows: int) -> None:  # noqa: B027 - an optional hook, not abstract: most algorithms have no such buffer
        """Raise :class:`~fdtorchrl.data.storage.BufferFull` before an episode of at most ``rows`` items that
        a buffer which must not overwrite could not keep whole (the session checks before each episode, so a
        person's corrections are never collected only to be refused). Default: nothing to check."""

    @abstractmethod
    def update(self, episodes: int = 1) -> dict[str, float]:
        """Run this round's optimiser steps, those of ``episodes`` episodes (the session's ``update_every``
        passes the episodes collected since the last update); returns metrics (``"updates"``: steps taken)."""

    #: the session totals this algorithm's summary reports (:func:`~fdtorchrl.experiment.format_summary`
    #: shows a row only when it reports all of the row's totals): e.g. ``"intervened_episodes"`` and
    #: ``"intervened_steps"`` where an operator takes over, ``"kept"`` and ``"dropped"`` where corrections are inverted.
    reports: tuple[str, ...] = ("updates",)
    #: whether the untrained :attr:`actor` deploys the base as it is (N(0, I) noise, no correction). One that
    #: does not (DSRL's tanh-bounded actor) is also evaluated before its first update, as its own starting
    #: point: the session reports its gain over the frozen base and over that starting point.
    starts_from_base: bool = True

    #: attribute paths of int counters restored on resume (e.g. ``"num_updates"``, ``"inversion.num_dropped"``).
    counters: tuple[str, ...] = ()

    def checkpoints(self) -> dict[str, dict]:
        """What to save after a run, by file stem: dicts of plain types and tensors."""
        return {}

    def stateful(self) -> dict[str, Any]:
        """What a resumed session must restore, by name: modules, optimisers, generators, replay buffers.

        Anything with ``state_dict`` / ``load_state_dict`` (modules, optimisers, TorchRL
        replay buffers, :class:`~fdtorchrl.data.buffers.DualReplayBuffer`) and
        :class:`torch.Generator` objects. The frozen base is never listed.
        """
        return {}

    def state_dict(self) -> dict[str, Any]:
        """Everything :meth:`stateful` and :attr:`counters` name, as plain types and tensors."""
        out: dict[str, Any] = {"counters": {c: _getattr(self, c) for c in self.counters}, "objects": {}}
        for name, obj in self.stateful().items():
            if isinstance(obj, torch.Generator):
                out["objects"][name] = obj.get_state()
            elif isinstance(obj, ReplayBuffer):
                out["objects"][name] = buffer_state(obj)
            else:
                out["objects"][name] = obj.state_dict()
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` into an adapter built with the same config and base.

        A state that does not fit (other objects or counters, a module's missing or unexpected keys,
        a tensor of another shape or dtype, a generator's or optimiser's state of another form) raises
        one-line :class:`ValueError` before anything is restored.
        """
        objects = self.stateful()
        if not isinstance(state, dict) or not isinstance(state.get("objects"), dict) or not isinstance(state.get("counters"), dict):
            raise ValueError(f"the adapter's state should be a dict of 'objects' and 'counters', got {cut(state)}")
        if set(objects) != set(state["objects"]):
            raise ValueError(f"the checkpoint holds state for {sorted(state['objects'], key=repr)}, but this {type(self).__name__} has {sorted(objects)}")
        if not set(state["counters"]) <= set(self.counters):  # fewer: a checkpoint from before a counter was added
            raise ValueError(f"the checkpoint holds counters {cut(sorted(state['counters'], key=repr))}, but this {type(self).__name__} has {sorted(self.counters)}")
        problem = next((p for name, obj in objects.items() for p in [_fit_problem(obj, state["objects"][name], f"the adapter's {name!r}")] if p), None)
        if problem:
            raise ValueError(problem)
        for name, obj in objects.items():
            if isinstance(obj, torch.Generator):
                obj.set_state(state["objects"][name])
            elif isinstance(obj, ReplayBuffer):
                load_buffer_state(obj, state["objects"][name])
            else:
                obj.load_state_dict(state["objects"][name])
        for c, v in state["counters"].items():
            head, _, leaf = c.rpartition(".")
            setattr(_getattr(self, head) if head else self, leaf, v)


def _fit_problem(obj: Any, saved: Any, where: str) -> str | None:
    """What keeps ``saved`` from restoring into ``obj`` (a module, an optimiser, a generator), or ``None``; buffers are checked on load."""
    if isinstance(obj, torch.Generator):
        return tensor(torch.uint8, tuple(obj.get_state().shape))(saved, f"{where} generator state")
    if isinstance(obj, torch.nn.Module):  # its keys, shapes and dtypes, and finite weights (a module that went NaN is not resumed)
        return state_problem(obj.state_dict(), saved, where) or mapping(tensor(finite=True))(saved, where)
    if isinstance(obj, torch.optim.Optimizer):
        params = [p for group in obj.param_groups for p in group["params"]]
        groups = saved.get("param_groups") if isinstance(saved, dict) else None
        if (
            not isinstance(groups, list)
            or not isinstance(saved.get("state"), dict)
            or [len(g.get("params", ())) if isinstance(g, dict) else -1 for g in groups] != [len(g["params"]) for g in obj.param_groups]
        ):
            return f"{where} is not the state of this optimiser (its groups of {[len(g['params']) for g in obj.param_groups]} parameters)"
        for i, slots in saved["state"].items():
            if not isinstance(i, int) or not 0 <= i < len(params) or not isinstance(slots, dict):
                return f"{where} holds state for parameter {cut(i)}, of {len(params)}"
            bad = next((k for k, v in slots.items() if isinstance(v, torch.Tensor) and v.dim() and v.shape != params[i].shape), None)
            if bad is not None:
                return f"{where}[{i}][{bad!r}] is {cut(slots[bad])}, the parameter has shape {list(params[i].shape)}"
    return None


def _getattr(obj: Any, path: str) -> Any:
    return reduce(getattr, path.split("."), obj)


Builder = Callable[..., Adapter]


@dataclass
class _Entry:
    config_cls: type
    builder: Builder
    requires: dict[str, str]


def _algorithm(builder: Builder, *, config: type, requires: dict[str, str] | None = None) -> _Entry:
    if not isinstance(config, type):
        raise TypeError(f"an algorithm is registered with its config dataclass, got config={config!r}")
    return _Entry(config, builder, dict(requires or {}))


#: algorithms by name: ``@ALGORITHMS.register(name, config=ConfigClass, requires={...})`` on the builder.
ALGORITHMS: Registry[_Entry] = Registry("algorithm", entry=_algorithm, name="ALGORITHMS")


def register(name: str, config_cls: type, *, requires: dict[str, str] | None = None) -> Callable[[Builder], Builder]:
    """Decorator: register ``builder(config, base, *, obs_dim, storage_dir) -> Adapter`` under ``name``
    (the same as ``@ALGORITHMS.register(name, config=config_cls, requires=requires)``).

    ``storage_dir`` (``None``: in memory) is where the adapter keeps its replay buffers on disk.
    ``requires`` names what the algorithm uses of the base beyond the
    :class:`~fdtorchrl.policies.base.GenerativePolicy` contract's abstract methods, each with what
    for (e.g. ``{"training_loss": "the loss it fine-tunes with"}``): :func:`check_base` checks them
    when a session is created, before anything is written.
    """
    return ALGORITHMS.register(name, config=config_cls, requires=requires)


def check_base(name: str, base: GenerativePolicy) -> None:
    """Raise one-line ``TypeError`` when ``base`` lacks what algorithm ``name`` uses of it (its ``requires``).

    A method :class:`~fdtorchrl.policies.base.GenerativePolicy` only declares (``training_loss``) must be
    defined by the base's class (``None`` there removes an inherited one); any other name must be an
    attribute of the base that is not ``None``.
    """
    for member, purpose in _entry(name).requires.items():
        declared = getattr(GenerativePolicy, member, None)
        own = getattr(type(base), member, None) if declared is not None else getattr(base, member, None)
        if own is None or own is declared:
            raise TypeError(f"algorithm {name!r} needs the base's {member!r} ({purpose}); {type(base).__name__} does not define it")


def vector_only(name: str, obs_dim: int | None, base: GenerativePolicy) -> int:
    """``obs_dim``, or one ``ValueError`` for an algorithm whose networks read a vector when the observation is a dict."""
    if obs_dim is None:
        from fdtorchrl.observations import describe

        raise ValueError(f"{name} reads a vector observation, but this one is a dict {describe(base.observation_spec)}; with cameras use flowdagger, sft, lora_dagger or frozen")
    return obs_dim


def _entry(name: str) -> _Entry:
    return ALGORITHMS[name]


def settings_of(name: str) -> set[str]:
    """The field names of algorithm ``name``'s config dataclass."""
    return {f.name for f in fields(_entry(name).config_cls)}


def owners_of(setting: str) -> list[str]:
    """The registered algorithms, by name, whose config has a field ``setting``."""
    return sorted(n for n in ALGORITHMS if setting in settings_of(n))


def make_config(name: str, **overrides) -> Any:
    """The config dataclass of algorithm ``name`` with ``overrides`` applied (unknown fields raise)."""
    cls = _entry(name).config_cls
    known = {f.name for f in fields(cls)}
    unknown = set(overrides) - known
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {sorted(unknown)}; fields: {sorted(known)}")
    return cls(**overrides)


def build(name: str, base: GenerativePolicy, *, obs_dim: int, config: Any | None = None, storage_dir: str | Path | None = None, bounds: ActionBounds | None = None) -> Adapter:
    """Build algorithm ``name`` around the frozen ``base`` (``config`` defaults to its dataclass defaults).

    With ``storage_dir`` the adapter's replay buffers live on disk under it (memory-mapped).
    ``bounds`` (the env's action bounds, of the base's action size) become :attr:`Adapter.bounds`.
    """
    if bounds is not None and bounds.dim != base.action_shape[1]:
        raise ValueError(f"the action bounds have {bounds.dim} dims ({bounds}), but the base's actions have {base.action_shape[1]}")
    entry = _entry(name)
    check_base(name, base)
    config = entry.config_cls() if config is None else config
    if not isinstance(config, entry.config_cls):
        raise TypeError(f"algorithm {name!r} expects a {entry.config_cls.__name__}, got {type(config).__name__}")
    adapter = entry.builder(config, base, obs_dim=obs_dim, storage_dir=None if storage_dir is None else Path(storage_dir))
    if adapter.collects not in COLLECTS:
        raise ValueError(f"algorithm {name!r} collects {adapter.collects!r}; expected one of {COLLECTS}")
    if bounds is not None:
        adapter.bounds = bounds
    return adapter
