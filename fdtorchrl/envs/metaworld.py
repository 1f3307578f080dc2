"""MetaWorld v3 tasks as TorchRL environments.

MetaWorld's ``MT1`` wrapper picks one of 50 pre-sampled task variations at
each reset with a random generator that is seeded *after* the pick, so the
same seed does not give the same initial state. :class:`MetaWorldTask` avoids
the wrapper: it builds the goal-observable task class directly and draws the
object and goal positions from a generator it owns, so an episode's initial
state is a function of its seed alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from torchrl.envs import TransformedEnv

from fdtorchrl.envs.common import SimTask, episode_rng_state, require, set_episode_rng_state, wrap_tasks
from fdtorchrl.limits import closest, cut

__all__ = ["MetaWorldTask", "make_metaworld_env", "metaworld_task_names", "episode_rng_state", "set_episode_rng_state"]

_OBS_DIM = 39
_ACT_DIM = 4


def metaworld_task_names() -> list[str]:
    """Names of every MetaWorld v3 task (``"assembly-v3"``, ...)."""
    env_dict = require("metaworld.env_dict")
    return sorted(env_dict.ALL_V3_ENVIRONMENTS)


class MetaWorldTask(SimTask):
    """One MetaWorld v3 task, goal observable, with reproducible seeding.

    ``reset(seed=s)`` restarts the episode generator: the episode that follows,
    and every later one, is a function of ``s``. Observations are float32; the
    task's success is reported as ``info["success"]`` (a bool) and, by default,
    ends the episode.
    A step after the episode ended (before the next reset) simulates nothing and
    returns the last one again, reward 0 (a batched evaluation steps finished copies).

    Args:
        task: a MetaWorld v3 task name, e.g. ``"assembly-v3"``.

    Keyword Args:
        max_episode_steps: truncation horizon (default 300, the paper's setup).
        terminate_on_success: end the episode on the first success step.
    """

    metadata: dict[str, Any] = {"render_modes": []}
    #: cameras of MetaWorld's scene that look through a flipped frame: their images are rendered upside down
    upside_down_cameras = ("corner", "corner2", "corner3")
    #: the observation's leading entries that are proprioception: hand position (xyz) and gripper opening
    proprio_dim = 4

    def __init__(self, task: str, *, max_episode_steps: int = 300, terminate_on_success: bool = True):
        env_dict = require("metaworld.env_dict")
        name = f"{task}-goal-observable"
        if name not in env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            raise ValueError(f"unknown MetaWorld task {cut(task)}; {closest(task, metaworld_task_names(), listed_by='fdtorchrl.envs.metaworld.metaworld_task_names()')}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.task = task
        self.max_episode_steps = max_episode_steps
        self.terminate_on_success = terminate_on_success
        self._env = env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[name](seed=0)
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env.max_path_length = max_episode_steps + 1  # we truncate, not MetaWorld
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (_OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (_ACT_DIM,), np.float32)
        self._episodes = np.random.default_rng(0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._env.seed(self._start_episode(seed))
        obs, info = self._env.reset()
        return obs.astype(np.float32), {"success": np.zeros(1, dtype=bool)}

    def step(self, action):
        if self._ended is not None:  # a batched evaluation leaves finished episodes alone: no simulation
            return self._ended
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        obs, reward, _, _, info = self._env.step(action)
        success = bool(info["success"] > 0)
        return self._end_step(obs.astype(np.float32), reward, success, success and self.terminate_on_success)

    def mujoco_model_data(self):
        """``(MjModel, MjData)`` of the scene, for offscreen rendering (the console's frames)."""
        return self._env.model, self._env.data


def make_metaworld_env(
    task: str = "assembly-v3",
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    max_episode_steps: int = 300,
    terminate_on_success: bool = True,
    cameras: Sequence[str] = (),
    image_size: int = 64,
) -> TransformedEnv:
    """A TorchRL env over one MetaWorld task: float32 ``"observation"``, ``"success"``, ``"step_count"``.

    With ``cameras`` (e.g. ``("corner", "gripperPOV")``) the observation is a dict instead:
    ``("observation", "state")`` the hand position and gripper opening (float32 ``[4]``),
    ``("observation", "images", camera)`` uint8 ``[3, image_size, image_size]``, and the
    39-d vector moves to ``"privileged_state"`` (the scripted teacher's); cameras render
    only where the ``"render"`` flag asks (:class:`~fdtorchrl.envs.cameras.RenderCameras`).

    With ``num_envs`` the copies run in one gymnasium ``SyncVectorEnv`` under one
    :class:`~torchrl.envs.GymWrapper` (batch size ``[num_envs]``, see
    :func:`~fdtorchrl.envs.common.wrap_tasks`): on 2 cores this is ~8x faster than
    a :class:`~torchrl.envs.SerialEnv` of wrappers. ``env.set_seed(s)`` restarts
    every copy's episode generator, so a fixed evaluation set is one ``set_seed`` call.

    Args:
        task: MetaWorld v3 task name.

    Keyword Args:
        num_envs: number of copies in the batch (``None``: an unbatched env).
        seed: seeds the episode generator(s).
        max_episode_steps: truncation horizon.
        terminate_on_success: end the episode on success.
        cameras: camera names of MetaWorld's scene (``()``: the vector env).
        image_size: images' height and width in pixels.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_metaworld_env("assembly-v3", seed=0, max_episode_steps=20)
        >>> check_env_specs(env)
    """

    def make() -> MetaWorldTask:
        return MetaWorldTask(task, max_episode_steps=max_episode_steps, terminate_on_success=terminate_on_success)

    env = wrap_tasks(make, num_envs=num_envs, seed=seed)
    if cameras:
        from fdtorchrl.envs.cameras import add_cameras

        add_cameras(env, cameras, image_size)
    return env
