"""Camera observations of the MuJoCo tasks, rendered only where an image is read.

:class:`RenderCameras` (a TorchRL transform) turns a task env's vector ``"observation"``
into the dict observation of :mod:`fdtorchrl.observations`:

==========================================  ======================  ======================================
key                                         dtype, shape            what
==========================================  ======================  ======================================
``("observation", "state")``                float32 ``[*B, S]``     proprioception: the vector's first ``S``
``("observation", "images", camera)``       uint8 ``[*B, 3, H, W]``  each camera, 0..255, CHW
``"privileged_state"``                      float32 ``[*B, D]``     the whole vector (scripted teachers)
==========================================  ======================  ======================================

It renders a copy's cameras after a step only where the input's ``"render"`` flag
(``[*B, 1]`` bool, written by the deployed policy: the next observation is read) is True;
without the flag (``env.rollout``, a user's loop) it renders every step, and it always
renders the copies a reset starts. Where a copy is not rendered its images are **the previous
frame** (the one last rendered), so an image is only fresh at a decision point.
:attr:`RenderCameras.renders` counts renders per copy (one render draws every camera once);
:func:`render_cameras` finds the transform in an env. The flag reaches the transform wherever
the policy steps the env in its own process (the library's batched envs, ``SerialEnv``,
collector workers); a ``ParallelEnv`` passes only its specs' input keys to its workers, so
there the flag is dropped and every step renders.

Rendering reads the task's ``(MjModel, MjData)`` (``task.mujoco_model_data()``) and never
writes them, so a rollout's physics is the same whether or not it renders. Renderers are
built at the first render, in the process that steps (a collector worker pickles the env
factory, not the env), with fast visuals: no shadows, no reflections, no offscreen MSAA.
Measured on 2 shared cores (Mesa EGL), MetaWorld ``assembly-v3``, one 64x64 camera:
4.5 frames/s with MuJoCo's defaults, 29 frames/s with these settings.
"""

from __future__ import annotations

import atexit
import os
import time
import weakref
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, ToTensorImage, Transform, TransformedEnv

from fdtorchrl import keys

__all__ = ["RenderCameras", "add_cameras", "fast_renderer", "render_cameras"]

#: transforms holding renderers, closed at exit before EGL terminates (else mujoco's
#: ``Renderer.__del__`` prints an error per renderer): the hook is registered after the first
#: renderer exists, so after mujoco's own ``eglTerminate`` hook, and runs before it
_OPEN: weakref.WeakSet[RenderCameras] = weakref.WeakSet()
_HOOKED: list[bool] = []


def fast_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer`` of ``model`` with shadows, reflections and offscreen MSAA off.

    MSAA and the shadow map are fixed when the GL context is made, so ``model.vis.quality``'s
    ``offsamples`` and ``shadowsize`` are zeroed for the construction only and then restored
    (the model's physics does not read them); shadows and reflections are the scene's flags.
    """
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # read when mujoco is first imported: a headless default
    import mujoco

    quality = model.vis.quality
    saved = quality.offsamples, quality.shadowsize
    quality.offsamples, quality.shadowsize = 0, 0
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as err:  # no GL context here
        raise RuntimeError(f"cannot render the task's cameras ({type(err).__name__}: {err}); without a display run with MUJOCO_GL=egl, set before mujoco is imported") from err
    finally:
        quality.offsamples, quality.shadowsize = saved
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


class RenderCameras(Transform):
    """The task's cameras plus proprioception as the observation; the full vector as ``"privileged_state"``.

    Images are written HWC here and made CHW by TorchRL's ``ToTensorImage`` after it
    (:func:`add_cameras` appends both).

    Args:
        cameras: camera names of the task's MuJoCo scene, e.g. ``("corner", "gripperPOV")``.
        image_size: rendered height and width in pixels.
        state_dim: how many leading entries of the vector observation are the proprioception.

    Keyword Args:
        upside_down: cameras whose frames look upside down; their images are turned by 180 degrees
            (MetaWorld's ``corner`` camera's up axis points down: a vertical flip alone would mirror it).
        scene_names: the scene's name of a camera whose observation name differs (gym-hil's
            ``"wrist"`` is its scene's ``"handcam_rgb"``); the others are rendered by their own names.

    Attributes:
        renders: int64 numpy array ``[copies]``, renders of each copy so far (each draws every camera).
        render_s: seconds spent rendering (all copies).
    """

    def __init__(self, cameras: Sequence[str], image_size: int, state_dim: int, *, upside_down: Sequence[str] = (), scene_names: Mapping[str, str] | None = None):
        cameras = tuple(cameras)
        if not cameras or not all(isinstance(c, str) and c for c in cameras) or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct non-empty names, got {cameras!r}")
        if not isinstance(image_size, int) or not 8 <= image_size <= 480:
            raise ValueError(f"image_size must be an int in [8, 480] pixels, got {image_size!r}")
        super().__init__(in_keys=[keys.OBS], out_keys=[keys.OBS, keys.PRIVILEGED])
        self.cameras, self.image_size, self.state_dim = cameras, image_size, int(state_dim)
        self.upside_down = tuple(c for c in cameras if c in set(upside_down))
        self.scene_names = {c: str(n) for c, n in (scene_names or {}).items() if c in cameras}
        self.renders = np.zeros(0, dtype=np.int64)
        self.render_s = 0.0
        self._tasks: list | None = None  # built lazily in the stepping process
        self._renderers: list | None = None
        self._frames: dict[str, np.ndarray] = {}

    # -- state that never travels -------------------------------------------------------------
    def __getstate__(self):
        state = super().__getstate__()  # TorchRL's: the container as itself, not its weak reference
        state.update(_tasks=None, _renderers=None, _frames={})
        return state

    def image_keys(self) -> list[tuple[str, str, str]]:
        """``("observation", "images", camera)`` of every camera, in order."""
        return [(keys.OBS, keys.IMAGES, c) for c in self.cameras]

    def _copies(self) -> list:
        if self._tasks is None:
            from fdtorchrl.envs.common import tasks

            self._tasks = tasks(self.parent)
            n, s = len(self._tasks), self.image_size
            self.renders = np.zeros(n, dtype=np.int64)
            self._frames = {c: np.zeros((n, s, s, 3), dtype=np.uint8) for c in self.cameras}
        return self._tasks

    def _render(self, mask: np.ndarray) -> None:
        copies = self._copies()
        if self._renderers is None:
            self._renderers = [None] * len(copies)
            _OPEN.add(self)
        t0 = time.perf_counter()
        for i in np.flatnonzero(mask):
            model, data = copies[i].mujoco_model_data()
            if self._renderers[i] is None:
                self._renderers[i] = fast_renderer(model, self.image_size, self.image_size)
                if not _HOOKED:
                    _HOOKED.append(atexit.register(_close_all))
            renderer = self._renderers[i]
            for cam in self.cameras:
                renderer.update_scene(data, camera=self.scene_names.get(cam, cam))
                pixels = renderer.render()
                self._frames[cam][i] = pixels[::-1, ::-1] if cam in self.upside_down else pixels
            self.renders[i] += 1
        self.render_s += time.perf_counter() - t0

    def _mask(self, flag, batch: torch.Size, key) -> np.ndarray:
        n = len(self._copies())
        if flag is None:
            return np.ones(n, dtype=bool)
        if flag.dtype != torch.bool or tuple(flag.shape) != (*batch, 1):
            raise ValueError(f"{key!r} must be a bool tensor of shape {[*batch, 1]}, got {flag.dtype} of shape {list(flag.shape)}")
        return flag.reshape(n).cpu().numpy()

    def _observe(self, next_td: TensorDictBase) -> TensorDictBase:
        vector = next_td.get(keys.OBS)
        batch = next_td.batch_size
        images = {c: torch.from_numpy(self._frames[c].copy()).reshape(*batch, *self._frames[c].shape[1:]) for c in self.cameras}
        next_td.set(keys.PRIVILEGED, vector)
        obs = next_td.empty().set(keys.STATE, vector[..., : self.state_dim].clone())
        obs.set(keys.IMAGES, next_td.empty().update(images))
        next_td.set(keys.OBS, obs)
        return next_td

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._render(self._mask(tensordict.get(keys.RENDER, None), tensordict.batch_size, keys.RENDER))
        return self._observe(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        self._render(self._mask(reset, tensordict_reset.batch_size, "_reset"))
        return self._observe(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        vector = observation_spec[keys.OBS]
        batch, dim = vector.shape[:-1], vector.shape[-1]
        if not 1 <= self.state_dim <= dim:
            raise ValueError(f"state_dim must be in [1, {dim}] (the vector observation's size), got {self.state_dim}")
        s = self.image_size
        images = Composite(
            {c: Bounded(0, 255, shape=(*batch, s, s, 3), dtype=torch.uint8, device=vector.device) for c in self.cameras},
            shape=batch,
            device=vector.device,  # pyright: ignore[reportArgumentType]  (a spec's device, a torch.device here)
        )
        state = Unbounded(shape=(*batch, self.state_dim), dtype=vector.dtype, device=vector.device)
        observation_spec[keys.PRIVILEGED] = vector.clone()
        observation_spec[keys.OBS] = Composite({keys.STATE: state, keys.IMAGES: images}, shape=batch, device=vector.device)
        return observation_spec

    def close(self) -> None:
        for renderer in self._renderers or ():
            if renderer is not None:
                renderer.close()
        self._renderers = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(cameras={list(self.cameras)}, image_size={self.image_size}, state_dim={self.state_dim})"


def add_cameras(env: TransformedEnv, cameras: Sequence[str], image_size: int) -> TransformedEnv:
    """Append :class:`RenderCameras` and TorchRL's ``ToTensorImage`` to a :func:`~fdtorchrl.envs.common.wrap_tasks` env.

    The task class says what the proprioception is (``proprio_dim``: the vector's leading
    entries), which cameras are upside down (``upside_down_cameras``) and, optionally, observation
    names of scene cameras (``camera_aliases``, name -> the scene's name). ``ToTensorImage``
    makes the images CHW and keeps them uint8 (``from_int=False, dtype=torch.uint8``: a
    permuted view, no copy).
    """
    from fdtorchrl.envs.common import tasks

    task = tasks(env)[0]
    aliases = dict(getattr(task, "camera_aliases", {}))
    names = [*aliases, *_camera_names(task.mujoco_model_data()[0])]  # pyright: ignore[reportAttributeAccessIssue]  (the task classes' own method)
    cameras = tuple(cameras)
    missing = [c for c in cameras if c not in names]
    if missing:
        raise ValueError(f"cameras {missing} are not in the scene of {type(task).__name__}; expected some of {names}")
    render = RenderCameras(cameras, image_size, task.proprio_dim, upside_down=getattr(task, "upside_down_cameras", ()), scene_names=aliases)
    env.append_transform(render)
    env.append_transform(ToTensorImage(from_int=False, dtype=torch.uint8, in_keys=render.image_keys()))
    return env


def render_cameras(env) -> RenderCameras:
    """The :class:`RenderCameras` of ``env`` (its render counts: ``render_cameras(env).renders``)."""
    transform = getattr(env, "transform", None)
    found = [t for t in (transform if isinstance(transform, Compose) else [transform]) if isinstance(t, RenderCameras)]
    if not found:
        raise TypeError(f"{type(env).__name__} renders no cameras: it has no RenderCameras transform")
    return found[0]


def _close_all() -> None:
    for transform in list(_OPEN):
        transform.close()


def _camera_names(model) -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]
