"""Environments by task name: MetaWorld v3 tasks (``"assembly-v3"``, ...) and robosuite's ``"Lift"``."""

from __future__ import annotations

from fdtorchrl.envs.noise_space import NoiseSpaceGym, NoiseToChunk, make_noise_space_env
from fdtorchrl.envs.robosuite import ROBOSUITE_TASKS
from fdtorchrl.envs.tasks import ENVS, TaskEnv, make_env, task_names

__all__ = ["ENVS", "ROBOSUITE_TASKS", "NoiseSpaceGym", "NoiseToChunk", "TaskEnv", "make_env", "make_noise_space_env", "task_names"]
