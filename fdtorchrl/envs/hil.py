"""gym-hil's Panda tasks (LeRobot's HIL-SERL sims) as TorchRL environments: state, or cameras plus proprioception.

Two tasks, registered in :data:`~fdtorchrl.envs.tasks.ENVS` under gym-hil's own ids with their
scripted experts (:class:`~fdtorchrl.operators.scripted.PickCubeExpert`,
:class:`~fdtorchrl.operators.scripted.ArrangeBoxesExpert`):

* ``"gym_hil/PandaPickCubeBase-v0"``: lift the cube 10 cm (gym-hil's ``info["succeed"]``);
* ``"gym_hil/PandaArrangeBoxesBase-v0"``: put each of five boxes on the pad of its colour.

The observation is gym-hil's, flattened into one float32 vector:

==========  =====  ===================================================================
slice       size   gym-hil
==========  =====  ===================================================================
``0:7``     7      ``agent_pos``: the arm's joint positions
``7:14``    7      ``agent_pos``: the arm's joint velocities
``14``      1      ``agent_pos``: the gripper command, 0 (open) .. 255 (closed)
``15:18``   3      ``agent_pos``: the fingertips' pinch point (m, world frame)
``18:``     3 / 15 ``environment_state``: the cube's position; with five boxes all five (gym-hil
                   reports the first box's only, which cannot tell where the other four are)
==========  =====  ===================================================================

With ``cameras`` (``image_obs=True``: gym-hil's two, ``("front", "wrist")``, 128 pixels) it is
the multi-modal observation of :mod:`fdtorchrl.observations`: ``("observation", "state")`` is
``agent_pos`` (18), ``("observation", "images", camera)`` uint8 ``[3, H, W]`` (gym-hil's
``pixels``; its ``"wrist"`` is the scene's ``handcam_rgb``), and the whole vector moves to
``"privileged_state"``, what the scripted experts read. Cameras render only where the
``"render"`` flag asks, with fast visuals (:class:`~fdtorchrl.envs.cameras.RenderCameras`): gym-hil's
own ``image_obs`` renders both cameras at every step at default quality.

An action is ``(dx, dy, dz, grasp)`` in ``[-1, 1]``: the end-effector's target moves by
``0.025 m`` per unit (gym-hil's ``EEActionWrapper`` step size; the base env's three rotation
inputs are ignored by gym-hil, so they are left out) and ``grasp`` is gym-hil's gripper command
(added to the closing in ``[0, 1]``: 1 closes in one step, -1 opens). Success (``"success"``,
read from ``info["succeed"]``) ends the episode by default; so does a box pushed out of bounds
(gym-hil's own termination). gym-hil places the cube and shuffles the boxes with numpy's global
generator (the cube is fixed at ``(0.5, 0)`` by default); :class:`GymHilTask` places them from its
own episode generator instead, so an episode's initial state is a function of its seed alone and
numpy's global state is left untouched.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from torchrl.envs import TransformedEnv

from fdtorchrl.envs.common import SimTask, require, wrap_tasks

__all__ = ["GYM_HIL_TASKS", "EE_STEP", "GymHilTask", "make_gym_hil_env"]

#: gym-hil's base envs, by the id gym-hil registers them under: (class name, boxes)
GYM_HIL_TASKS = {"gym_hil/PandaPickCubeBase-v0": ("PandaPickCubeGymEnv", 1), "gym_hil/PandaArrangeBoxesBase-v0": ("PandaArrangeBoxesGymEnv", 5)}
#: metres the end-effector target moves per unit of action (gym-hil's ``DEFAULT_EE_STEP_SIZE``)
EE_STEP = 0.025
#: gym-hil's cube sampling bounds, ``[[x_min, y_min], [x_max, y_max]]`` (m)
CUBE_BOUNDS = np.array([[0.3, -0.15], [0.5, 0.15]])
#: the robot's state in the vector: ``agent_pos``
AGENT_DIM = 18


class GymHilTask(SimTask):
    """One gym-hil Panda task, flattened to a vector observation and a 4-d action, with reproducible seeding.

    Args:
        task: a key of :data:`GYM_HIL_TASKS`.

    Keyword Args:
        max_episode_steps: truncation horizon (gym-hil registers 100).
        terminate_on_success: end the episode on the first success step.
        random_block_position: the cube's position drawn per episode from :data:`CUBE_BOUNDS`
            (``False``: gym-hil's default, the cube at ``(0.5, 0)`` in every episode). The boxes are
            always shuffled, as gym-hil does.
    """

    metadata: dict[str, Any] = {"render_modes": []}
    #: the observation's leading entries that are proprioception: ``agent_pos``
    proprio_dim = AGENT_DIM
    #: observation names of cameras the scene calls otherwise (gym-hil's ``pixels`` keys)
    camera_aliases = {"wrist": "handcam_rgb"}

    def __init__(self, task: str, *, max_episode_steps: int = 100, terminate_on_success: bool = True, random_block_position: bool = True):
        if task not in GYM_HIL_TASKS:
            raise ValueError(f"unknown gym-hil task {task!r}; expected one of {list(GYM_HIL_TASKS)}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        envs = require("gym_hil.envs", extra="hil")
        cls, self.boxes = GYM_HIL_TASKS[task]
        self.task, self.max_episode_steps = task, max_episode_steps
        self.terminate_on_success, self.random_block_position = terminate_on_success, random_block_position
        self._env = getattr(envs, cls)(image_obs=False)
        self._env.close()  # gym-hil opens a renderer of its own at construction; cameras render through RenderCameras
        vis = self._env.model.vis.global_
        vis.offwidth, vis.offheight = max(vis.offwidth, 480), max(vis.offheight, 480)  # RenderCameras' largest image
        self._blocks = ["block"] if self.boxes == 1 else [f"block{i}" for i in range(1, self.boxes + 1)]
        dim = AGENT_DIM + 3 * self.boxes
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self._episodes = np.random.default_rng(0)

    def _vector(self, obs: dict) -> np.ndarray:
        boxes = [self._env.data.sensor(f"{b}_pos").data for b in self._blocks]
        return np.concatenate([obs["agent_pos"], *boxes]).astype(np.float32)

    def _place(self, rng: np.random.Generator) -> None:
        data, z = self._env.data, self._env._block_z
        if self.boxes == 1:
            xy = rng.uniform(*CUBE_BOUNDS) if self.random_block_position else np.array([0.5, 0.0])
            data.jnt("block").qpos[:3] = (*xy, z)
        else:  # gym-hil's shuffle: the boxes' order along y, each on a random slot of the row
            slots = np.linspace(-self._env.block_range, self._env.block_range, self.boxes)
            for block, y in zip(rng.permutation(self._blocks), rng.permutation(slots)):
                data.joint(block).qpos[:3] = (data.joint(block).qpos[0], y, z)
        require("mujoco").mj_forward(self._env.model, data)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        rng = np.random.default_rng(self._start_episode(seed))
        saved = np.random.get_state()  # gym-hil shuffles the boxes with numpy's global generator: leave it as it was
        try:
            obs, _ = self._env.reset()
        finally:
            np.random.set_state(saved)
        self._place(rng)
        return self._vector(self._env._compute_observation()), {"success": np.zeros(1, dtype=bool)}

    def step(self, action):
        if self._ended is not None:  # a batched evaluation leaves finished episodes alone: no simulation
            return self._ended
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        obs, reward, out_of_bounds, _, info = self._env.step(np.concatenate([a[:3] * EE_STEP, np.zeros(3), a[3:]]))
        success = bool(info["succeed"])
        return self._end_step(self._vector(obs), reward, success, (success and self.terminate_on_success) or (out_of_bounds and not success))

    def mujoco_model_data(self):
        """``(MjModel, MjData)`` of the scene, for offscreen rendering (cameras, the console's frames)."""
        return self._env.model, self._env.data


def make_gym_hil_env(
    task: str = "gym_hil/PandaPickCubeBase-v0",
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    max_episode_steps: int = 100,
    terminate_on_success: bool = True,
    random_block_position: bool = True,
    image_obs: bool = False,
    cameras: Sequence[str] = (),
    image_size: int | None = None,
) -> TransformedEnv:
    """A TorchRL env over a gym-hil task: float32 ``"observation"`` (21, or 33 with five boxes), ``"success"``, ``"step_count"``.

    ``image_obs=True`` is gym-hil's camera observation: ``cameras=("front", "wrist")`` at
    ``image_size`` 128 unless given. With ``cameras`` the observation is the dict of the module's
    docstring, rendered only where the ``"render"`` flag asks.
    Batched like :func:`~fdtorchrl.envs.metaworld.make_metaworld_env` (``num_envs`` copies in one
    ``SyncVectorEnv``, copy ``i`` seeded ``seed + i``). Building a copy compiles its MuJoCo model;
    a state-only step runs gym-hil's operational-space controller (about 100 steps/s per core here).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> check_env_specs(make_gym_hil_env("gym_hil/PandaPickCubeBase-v0", seed=0, max_episode_steps=10))
    """
    if task not in GYM_HIL_TASKS:
        raise ValueError(f"unknown gym-hil task {task!r}; expected one of {list(GYM_HIL_TASKS)}")
    cameras = tuple(cameras) or (("front", "wrist") if image_obs else ())
    size = (128 if image_obs else 64) if image_size is None else image_size

    def make() -> GymHilTask:
        return GymHilTask(task, max_episode_steps=max_episode_steps, terminate_on_success=terminate_on_success, random_block_position=random_block_position)

    env = wrap_tasks(make, num_envs=num_envs, seed=seed)
    if cameras:
        from fdtorchrl.envs.cameras import add_cameras

        add_cameras(env, cameras, size)
    return env
