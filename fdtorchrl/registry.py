"""Registries: every kind of extension by name, one pattern, and the plugins that add to them.

Algorithms, noise-policy losses, inverters, base-policy families, operators, gates and envs are each
a :class:`Registry`, and each is extended the same way, with its ``register`` decorator::

    from fdtorchrl.algorithms import ALGORITHMS
    from fdtorchrl.objectives import LOSSES

    @LOSSES.register("my_loss")
    class MyLoss(FlowDAggerLoss): ...

    @ALGORITHMS.register("mine", config=MyConfig)
    def build_mine(config, base, *, obs_dim, storage_dir=None): ...

A *plugin* is a module that registers entries when it is imported. The shipped CLIs and recipes
import every module named by the Python entry-point group ``fdtorchrl.plugins`` (a package declares
``[project.entry-points."fdtorchrl.plugins"] my_plugin = "my_package.plugin"``) and each module
named by ``--plugin module.path``, before they read their other flags, so a user's algorithm, loss,
inverter, family, operator, gate or env is a choice of theirs like a built-in one. A session records
the plugins it was started with and imports them again when it is resumed.

This module is on the ground floor: it imports nothing of the package (``docs/architecture.md``).
Each registry lives beside what it registers; a lookup of an unknown name is one line naming the
closest known names and how to add one.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Generic, TypeVar

T = TypeVar("T")

#: the entry-point group whose modules are imported as plugins (:func:`load_plugins`).
PLUGIN_GROUP = "fdtorchrl.plugins"

_loaded: set[str] = set()
_entry_points_loaded = False


class UnknownName(KeyError, ValueError):
    """A name no registry entry has; its message is one line (``str`` of a plain ``KeyError`` adds quotes)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class Registry(Mapping[str, T], Generic[T]):
    """Entries of one kind by name: a read-only mapping, added to with :meth:`register`.

    An entry is registered as an object, or as a ``"module:attribute"`` string imported at its
    first lookup (an entry whose optional dependency may be missing: the LeRobot adapters).
    Registering a name twice is an error, unless it is the same object again (a module imported
    twice, e.g. a script run as ``__main__`` and imported by a worker).

    Args:
        kind: what an entry is, in words (``"algorithm"``, ``"loss"``): the error messages say it.
        check: called with each new entry (the object, once resolved); raises ``TypeError`` on a wrong one.
        entry: what is stored for a registered object: ``entry(obj, **meta)`` (default: ``obj`` itself),
            e.g. an algorithm's builder with its config class. The decorator still returns ``obj``.
        name: the registry's Python name, for the error messages (default: ``kind`` in capitals, plural).

    Examples:
        >>> GREETINGS = Registry("greeting")
        >>> @GREETINGS.register("hello")
        ... def hello(name):
        ...     return f"hello {name}"
        >>> GREETINGS["hello"]("you"), "hello" in GREETINGS, list(GREETINGS)
        ('hello you', True, ['hello'])
        >>> GREETINGS["helo"]
        Traceback (most recent call last):
        ...
        fdtorchrl.registry.UnknownName: unknown greeting 'helo'; did you mean 'hello'? known: ['hello'] (add one with @GREETINGS.register, or load a plugin with --plugin module.path)
    """

    def __init__(self, kind: str, *, check: Callable[[str, Any], None] | None = None, entry: Callable[..., Any] | None = None, name: str | None = None):
        self.kind, self._check, self._entry, self.name = kind, check, entry, name
        self._entries: dict[str, Any] = {}
        self._raw: dict[str, Any] = {}  # what was registered, before ``entry``
        self._meta: dict[str, dict[str, Any]] = {}

    def register(self, name: str, obj: Any = None, **meta: Any) -> Any:
        """Register ``obj`` as ``name`` (with ``meta``, read back by :meth:`meta`); without ``obj``, a decorator that does.

        Returns ``obj`` (or the decorator), so it stacks with other decorators.
        """
        if not isinstance(name, str) or not name:
            raise TypeError(f"a {self.kind} is registered under a non-empty string name, got {name!r}")

        def add(value: Any) -> Any:
            old = self._raw.get(name)
            if old is not None and not _same(old, value):
                raise ValueError(f"{self.kind} {name!r} is already registered (by {_describe(old)}); pick another name or unregister it first")
            if self._check is not None and not isinstance(value, str):
                self._check(name, value)
            self._raw[name], self._meta[name] = value, dict(meta)
            self._entries[name] = value if isinstance(value, str) or self._entry is None else self._entry(value, **meta)
            return value

        return add if obj is None else add(obj)

    def unregister(self, name: str) -> None:
        """Remove ``name`` (a test's or a notebook's temporary entry)."""
        for d in (self._entries, self._raw, self._meta):
            d.pop(name, None)

    def meta(self, name: str) -> dict[str, Any]:
        """What ``name`` was registered with, besides the object (e.g. an algorithm's ``config``)."""
        self[name]
        return self._meta[name]

    def __getitem__(self, name: str) -> T:
        load_plugins()
        if name not in self._entries:
            raise UnknownName(self.unknown(name))
        value = self._entries[name]
        if isinstance(value, str):  # "module:attribute", imported now
            module, _, attr = value.partition(":")
            try:
                value = getattr(importlib.import_module(module), attr)
            except ImportError as err:
                raise ImportError(f"{self.kind} {name!r} needs {module} to import, which failed: {err}") from err
            if self._check is not None:
                self._check(name, value)
            self._entries[name] = value if self._entry is None else self._entry(value, **self._meta[name])
        return self._entries[name]

    def __iter__(self) -> Iterator[str]:
        load_plugins()
        return iter(list(self._entries))

    def __len__(self) -> int:
        load_plugins()
        return len(self._entries)

    def __contains__(self, name: object) -> bool:
        load_plugins()
        return name in self._entries

    def unknown(self, name: Any) -> str:
        """The one-line error for an unknown ``name``: the closest known names and how to add one."""
        import difflib

        known = sorted(self._entries)
        close = difflib.get_close_matches(str(name), known, n=3, cutoff=0.6)
        hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
        listing = known if len(known) <= 12 else f"{len(known)} names, e.g. {known[:6]}"
        how = f"@{self.name or self.kind.upper() + 'S'}.register"
        return f"unknown {self.kind} {str(name)[:80]!r}; {hint}known: {listing} (add one with {how}, or load a plugin with --plugin module.path)"

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {sorted(self._entries)})"


def _same(old: Any, new: Any) -> bool:
    if old is new or old == new:
        return True
    # the same definition imported twice (a plugin run as a script and imported by name)
    return getattr(old, "__qualname__", None) == getattr(new, "__qualname__", 0) and getattr(old, "__module__", None) in ("__main__", getattr(new, "__module__", None))


def _describe(value: Any) -> str:
    if isinstance(value, str):
        return value
    return f"{getattr(value, '__module__', '?')}.{getattr(value, '__qualname__', repr(value))}"


def load_plugins(modules: tuple[str, ...] | list[str] = ()) -> list[str]:
    """Import the plugin modules: those of the ``fdtorchrl.plugins`` entry points (once), and ``modules``.

    Every registry calls this before a lookup, so installed plugins are seen everywhere; the CLIs
    pass ``--plugin`` modules. A plugin that fails to import is one error line naming it.

    Returns:
        The plugin modules imported so far, in order.
    """
    global _entry_points_loaded
    if not _entry_points_loaded:
        _entry_points_loaded = True  # first, so a plugin's own lookups do not recurse
        for ep in importlib.metadata.entry_points(group=PLUGIN_GROUP):
            _import_plugin(ep.value.partition(":")[0], f"entry point {ep.name!r} of group {PLUGIN_GROUP!r}")
    for module in modules:
        _import_plugin(module, "--plugin")
    return sorted(_loaded)


def _import_plugin(module: str, origin: str) -> None:
    if module in _loaded:
        return
    if not isinstance(module, str) or not module.replace(".", "").replace("_", "").isalnum():
        raise ValueError(f"a plugin is a module path like 'my_package.plugin', got {str(module)[:80]!r} ({origin})")
    try:
        importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"plugin {module!r} ({origin}) does not import: {err}") from err
    _loaded.add(module)
