"""Explicit randomness: the :class:`torch.Generator` objects a component declares it draws from.

A component with generators of its own (an operator, a gate, a base, a noise source) declares
them with a ``generators()`` method (:class:`HasGenerators`). The session reseeds exactly those
in each collector worker after the first, and an evaluation puts back those of the policy it
evaluates; nothing searches a component's attributes for generators it did not declare. Like
:meth:`torch.nn.Module.parameters`, a module that defines no ``generators()`` has those of its
submodules; any other object has none (draws from torch's global generator are covered apart).
"""

from __future__ import annotations

import inspect
import warnings
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn


@runtime_checkable
class HasGenerators(Protocol):
    """A component that draws from generators of its own and declares them.

    ``generators()`` returns every :class:`torch.Generator` the component draws from, its parts'
    included, in a fixed order (the session reseeds the ``i``-th one from ``seed + 7919 * i``).
    """

    def generators(self) -> list[torch.Generator]:
        """The generators this component draws from."""
        ...


def generators(*components: Any) -> list[torch.Generator]:
    """The generators ``components`` declare, in order, each once.

    A component is a generator itself, an object with ``generators()``, a module (its
    submodules' generators) or anything else (none: ``None``, an operator drawing from torch's
    global generator).

    Raises:
        TypeError: a ``generators()`` method returned something other than generators.
    """
    found: dict[int, torch.Generator] = {}
    for component in components:
        for g in _declared(component):
            found.setdefault(id(g), g)
    return list(found.values())


def reseed(obj: Any, seed: int) -> int:
    """Reseed the generators ``obj`` declares (a component, or a list or tuple of them: all theirs, in order; the ``i``-th
    from ``seed + 7919 * i``); returns how many."""
    found = generators(*obj) if isinstance(obj, (list, tuple)) else generators(obj)
    for i, g in enumerate(found):
        g.manual_seed(seed + 7919 * i)
    return len(found)


def _declared(component: Any) -> list[torch.Generator]:
    if isinstance(component, torch.Generator):  # a generator declares itself
        return [component]
    method = getattr(component, "generators", None)
    if inspect.ismethod(method) and not isinstance(component, type):  # not a submodule named "generators"
        gens = list(method())
        bad = next((g for g in gens if not isinstance(g, torch.Generator)), None)
        if bad is not None:
            raise TypeError(f"{type(component).__name__}.generators() returned a {type(bad).__name__}, expected only torch.Generator objects")
        return gens
    if isinstance(component, nn.Module):
        return [g for child in component.children() for g in _declared(child)]
    return []


def undeclared_generators(component: Any) -> list[str]:
    """``"Type.attribute"`` for each generator ``component`` holds but does not declare.

    A shallow check: the component's own attributes (a generator there, or in a list, tuple or
    dict there) and, for a module, each submodule's, against what :func:`generators` finds.
    """
    if component is None:
        return []
    declared = {id(g) for g in generators(component)}
    parts = list(component.named_modules()) if isinstance(component, nn.Module) else [("", component)]
    found = []
    for path, part in parts:
        for name, value in getattr(part, "__dict__", {}).items():
            values = value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) else (value,)
            if any(isinstance(v, torch.Generator) and id(v) not in declared for v in values):
                found.append(".".join(p for p in (type(component).__name__, path, name) if p))
    return found


def warn_undeclared(*components: Any) -> None:
    """Warn, one line each, of the generators ``components`` hold without declaring them (:func:`undeclared_generators`)."""
    for component in components:
        for where in undeclared_generators(component):
            warnings.warn(
                f"{where} is a torch.Generator that {type(component).__name__}.generators() does not return: the session neither "
                "reseeds it per worker nor restores it around evaluations (return it from generators())",
                UserWarning,
                stacklevel=2,
            )
