"""A session's per-step stream: every executed step of every adaptation episode, memory-mapped.

The replay buffers hold chunks; what LeRobot (and any per-frame learner) reads is frames. A
:class:`StepRecorder` keeps them in two growing replay buffers under the run directory's
``steps/`` (:func:`~fdtorchrl.data.storage.make_storage` with ``grow=True``: no row is ever
overwritten while the session goes on):

``frames`` (one row per env step)
    ``"observation"`` (the vector, or a camera env's non-image entries: ``("observation", "state")``,
    ...), the executed ``"action"``, ``"intervened"`` (the operator's action was executed),
    ``"reward"``, ``"success"`` and ``"done"`` of the step's result, ``"episode"``, ``"step"``, and
    ``"image_row"``: the row of ``images`` holding the frame's camera images (``-1``: none).
``images`` (one row per rendered observation)
    ``("images", camera)`` uint8 ``[3, H, W]`` and the ``"episode"`` and ``"step"`` it was rendered at.

A camera env renders only at decision points (:mod:`fdtorchrl.envs.cameras`: an observation is
fresh at the episode's first step and after each step whose ``"render"`` flag was set), so only
those images are stored; a frame between decision points points at **the last image rendered
before it, the one the policy last saw** (exactly what the env handed the policy there).

Its state (:meth:`StepRecorder.state_dict`: each buffer's :func:`~fdtorchrl.data.storage.buffer_state`,
rows, layout and SHA-256) goes into the session's checkpoint, so a resumed session overwrites the
rows a killed one wrote past it (the partial episode), and a file changed after the checkpoint is
refused (:func:`check_steps`, reads only) before the session writes anything.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer

from fdtorchrl import keys
from fdtorchrl.data.memmap import NAME
from fdtorchrl.data.storage import base_name, buffer_directories, buffer_state, check_buffer_state, load_buffer_state, make_room, make_storage, prune_buffers
from fdtorchrl.io import RunDirError

STEPS = "steps"  # the recorder's directory under a run directory
FRAMES, IMAGES = "frames", "images"
IMAGE_ROW = "image_row"
#: the most rows a recorder's buffer may hold (frames, or rendered images)
LIMIT = 10**9


def fresh(rollout: TensorDictBase) -> torch.Tensor:
    """``[T]`` bool: where the observation of a one-episode rollout ``[T]`` was rendered (its first step, and after a ``"render"`` flag)."""
    n = rollout.batch_size[0]
    if keys.RENDER not in rollout.keys():
        return torch.ones(n, dtype=torch.bool)  # an env without the flag renders every step
    render = rollout.get(keys.RENDER).reshape(n).bool()
    return torch.cat([torch.ones(1, dtype=torch.bool), render[:-1]])


class StepRecorder:
    """The per-step stream of a session, in ``directory`` (``None``: in memory).

    Args:
        directory: where the two buffers live (``<run_dir>/steps``).
        capacity: rows each buffer is first built for; a full one doubles (:func:`~fdtorchrl.data.storage.make_room`).
    """

    def __init__(self, directory: str | Path | None, *, capacity: int = 4096):
        root = None if directory is None else Path(directory)
        self.directory = root
        self.frames = ReplayBuffer(storage=make_storage(capacity, None if root is None else root / FRAMES, grow=True))
        self.images = ReplayBuffer(storage=make_storage(max(1, capacity // 4), None if root is None else root / IMAGES, grow=True))

    def __len__(self) -> int:
        return len(self.frames)

    def record(self, rollout: TensorDictBase, episode: int) -> None:
        """Append the steps of one episode's rollout (``[1, T]`` or ``[T]``, as the session's collector gives it)."""
        td = rollout.reshape(-1)
        n = td.batch_size[0]
        if not n:
            return
        obs = td.get(keys.OBS)
        frame = TensorDict({}, [n])
        if isinstance(obs, TensorDictBase):
            images = obs.get(keys.IMAGES, None)
            rest = obs.exclude(keys.IMAGES)
            for key in rest.keys(include_nested=True, leaves_only=True):
                value = rest.get(key)
                if isinstance(value, torch.Tensor):
                    frame.set((keys.OBS, *((key,) if isinstance(key, str) else key)), value.clone())
        else:
            images = None
            frame.set(keys.OBS, obs.clone())
        steps = torch.arange(n)
        frame.update(
            {
                keys.ACTION: td.get(keys.ACTION).clone(),
                keys.INTERVENED: td.get(keys.INTERVENED).reshape(n, 1).bool() if keys.INTERVENED in td.keys() else torch.zeros(n, 1, dtype=torch.bool),
                keys.REWARD: td.get((keys.NEXT, keys.REWARD)).reshape(n, 1).float() if (keys.NEXT, keys.REWARD) in td.keys(True) else torch.zeros(n, 1),
                keys.SUCCESS: td.get((keys.NEXT, keys.SUCCESS)).reshape(n, 1).bool(),
                keys.DONE: td.get((keys.NEXT, keys.DONE)).reshape(n, 1).bool(),
                keys.EPISODE: torch.full((n,), episode, dtype=torch.int64),
                keys.STEP: steps,
            }
        )
        rows = torch.full((n,), -1, dtype=torch.int64)
        if images is not None:
            is_fresh = fresh(td)
            taken = steps[is_fresh]
            shot = TensorDict({keys.IMAGES: images[taken].clone(), keys.EPISODE: torch.full((len(taken),), episode, dtype=torch.int64), keys.STEP: taken}, [len(taken)])
            make_room([self.images], len(taken), limit=LIMIT, what="step image")
            first = len(self.images)
            self.images.extend(shot)
            rows = first + torch.cumsum(is_fresh.long(), 0) - 1  # the last image rendered at or before each step
        frame.set(IMAGE_ROW, rows)
        make_room([self.frames], n, limit=LIMIT, what="step")
        self.frames.extend(frame)

    def rows(self) -> tuple[TensorDict, TensorDict | None]:
        """``(frames, images)``: every row recorded so far (``images`` ``None`` where none was rendered)."""
        n, m = len(self.frames), len(self.images)
        return self.frames.storage[:n], self.images.storage[:m] if m else None

    def state_dict(self) -> dict[str, Any]:
        """Each buffer's checkpoint state (:func:`~fdtorchrl.data.storage.buffer_state`)."""
        return {FRAMES: buffer_state(self.frames), IMAGES: buffer_state(self.images)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpointed :meth:`state_dict`; the rows past it (a killed session's partial episode) are overwritten next."""
        for name, rb in ((FRAMES, self.frames), (IMAGES, self.images)):
            if not isinstance(state, dict) or not isinstance(state.get(name), dict):
                raise RunDirError(self.directory or Path("."), f"the checkpoint holds no valid state for the {name!r} step buffer")
            load_buffer_state(rb, state[name])

    def prune(self, state: dict[str, Any]) -> None:
        """Remove the directories of buffers that grew, now that ``state`` is on disk (:func:`~fdtorchrl.data.storage.prune_buffers`)."""
        if self.directory is not None:
            prune_buffers(self.directory, state)


def check_steps(directory: str | Path, state: Any) -> dict[str, TensorDict | None]:
    """Check the step buffers under ``directory`` against a checkpointed :meth:`StepRecorder.state_dict`; returns their rows (reads only).

    Raises:
        RunDirError: a buffer's state is missing or malformed, or its files do not hold what the checkpoint records.
    """
    directory = Path(directory)
    if not isinstance(state, dict) or {FRAMES, IMAGES} - set(state) or not all(isinstance(state[k], dict) for k in (FRAMES, IMAGES)):
        raise RunDirError(directory, "the checkpoint holds no valid state of the per-step stream (frames, images)")
    out: dict[str, TensorDict | None] = {}
    for name in (FRAMES, IMAGES):
        found = buffer_directories(state[name])
        dirname = found[0][0] if found else name
        if not isinstance(dirname, str) or not NAME.match(dirname) or base_name(dirname) != name:
            raise RunDirError(directory, f"the checkpoint names a step buffer directory {str(dirname)[:80]!r}, expected {name!r} or {name + '_x<capacity>'!r}")
        out[name] = check_buffer_state(directory / dirname, state[name])
    return out
