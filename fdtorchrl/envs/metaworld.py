"""MetaWorld v3 tasks as TorchRL environments.

MetaWorld's ``MT1`` wrapper picks one of 50 pre-sampled task variations at
each reset with a random generator that is seeded *after* the pick, so the
same seed does not give the same initial state. :class:`MetaWorldTask` avoids
the wrapper: it builds the goal-observable task class directly and draws the
object and goal positions from a generator it owns, so an episode's initial
state is a function of its seed alone.
"""
from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Categorical, Composite
from torchrl.envs import GymWrapper, StepCounter, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

from fdtorchrl import keys

_OBS_DIM = 39
_ACT_DIM = 4


def _require(package: str) -> Any:
    try:
        return importlib.import_module(package)
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            f"fdtorchrl needs the optional package {package!r} for this environment; "
            f"install it with `pip install {package}`."
        ) from err


def metaworld_task_names() -> list[str]:
    """Names of every MetaWorld v3 task (``"assembly-v3"``, ...)."""
    env_dict = _require("metaworld.env_dict")
    return sorted(env_dict.ALL_V3_ENVIRONMENTS)


class MetaWorldTask(gym.Env):
    """One MetaWorld v3 task, goal observable, with reproducible seeding.

    ``reset(seed=s)`` restarts the episode generator: the episode that follows,
    and every later one, is a function of ``s``. Observations are float32; the
    task's success is reported as ``info["success"]`` (a bool) and, by default,
    ends the episode.

    Args:
        task: a MetaWorld v3 task name, e.g. ``"assembly-v3"``.

    Keyword Args:
        max_episode_steps: truncation horizon (default 300, the paper's setup).
        terminate_on_success: end the episode on the first success step.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, task: str, *, max_episode_steps: int = 300, terminate_on_success: bool = True):
        env_dict = _require("metaworld.env_dict")
        name = f"{task}-goal-observable"
        if name not in env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            raise ValueError(f"unknown MetaWorld task {task!r}; expected one of {metaworld_task_names()}")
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
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._episodes = np.random.default_rng(seed)
        self._env.seed(int(self._episodes.integers(2**31 - 1)))
        obs, info = self._env.reset()
        self._t = 0
        return obs.astype(np.float32), {"success": np.zeros(1, dtype=bool)}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        obs, reward, _, _, info = self._env.step(action)
        self._t += 1
        success = bool(info["success"] > 0)
        terminated = success and self.terminate_on_success
        truncated = self._t >= self.max_episode_steps and not terminated
        return obs.astype(np.float32), float(reward), terminated, truncated, {"success": np.array([success])}

    def close(self):
        self._env.close()


def make_metaworld_env(
    task: str = "assembly-v3",
    *,
    num_envs: int | None = None,
    seed: int | None = None,
    max_episode_steps: int = 300,
    terminate_on_success: bool = True,
) -> TransformedEnv:
    """A TorchRL env over one MetaWorld task: float32 ``"observation"``, ``"success"``, ``"step_count"``.

    With ``num_envs`` the copies run in one gymnasium ``SyncVectorEnv`` under one
    :class:`~torchrl.envs.GymWrapper` (batch size ``[num_envs]``): on 2 cores this
    is ~8x faster than a :class:`~torchrl.envs.SerialEnv` of wrappers. Copy ``i``
    is seeded ``seed + i``, and ``env.set_seed(s)`` restarts every copy's episode
    generator the same way, so a fixed evaluation set is one ``set_seed`` call.
    The vector env runs with autoreset disabled and TorchRL resets finished
    copies itself: under gymnasium's ``SAME_STEP`` autoreset, TorchRL's
    ``VecGymEnvTransform`` hands a later full reset the cached autoreset
    observation of copies that were done on the previous rollout's last step.

    Args:
        task: MetaWorld v3 task name.

    Keyword Args:
        num_envs: number of copies in the batch (``None``: an unbatched env).
        seed: seeds the episode generator(s).
        max_episode_steps: truncation horizon.
        terminate_on_success: end the episode on success.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_metaworld_env("assembly-v3", seed=0, max_episode_steps=20)
        >>> check_env_specs(env)
    """

    def make() -> MetaWorldTask:
        return MetaWorldTask(task, max_episode_steps=max_episode_steps, terminate_on_success=terminate_on_success)

    if num_envs is None:
        gym_env: gym.Env = make()
        batch: tuple[int, ...] = ()
    else:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        gym_env = gym.vector.SyncVectorEnv([make] * num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        batch = (num_envs,)
    env = GymWrapper(gym_env, categorical_action_encoding=True)
    success_spec = Composite({keys.SUCCESS: Categorical(2, (*batch, 1), dtype=torch.bool)}, shape=batch)
    env.set_info_dict_reader(default_info_dict_reader([keys.SUCCESS], spec=success_spec))
    env = TransformedEnv(env, StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env


def _tasks(env) -> list[MetaWorldTask]:
    gym_env = env.base_env._env if hasattr(env, "base_env") else env._env
    return list(gym_env.envs) if hasattr(gym_env, "envs") else [gym_env]


def episode_rng_state(env) -> list[dict]:
    """The episode generators' states of every copy of a :func:`make_metaworld_env` env."""
    return [task._episodes.bit_generator.state for task in _tasks(env)]


def set_episode_rng_state(env, states: list[dict]) -> None:
    """Restore :func:`episode_rng_state`: the next episodes start where the saved ones would have."""
    tasks = _tasks(env)
    if len(states) != len(tasks):
        raise ValueError(f"{len(states)} saved episode generators for an env with {len(tasks)} copies")
    for task, state in zip(tasks, states):
        task._episodes.bit_generator.state = state
