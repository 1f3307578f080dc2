"""robosuite's Lift (Panda) as a TorchRL environment: low-dimensional state, or cameras plus proprioception.

The arm runs robosuite's operational-space position controller (``OSC_POSITION``:
end-effector orientation held at its initial value), so an action is
``(dx, dy, dz, gripper)`` in ``[-1, 1]`` (``gripper`` > 0 closes), the same size
as MetaWorld's. The observation is 17 float32 numbers, in this order:

====================  =====  =========================================
slice                 size   robosuite observable
====================  =====  =========================================
``0:3``               3      ``robot0_eef_pos``
``3:5``               2      ``robot0_gripper_qpos`` (finger joints)
``5:7``               2      ``robot0_gripper_qvel``
``7:10``              3      ``cube_pos``
``10:14``             4      ``cube_quat``
``14:17``             3      ``gripper_to_cube_pos`` (cube minus gripper)
====================  =====  =========================================

Success is robosuite's own check (the cube more than 4 cm above the table) and,
by default, ends the episode. robosuite seeds the cube's placement and the
arm's initial-joint noise from one numpy generator, ``env.rng``;
:class:`RobosuiteLift` draws a fresh one from its episode generator at every
reset, so an episode's initial state is a function of its seed alone, as for
:class:`~fdtorchrl.envs.metaworld.MetaWorldTask`. The sim is reset in place
(``hard_reset=False``): a reset costs a few milliseconds instead of a model reload.
The cube's size is drawn once, when the model is built, from robosuite's seed 0, so
every copy in every process has the same cube (unseeded, two copies differ by ~1.6 mm).

With ``cameras`` (``"agentview"``, ``"robot0_eye_in_hand"``, ...) the observation is
proprioception (``0:5`` above) plus images, rendered by
:class:`~fdtorchrl.envs.cameras.RenderCameras` from the sim's own model and data
(robosuite's offscreen renderer stays off); the 17 numbers become ``"privileged_state"``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from torchrl.envs import TransformedEnv

from fdtorchrl.envs.common import SimTask, require, wrap_tasks

OBS_DIM = 17
ACT_DIM = 4
#: The observables that make up the observation, in order.
OBSERVABLES = ("robot0_eef_pos", "robot0_gripper_qpos", "robot0_gripper_qvel", "cube_pos", "cube_quat", "gripper_to_cube_pos")
ROBOSUITE_TASKS = ("Lift",)


def _controller_config() -> dict:
    controllers = require("robosuite.controllers", extra="robosuite")
    cfg = controllers.load_composite_controller_config(robot="Panda")
    arm = cfg["body_parts"]["right"]
    arm.update(type="OSC_POSITION", output_max=[0.05] * 3, output_min=[-0.05] * 3)
    for key in ("orientation_limits", "uncouple_pos_ori"):
        arm.pop(key, None)
    return cfg


class RobosuiteLift(SimTask):
    """robosuite's Lift with a Panda arm, as a gymnasium env with reproducible seeding.

    Keyword Args:
        max_episode_steps: truncation horizon (default 80 control steps at 20 Hz;
            the scripted expert lifts in about 40).
        terminate_on_success: end the episode on the first success step.
    """

    metadata: dict[str, Any] = {"render_modes": []}
    #: the observation's leading entries that are proprioception: end-effector position and finger joints
    proprio_dim = 5

    def __init__(self, *, max_episode_steps: int = 80, terminate_on_success: bool = True):
        suite = require("robosuite", extra="robosuite")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
        self.task = "Lift"
        self.max_episode_steps = max_episode_steps
        self.terminate_on_success = terminate_on_success
        self._env = suite.make(
            "Lift",
            robots="Panda",
            controller_configs=_controller_config(),
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            reward_shaping=False,
            horizon=max_episode_steps + 1,
            ignore_done=True,
            hard_reset=False,
            seed=0,
        )
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
        self._episodes = np.random.default_rng(0)

    @staticmethod
    def _flat(obs: dict) -> np.ndarray:
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).ravel() for k in OBSERVABLES])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        rng = np.random.default_rng(self._start_episode(seed))
        self._env.rng = rng  # the arm's initial-joint noise
        self._env.placement_initializer.rng = rng  # the cube's position and yaw
        obs = self._env.reset()
        return self._flat(obs), {"success": np.zeros(1, dtype=bool)}

    def step(self, action):
        if self._ended is not None:  # a batched evaluation leaves finished episodes alone: no simulation
            return self._ended
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        obs, reward, _, _ = self._env.step(action)
        success = bool(self._env._check_success())
        return self._end_step(self._flat(obs), reward, success, success and self.terminate_on_success)

    def mujoco_model_data(self):
        """``(MjModel, MjData)`` of the scene, for offscreen rendering (the console's frames)."""
        return self._env.sim.model._model, self._env.sim.data._data


def make_robosuite_env(
    task: str = "Lift",
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    max_episode_steps: int = 80,
    terminate_on_success: bool = True,
    cameras: Sequence[str] = (),
    image_size: int = 64,
) -> TransformedEnv:
    """A TorchRL env over robosuite's Lift: float32 ``"observation"`` (17), ``"success"``, ``"step_count"``.

    With ``cameras`` (e.g. ``("agentview", "robot0_eye_in_hand")``) the observation is a dict:
    ``("observation", "state")`` the end-effector position and finger joints (float32 ``[5]``),
    ``("observation", "images", camera)`` uint8 ``[3, image_size, image_size]``, and the
    17-d vector moves to ``"privileged_state"``
    (:class:`~fdtorchrl.envs.cameras.RenderCameras`).

    Batched like :func:`~fdtorchrl.envs.metaworld.make_metaworld_env` (one
    ``SyncVectorEnv`` of ``num_envs`` copies, copy ``i`` seeded ``seed + i``).
    Building a copy compiles its MuJoCo model (about a second); stepping runs at
    ~140 steps/s per core here.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> check_env_specs(make_robosuite_env("Lift", seed=0, max_episode_steps=10))
    """
    if task not in ROBOSUITE_TASKS:
        raise ValueError(f"unknown robosuite task {task!r}; expected one of {list(ROBOSUITE_TASKS)}")

    def make() -> RobosuiteLift:
        return RobosuiteLift(max_episode_steps=max_episode_steps, terminate_on_success=terminate_on_success)

    env = wrap_tasks(make, num_envs=num_envs, seed=seed)
    if cameras:
        from fdtorchrl.envs.cameras import add_cameras

        add_cameras(env, cameras, image_size)
    return env
