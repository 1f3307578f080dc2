"""The session side of the console: the page's device stream, the training env's hook, the frame renderer.

- :class:`PageDevice` is the page's :class:`~fdtorchrl.operators.teleop.DeviceStream`: the
  server pushes one :class:`PageEvent` per control message, unchecked, and
  :class:`~fdtorchrl.operators.teleop.TeleopOperator` validates them (malformed ones dropped
  and counted) like every device's.
- :class:`ConsoleTransform` sits on the training env: it holds the control rate, blocks while
  paused, and reports each action as it reaches ``env.step`` (and each new state) to the console.
- :class:`FrameRenderer` renders the MuJoCo scene offscreen (``MUJOCO_GL=egl`` without a GPU) in
  its own thread from copies of the state, so a slow software renderer never stretches a
  control period; frames are JPEG-encoded and broadcast.
"""
from __future__ import annotations

import io
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from tensordict import TensorDictBase
from torchrl.envs import Transform

from fdtorchrl.operators.teleop import DeviceEvent, QueueDevice

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PageEvent(DeviceEvent):
    """A device event from the page; ``seq`` numbers it for the key-to-step latency."""

    seq: int | None = None


class PageDevice(QueueDevice):
    """The events of the console's page, polled by the operator once per control step.

    At most :attr:`MAX_PENDING` events wait for a poll (a person sends a few per step, and
    none is read while the session trains): beyond that, new ones are discarded and counted,
    so a flood costs a bounded amount of work per step.

    Attributes:
        polled_seq: the highest ``seq`` polled so far (its action is in force from the next ``env.step``).
        received_at: ``seq -> time.perf_counter()`` when the server received it (the last 1000).
        discarded: events discarded because :attr:`MAX_PENDING` were waiting.
    """

    MAX_PENDING = 1000

    def __init__(self):
        super().__init__()
        self.polled_seq = -1
        self.received_at: dict[int, float] = {}
        self.discarded = 0

    def push(self, event: DeviceEvent) -> None:
        if self._queue.qsize() >= self.MAX_PENDING:
            self.discarded += 1
            if self.discarded == 1 or self.discarded % 1000 == 0:
                log.warning("discarded a page event: %d wait for the session already (%d discarded so far)", self.MAX_PENDING, self.discarded)
            return
        seq = getattr(event, "seq", None)
        if isinstance(seq, int):
            self.received_at[seq] = time.perf_counter()
            if len(self.received_at) > 1000:
                self.received_at.pop(next(iter(self.received_at)))
        super().push(event)

    def poll(self) -> list[DeviceEvent]:
        events = super().poll()
        seqs = [e.seq for e in events if isinstance(getattr(e, "seq", None), int)]
        if seqs:
            self.polled_seq = max(self.polled_seq, *seqs)
        return events


class ConsoleTransform(Transform):
    """Hooks the console into the training env (no keys read or written: specs unchanged).

    ``console.before_step(td)`` runs as the action goes to the env (``td`` holds the policy's
    outputs), ``console.after_step(next_td)`` after it, ``console.after_reset(td)`` after a reset.
    """

    def __init__(self, console):
        super().__init__(in_keys=[], out_keys=[])
        self.console = console

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.console.before_step(tensordict)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.console.after_step(next_tensordict)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.console.after_reset(tensordict_reset)
        return tensordict_reset


def mujoco_handles(task) -> tuple[Any, Any, tuple[str, ...]] | None:
    """``(MjModel, MjData, upside-down camera names)`` of a built-in task object (MetaWorld, robosuite), ``None`` for others."""
    inner = getattr(task, "unwrapped", task)
    sim = getattr(inner, "mujoco_model_data", None)
    return (*sim(), tuple(getattr(inner, "upside_down_cameras", ()))) if callable(sim) else None


PREFERRED_CAMERAS = ("corner2", "frontview")  # MetaWorld's, robosuite's


class FrameRenderer:
    """Render ``model`` from state copies in a thread; each frame goes to ``send(jpeg)``.

    :meth:`submit` (the control thread) copies the state and returns at once; the thread renders
    the newest copy when it is free, so states submitted while it renders are skipped.

    Attributes:
        rendered: frames rendered. seconds: time spent rendering and encoding.
    """

    def __init__(self, model, send: Callable[[bytes], None], *, size: int, camera: str | None = None, quality: int = 80,
                 upside_down: tuple[str, ...] = ()):
        import mujoco

        names = [model.camera(i).name for i in range(model.ncam)]
        if camera is None:  # the built-in tasks' overview cameras, else MuJoCo's free camera
            camera = next((c for c in PREFERRED_CAMERAS if c in names), -1)
        elif camera not in names:
            raise ValueError(f"console camera {camera!r} is not in the scene; expected one of {names}")
        self.model, self.send, self.size, self.camera, self.quality = model, send, size, camera, quality
        self.flip = camera in upside_down
        self.rendered, self.seconds = 0, 0.0
        self._state: tuple | None = None
        self._cond = threading.Condition()
        self._closed = False
        self._error: BaseException | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fdtorchrl-render", daemon=True)
        self._thread.start()
        self._ready.wait(timeout=120)  # the GL context and a first draw cost up to a second: not inside a control period

    def submit(self, data) -> None:
        state = (data.qpos.copy(), data.qvel.copy(), data.mocap_pos.copy(), data.mocap_quat.copy(), data.act.copy())
        with self._cond:
            self._state = state
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        import mujoco
        from PIL import Image

        try:
            renderer = mujoco.Renderer(self.model, self.size, self.size)
        except Exception as err:  # noqa: BLE001 - no GL here: the page shows no frames, the session goes on
            log.warning("the console cannot render (%s: %s); start it with MUJOCO_GL=egl (Mesa's EGL)", type(err).__name__, err)
            self._error = err
            self._ready.set()
            return
        data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, data)
        renderer.update_scene(data, camera=self.camera)
        renderer.render()  # warm-up: the first draw compiles the renderer's shaders
        self._ready.set()
        while True:
            with self._cond:
                while self._state is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    break
                state, self._state = self._state, None
            t0 = time.perf_counter()
            data.qpos[:], data.qvel[:], data.mocap_pos[:], data.mocap_quat[:], data.act[:] = state
            mujoco.mj_forward(self.model, data)
            renderer.update_scene(data, camera=self.camera)
            pixels = renderer.render()
            if self.flip:
                pixels = pixels[::-1, ::-1]  # the camera's up axis points down: turned 180 degrees (flipud alone mirrors it)
            buf = io.BytesIO()
            Image.fromarray(np.ascontiguousarray(pixels)).save(buf, format="JPEG", quality=self.quality)
            self.seconds += time.perf_counter() - t0
            self.rendered += 1
            self.send(buf.getvalue())
        renderer.close()
