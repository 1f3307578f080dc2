"""Teleoperation: a person drives the robot from a device stream, with takeover, hand-back and a deadman rule.

A device pushes :class:`DeviceEvent` objects (a command, a takeover or
hand-back signal, or both) into a :class:`DeviceStream`;
:class:`TeleopOperator` reads them every control step and is operator and gate
at once: it takes control when the person signals takeover, hands it back when
they signal hand-back, and applies the deadman rule when no input arrives for
``deadman_s`` seconds (hand back, or pause: keep control and command zero
motion). Malformed events are dropped whole and counted, and the last good
command stays in force: anything but a :class:`DeviceEvent`, a command that is
not a sequence (or tensor / array) of ``action_dim`` numbers, finite in float32
and within the env's action bounds (a generator, a string, a NaN, a bool, a 4,000-digit
integer, a nested list), a ``takeover`` that is not a bool or ``None``. No event
raises out of the poll: one that fails in any other way is dropped and counted too.

:class:`KeyboardDevice` feeds it from a keyboard through ``pynput``
(``pip install pynput``); tests drive :class:`QueueDevice` with synthetic events. :func:`keymap` is
the keyboard's mapping onto an action of any size and bounds (the console's page uses it too): a key
moves its dim a fraction ``speed`` of the way from rest to that dim's bound.
"""

from __future__ import annotations

import logging
import numbers
import queue
import reprlib
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from fdtorchrl.bounds import ActionBounds
from fdtorchrl.operators.base import Gate, Operator

log = logging.getLogger(__name__)


class _Short(reprlib.Repr):
    """``repr`` cut to a few elements, levels and characters; a huge integer by its size (its digits are never built)."""

    def __init__(self):
        super().__init__()
        self.maxlevel, self.maxlist, self.maxtuple, self.maxdict, self.maxstring, self.maxother = 2, 6, 6, 4, 40, 40

    def repr_int(self, x, level):
        return repr(x) if x.bit_length() <= 64 else f"<a {x.bit_length()}-bit integer>"


def short_repr(value, limit: int = 80) -> str:
    """``repr(value)`` cut to about ``limit`` characters, cheap for any size of value (for messages that echo input)."""
    try:
        text = _Short().repr(value)
    except Exception:  # noqa: BLE001 - a value whose repr fails is named by its type
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class DeviceEvent:
    """One reading of the device: ``action`` (the command, or ``None``) and/or ``takeover`` (True / False / ``None``)."""

    action: Sequence[float] | None = None
    takeover: bool | None = None


class DeviceStream(ABC):
    """A source of device events; :meth:`poll` returns those that arrived since the last call."""

    @abstractmethod
    def poll(self) -> list[DeviceEvent]:
        """The events since the last poll, oldest first (never blocks)."""

    def set_bounds(self, bounds: ActionBounds) -> None:  # noqa: B027 - an optional hook: most devices send commands as they are
        """The env's action bounds, from :meth:`TeleopOperator.set_bounds` (a device that maps input onto the action overrides it)."""


class QueueDevice(DeviceStream):
    """A thread-safe event queue: a device thread (or a test) calls :meth:`push`."""

    def __init__(self):
        self._queue: queue.SimpleQueue[DeviceEvent] = queue.SimpleQueue()

    def push(self, event: DeviceEvent) -> None:
        self._queue.put(event)

    def poll(self) -> list[DeviceEvent]:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out


#: key pairs (+, -) of the dims past the first three (MetaWorld's and robosuite's gripper, dim 3 of a 4-d action, is ``g``)
EXTRA_KEYS = ("yh", "uj", "ik", "ol", "zx", "cv", "bn")


def keymap(bounds: ActionBounds, speed: float) -> tuple[dict[str, list[float]], list[float]]:
    """``({key: [dim, value]}, rest)``: the keyboard's mapping onto an action within ``bounds``.

    With no key held every dim is at rest (:attr:`ActionBounds.rest <fdtorchrl.bounds.ActionBounds.rest>`:
    0 where the range holds it). A key moves its dim a fraction ``speed`` of the way from rest to
    that dim's bound (an unbounded side: ``speed`` itself). The first three dims take ``w``/``s``,
    ``a``/``d``, ``r``/``f`` (+/-); a 4-d action's last is MetaWorld's and robosuite's gripper: ``g``
    held closes it (its ``high``), released it is open (its ``low``); further dims take ``y``/``h``,
    ``u``/``j``, ``i``/``k``, ``o``/``l``, ``z``/``x``, ``c``/``v``, ``b``/``n`` (a dim past the tenth has no key).

    Examples:
        >>> keymap(ActionBounds.box(-1.0, 1.0, 4), 0.5)[0]["w"], keymap(ActionBounds.box(-1.0, 1.0, 4), 0.5)[1]
        ([0, 0.5], [0.0, 0.0, 0.0, -1.0])
        >>> m, rest = keymap(ActionBounds([-0.05] * 6 + [0.0], [0.05] * 6 + [255.0]), 1.0)
        >>> m["w"], m["s"], m["o"], m["l"], rest
        ([0, 0.05], [0, -0.05], [6, 255.0], [6, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    """
    rest = bounds.rest
    down, up = bounds.reach(unbounded=1.0)
    dims = [float(v) for v in rest]

    def pair(d: int) -> tuple[list[float], list[float]]:
        return [d, float(rest[d] + speed * up[d])], [d, float(rest[d] - speed * down[d])]

    out: dict[str, list[float]] = {}
    for d, (plus, minus) in enumerate(("ws", "ad", "rf")[: bounds.dim]):
        out[plus], out[minus] = pair(d)
    if bounds.dim == 4:
        out["g"], dims[3] = [3, float(rest[3] + up[3])], float(rest[3] - down[3])
    else:
        for d, (plus, minus) in zip(range(3, bounds.dim), EXTRA_KEYS):
            out[plus], out[minus] = pair(d)
    return out, dims


class KeyboardDevice(QueueDevice):
    """Keyboard teleoperation onto the env's action (:func:`keymap`: ``w`` / ``s``, ``a`` / ``d``, ``r`` / ``f``
    the first three dims, ``g`` a 4-d action's gripper, ``y`` / ``h`` ... the rest); ``t`` toggles takeover.

    Each key press or release is an event (the OS's key repeat keeps the deadman alive while a key is
    held). The mapping needs the env's bounds: ``bounds=``, or :meth:`set_bounds` (which
    :class:`TeleopOperator` calls with the session's); until then only ``t`` is read.

    Keyword Args:
        speed: the fraction of each dim's range, from rest to its bound, a key commands.
        bounds: the env's action bounds.
    """

    def __init__(self, *, speed: float = 1.0, bounds: ActionBounds | None = None):
        super().__init__()
        self.speed = speed
        self.keys: dict[str, list[float]] = {}
        self.rest: list[float] = []
        self._held: set[str] = set()
        self._takeover = False
        self._listener = None
        if bounds is not None:
            self.set_bounds(bounds)

    def set_bounds(self, bounds: ActionBounds) -> None:
        self.keys, self.rest = keymap(bounds, self.speed)

    def start(self) -> KeyboardDevice:
        """Start listening to the keyboard (needs ``pynput`` and a display)."""
        try:
            from pynput import keyboard
        except ImportError as err:
            raise ImportError("KeyboardDevice needs the package 'pynput' (pip install pynput), or use operator='scripted' / 'replay'") from err
        self._listener = keyboard.Listener(on_press=lambda k: self.on_key(_char(k), True), on_release=lambda k: self.on_key(_char(k), False))
        self._listener.start()
        return self

    def stop(self) -> None:
        if self._listener is not None:
            self._listener.stop()

    def on_key(self, char: str | None, pressed: bool) -> None:
        """Turn one key event into a device event (called by the listener thread)."""
        if char == "t":
            if pressed:
                self._takeover = not self._takeover
                self.push(DeviceEvent(action=self.command() if self.rest else None, takeover=self._takeover))
            return
        if char not in self.keys:
            return
        (self._held.add if pressed else self._held.discard)(char)
        self.push(DeviceEvent(action=self.command()))

    def command(self) -> list[float]:
        """The action the held keys command (rest where none is held)."""
        out = list(self.rest)
        for c in sorted(self._held):
            dim, value = self.keys[c]
            out[int(dim)] = value
        return out


def _char(key) -> str | None:
    return getattr(key, "char", None)


class TeleopOperator(Operator, Gate):
    """A person on a device: operator and gate in one (deploy with ``takeover_steps=None``).

    Args:
        device: where the events come from.

    Keyword Args:
        action_dim: length of a command (``None``: the size of ``bounds``, or of the env's bounds that
            the session passes to :meth:`set_bounds`).
        deadman_s: seconds without any event, while in control, after which the deadman rule applies.
        on_deadman: ``"hand_back"`` (the policy resumes) or ``"pause"`` (keep control, command no motion:
            :attr:`ActionBounds.rest <fdtorchrl.bounds.ActionBounds.rest>`, zeros where the bounds hold 0).
        bounds: commands outside these are dropped (the env's action bounds; ``None``: only finite values
            are checked until :meth:`set_bounds`, which the session calls). The command before the first is rest.
        clock: monotonic seconds (injectable for tests).

    Attributes:
        num_events: events accepted. num_dropped: events dropped as malformed.
        num_deadman: times the deadman rule fired.
    """

    def __init__(
        self,
        device: DeviceStream,
        *,
        action_dim: int | None = None,
        deadman_s: float = 1.0,
        on_deadman: str = "hand_back",
        bounds: ActionBounds | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if on_deadman not in ("hand_back", "pause"):
            raise ValueError(f"on_deadman must be 'hand_back' or 'pause', got {on_deadman!r}")
        if not deadman_s > 0:
            raise ValueError(f"deadman_s must be > 0, got {deadman_s}")
        if action_dim is not None and not (isinstance(action_dim, int) and action_dim >= 1):
            raise ValueError(f"action_dim must be an integer >= 1 or None, got {short_repr(action_dim)}")
        self.device, self.action_dim, self.deadman_s, self.on_deadman = device, action_dim, deadman_s, on_deadman
        self.bounds: ActionBounds | None = None
        self.clock = clock
        self._action: torch.Tensor | None = None if action_dim is None else torch.zeros(action_dim)
        self._commanded = False  # a command arrived: the rest command no longer applies
        if bounds is not None:
            self.set_bounds(bounds)
        self._held = False
        self._last_input = clock()
        self._dead = False
        self.num_events = self.num_dropped = self.num_deadman = 0

    def _parse(self, ev) -> tuple[torch.Tensor | None, bool | None] | str:
        """``(command, takeover)`` of a well-formed event, else what is wrong with it."""
        if not isinstance(ev, DeviceEvent):
            return f"not a DeviceEvent: {type(ev).__name__}"
        if ev.takeover is not None and not isinstance(ev.takeover, (bool, np.bool_)):
            return f"takeover {short_repr(ev.takeover)}: expected True, False or None"
        takeover = None if ev.takeover is None else bool(ev.takeover)
        if ev.action is None:
            return None, takeover
        a = self._command(ev.action)
        return a if isinstance(a, str) else (a, takeover)

    def set_bounds(self, bounds: ActionBounds) -> None:
        """Check commands against ``bounds`` (the env's) and pass them to the device; an ``action_dim``
        of another size is refused (one line)."""
        if self.action_dim is not None and bounds.dim != self.action_dim:
            raise ValueError(f"TeleopOperator was built for {self.action_dim}-dim commands, but the env's action has {bounds.dim} dims ({bounds})")
        self.bounds, self.action_dim = bounds, bounds.dim
        if not self._commanded:
            self._action = self._rest()
        self.device.set_bounds(bounds)

    def _rest(self) -> torch.Tensor:
        """The command of no motion."""
        if self.action_dim is None:
            raise RuntimeError("TeleopOperator does not know the action's size: pass action_dim= or bounds=, or set_bounds (the session does)")
        return torch.zeros(self.action_dim) if self.bounds is None else self.bounds.rest.float()

    def _command(self, action) -> torch.Tensor | str:
        """The command as float32, checked before it is converted (its size first), else what is wrong with it."""
        if self.action_dim is None:
            return "a command before the action's size is known (action_dim, bounds or set_bounds)"
        expected = f"expected {self.action_dim} numbers, finite in float32" + ("" if self.bounds is None else f" and within {self.bounds}")
        if isinstance(action, (torch.Tensor, np.ndarray)):
            real = action.dtype.kind in "iuf" if isinstance(action, np.ndarray) else not (action.dtype == torch.bool or action.is_complex())
            if tuple(action.shape) != (self.action_dim,) or not real:
                return f"command of shape {tuple(action.shape)} ({action.dtype}): {expected}"
            try:
                a = torch.as_tensor(action.detach() if isinstance(action, torch.Tensor) else action).to(torch.float32).clone()
            except (TypeError, ValueError, RuntimeError, OverflowError):
                return f"command {short_repr(action)}: {expected}"
        elif isinstance(action, Sequence) and not isinstance(action, (str, bytes)):
            if len(action) != self.action_dim:
                return f"command of {len(action)} values {short_repr(action)}: {expected}"
            if not all(isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_)) for x in action):
                return f"command {short_repr(action)}: {expected}"
            try:
                a = torch.tensor([float(x) for x in action], dtype=torch.float32)
            except (TypeError, ValueError, OverflowError):  # an integer too large for a float
                return f"command {short_repr(action)}: {expected}"
        else:
            return f"command {type(action).__name__} {short_repr(action)}: {expected}"
        if not torch.isfinite(a).all() or (self.bounds is not None and not self.bounds.contains(a)):
            why = "" if self.bounds is None else f" ({self.bounds.problem(a)})"
            return f"command {short_repr(action)}{why}: {expected}"
        return a

    def _poll(self) -> None:
        for ev in self.device.poll():
            try:
                parsed = self._parse(ev)
            except Exception as err:  # noqa: BLE001 - e.g. a sequence whose len() raises: no event stops the session
                parsed = f"unreadable event ({type(err).__name__}: {short_repr(str(err))})"
            if isinstance(parsed, str):
                self.num_dropped += 1
                if self.num_dropped <= 10 or self.num_dropped % 1000 == 0:  # a flood of bad events is not a flood of log lines
                    log.warning("dropped a device event (%d so far): %s", self.num_dropped, parsed)
                continue
            action, takeover = parsed
            self.num_events += 1
            self._last_input = self.clock()
            self._dead = False
            if action is not None:
                self._action, self._commanded = action, True
            if takeover is not None:
                self._held = takeover
        if self._held and not self._dead and self.clock() - self._last_input > self.deadman_s:
            self._dead = True
            self.num_deadman += 1
            log.warning("no device input for %.2f s: deadman rule (%s)", self.clock() - self._last_input, self.on_deadman)
            if self.on_deadman == "hand_back":
                self._held = False

    @property
    def in_control(self) -> bool:
        return self._held

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        self._poll()
        a = self._rest() if (self._dead and self.on_deadman == "pause") or self._action is None else self._action
        return a.expand(obs.shape[0], -1).clone()

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        return torch.full(td.batch_size, self._held, dtype=torch.bool)

    def release(self, td: TensorDictBase) -> torch.Tensor:
        return torch.full(td.batch_size, not self._held, dtype=torch.bool)
