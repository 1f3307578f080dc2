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
- :class:`PolicyView` sends the page what the policy sees: the first copy's camera images of a
  dict observation (:func:`policy_images`), PNG-encoded in its own thread, at their own
  resolution, only where they are fresh (the console decides: a decision point or a reset).
"""

from __future__ import annotations

import base64
import io
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from fdtorchrl import keys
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
        self.console.after_step(next_tensordict, tensordict)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.console.after_reset(tensordict_reset, tensordict)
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

    def __init__(self, model, send: Callable[[bytes], None], *, size: int, camera: str | None = None, quality: int = 80, upside_down: tuple[str, ...] = ()):
        import mujoco  # noqa: F401 - unused here: a missing mujoco fails in the caller, not in the render thread (which __init__ waits on)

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


def policy_images(td: TensorDictBase) -> dict[str, np.ndarray]:
    """``{camera: HWC uint8 array}``: the first copy's ``("observation", "images", camera)`` of ``td``.

    Empty for a vector observation, a dict one without images, and images that are not uint8
    ``[*B, 3, H, W]`` (logged once: the console shows what it can and the session goes on).
    """
    images = td.get((keys.OBS, keys.IMAGES), None) if isinstance(td.get(keys.OBS, None), TensorDictBase) else None
    out: dict[str, np.ndarray] = {}
    for name, image in {} if images is None else images.items():
        if not (isinstance(image, torch.Tensor) and image.dtype == torch.uint8 and image.ndim >= 3 and image.shape[-3] == 3):
            _warn_once(
                name, f"the console shows no image of camera {name!r}: expected uint8 [*B, 3, H, W], got {getattr(image, 'dtype', type(image).__name__)} of shape {list(getattr(image, 'shape', []))}"
            )
            continue
        first = image.reshape(-1, *image.shape[-3:])[0]
        out[str(name)] = first.permute(1, 2, 0).contiguous().cpu().numpy()  # a copy: the env writes its next frame elsewhere
    return out


_WARNED: set[str] = set()


def _warn_once(name: str, message: str) -> None:
    if name not in _WARNED:
        _WARNED.add(name)
        log.warning(message)


class PolicyView:
    """Encode the policy's camera images in a thread; each set goes to ``send(message)``.

    :meth:`submit` (the control thread) takes :func:`policy_images`' arrays and returns at
    once; the thread encodes the newest set when it is free (a set submitted while it encodes
    replaces the waiting one, counted in :attr:`skipped`), so no more sets leave than are
    submitted, one per env step at most. The message is
    ``{"type": "policy_view", "step": int, "cameras": [{"name", "width", "height", "png"}]}``
    (``png``: base64, lossless: the page shows exactly the policy's pixels).

    Attributes:
        submitted, sent, skipped: sets given, encoded and sent, replaced before encoding.
        seconds: time spent encoding. last: the last message sent (a new page's first view).
    """

    def __init__(self, send: Callable[[dict[str, Any]], None]):
        self.send = send
        self.submitted = self.sent = self.skipped = 0
        self.seconds = 0.0
        self.last: dict[str, Any] | None = None
        self._pending: tuple[int, dict[str, np.ndarray]] | None = None
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def submit(self, images: dict[str, np.ndarray], step: int = 0) -> None:
        if not images:
            return
        with self._cond:
            if self._closed:
                return
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="fdtorchrl-policy-view", daemon=True)
                self._thread.start()
            self.skipped += self._pending is not None
            self.submitted += 1
            self._pending = (int(step), images)
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=5)

    @staticmethod
    def encode(images: dict[str, np.ndarray], step: int = 0) -> dict[str, Any]:
        """The page's message of ``images`` (``{camera: HWC uint8}``)."""
        from PIL import Image

        cameras = []
        for name, pixels in images.items():
            buf = io.BytesIO()
            Image.fromarray(pixels).save(buf, format="PNG", compress_level=1)
            cameras.append({"name": name, "width": int(pixels.shape[1]), "height": int(pixels.shape[0]), "png": base64.b64encode(buf.getvalue()).decode("ascii")})
        return {"type": "policy_view", "step": step, "cameras": cameras}

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                (step, images), self._pending = self._pending, None
            t0 = time.perf_counter()
            try:
                message = self.encode(images, step)
            except Exception as err:  # noqa: BLE001 - the page shows no policy view; the session goes on
                _warn_once("<encode>", f"the console cannot encode the policy's images ({type(err).__name__}: {err})")
                continue
            self.seconds += time.perf_counter() - t0
            self.sent += 1
            self.last = message
            self.send(message)
