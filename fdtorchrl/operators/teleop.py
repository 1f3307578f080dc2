"""Teleoperation: a person drives the robot from a device stream, with takeover, hand-back and a deadman rule.

A device pushes :class:`DeviceEvent` objects (a command, a takeover or
hand-back signal, or both) into a :class:`DeviceStream`;
:class:`TeleopOperator` reads them every control step and is operator and gate
at once: it takes control when the person signals takeover, hands it back when
they signal hand-back, and applies the deadman rule when no input arrives for
``deadman_s`` seconds (hand back, or pause: keep control and command zero
motion). Malformed events are dropped whole and counted, and the last good
command stays in force: anything but a :class:`DeviceEvent`, a command that is
not a sequence (or tensor / array) of ``action_dim`` finite numbers within the
bounds (a generator, a string, a NaN), a ``takeover`` that is not a bool or ``None``.

:class:`KeyboardDevice` feeds it from a keyboard through ``pynput``
(``pip install pynput``); tests drive :class:`QueueDevice` with synthetic events.
"""
from __future__ import annotations

import logging
import queue
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from fdtorchrl.operators.base import Gate, Operator

log = logging.getLogger(__name__)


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


class KeyboardDevice(QueueDevice):
    """Keyboard teleoperation for MetaWorld's 4-d action (end-effector dx, dy, dz, gripper).

    ``w`` / ``s``: +x / -x, ``a`` / ``d``: +y / -y, ``r`` / ``f``: +z / -z, ``g``: close the
    gripper while held; ``t`` toggles takeover. Each key press or release is an event (the
    OS's key repeat keeps the deadman alive while a key is held).

    Args:
        speed: command magnitude per axis.
    """

    AXES = {"w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0), "r": (2, 1.0), "f": (2, -1.0), "g": (3, 1.0)}

    def __init__(self, *, speed: float = 1.0):
        super().__init__()
        self.speed = speed
        self._held: set[str] = set()
        self._takeover = False
        self._listener = None

    def start(self) -> "KeyboardDevice":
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
                self.push(DeviceEvent(action=self.command(), takeover=self._takeover))
            return
        if char not in self.AXES:
            return
        (self._held.add if pressed else self._held.discard)(char)
        self.push(DeviceEvent(action=self.command()))

    def command(self) -> list[float]:
        out = [0.0, 0.0, 0.0, -1.0]  # gripper open unless "g" is held
        for c in self._held:
            axis, sign = self.AXES[c]
            out[axis] = sign * self.speed if axis < 3 else 1.0
        return out


def _char(key) -> str | None:
    return getattr(key, "char", None)


class TeleopOperator(Operator, Gate):
    """A person on a device: operator and gate in one (deploy with ``takeover_steps=None``).

    Args:
        device: where the events come from.

    Keyword Args:
        action_dim: length of a command.
        deadman_s: seconds without any event, while in control, after which the deadman rule applies.
        on_deadman: ``"hand_back"`` (the policy resumes) or ``"pause"`` (keep control, command zeros).
        action_bound: commands outside ``[-action_bound, action_bound]`` are dropped.
        clock: monotonic seconds (injectable for tests).

    Attributes:
        num_events: events accepted. num_dropped: events dropped as malformed.
        num_deadman: times the deadman rule fired.
    """

    def __init__(self, device: DeviceStream, *, action_dim: int, deadman_s: float = 1.0, on_deadman: str = "hand_back", action_bound: float | None = 1.0, clock: Callable[[], float] = time.monotonic):
        if on_deadman not in ("hand_back", "pause"):
            raise ValueError(f"on_deadman must be 'hand_back' or 'pause', got {on_deadman!r}")
        if not deadman_s > 0:
            raise ValueError(f"deadman_s must be > 0, got {deadman_s}")
        self.device, self.action_dim, self.deadman_s, self.on_deadman = device, action_dim, deadman_s, on_deadman
        self.action_bound, self.clock = action_bound, clock
        self._action = torch.zeros(action_dim)
        self._held = False
        self._last_input = clock()
        self._dead = False
        self.num_events = self.num_dropped = self.num_deadman = 0

    def _parse(self, ev) -> tuple[torch.Tensor | None, bool | None] | str:
        """``(command, takeover)`` of a well-formed event, else what is wrong with it."""
        if not isinstance(ev, DeviceEvent):
            return f"not a DeviceEvent: {type(ev).__name__}"
        if ev.takeover is not None and not isinstance(ev.takeover, (bool, np.bool_)):
            return f"takeover {ev.takeover!r}: expected True, False or None"
        takeover = None if ev.takeover is None else bool(ev.takeover)
        if ev.action is None:
            return None, takeover
        if not isinstance(ev.action, (Sequence, torch.Tensor, np.ndarray)) or isinstance(ev.action, (str, bytes)):
            return f"command {type(ev.action).__name__} {ev.action!r}: expected a sequence of {self.action_dim} numbers"
        try:
            a = torch.as_tensor(ev.action if not isinstance(ev.action, torch.Tensor) else ev.action.detach(), dtype=torch.float32).clone()
        except (TypeError, ValueError, RuntimeError):
            return f"command {ev.action!r}: expected {self.action_dim} numbers"
        if a.shape != (self.action_dim,) or not torch.isfinite(a).all() or (self.action_bound is not None and (a.abs() > self.action_bound).any()):
            return f"command {ev.action!r}: expected {self.action_dim} finite values in +-{self.action_bound}"
        return a, takeover

    def _poll(self) -> None:
        for ev in self.device.poll():
            parsed = self._parse(ev)
            if isinstance(parsed, str):
                self.num_dropped += 1
                log.warning("dropped a device event: %s", parsed)
                continue
            action, takeover = parsed
            self.num_events += 1
            self._last_input = self.clock()
            self._dead = False
            if action is not None:
                self._action = action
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
        a = torch.zeros(self.action_dim) if (self._dead and self.on_deadman == "pause") else self._action
        return a.expand(obs.shape[0], -1).clone()

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        return torch.full(td.batch_size, self._held, dtype=torch.bool)

    def release(self, td: TensorDictBase) -> torch.Tensor:
        return torch.full(td.batch_size, not self._held, dtype=torch.bool)
