"""What every fdtorchrl env shares: a gymnasium task class with its own episode generator, wrapped for TorchRL.

A task class (:class:`SimTask`: :class:`~fdtorchrl.envs.metaworld.MetaWorldTask`,
:class:`~fdtorchrl.envs.robosuite.RobosuiteLift`, :class:`~fdtorchrl.envs.hil.GymHilTask`) owns ``_episodes``, a numpy
generator that ``reset(seed=s)`` restarts and every later reset draws from, so
an episode's initial state is a function of its seed alone. :func:`wrap_tasks`
puts one or a batch of copies under TorchRL's :class:`~torchrl.envs.GymWrapper`
with ``"success"`` read from ``info`` and a step counter.
"""

from __future__ import annotations

import importlib
import weakref
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Categorical, Composite
from torchrl.envs import GymWrapper, StepCounter, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

from fdtorchrl import keys


def require(package: str, extra: str | None = None) -> Any:
    """Import ``package`` or raise an ImportError that says how to install it."""
    try:
        return importlib.import_module(package)
    except ImportError as err:  # pragma: no cover - depends on the install
        how = f'pip install -e ".[{extra}]"' if extra else f"pip install {package.split('.')[0]}"
        raise ImportError(f"fdtorchrl needs the optional package {package.split('.')[0]!r} for this environment; install it with `{how}`.") from err


#: the task objects under each env :func:`wrap_tasks` built (TorchRL's wrapper keeps them private)
_TASKS: weakref.WeakKeyDictionary[GymWrapper, list[gym.Env]] = weakref.WeakKeyDictionary()


class SimTask(gym.Env):
    """What the simulators' task classes share: the episode generator and the end of an episode.

    A subclass builds ``self._env`` (the simulator's own env), sets ``max_episode_steps`` and
    ``terminate_on_success``, calls :meth:`_start_episode` first in ``reset`` and ends ``step`` with
    :meth:`_end_step`; a finished episode's ``step`` returns ``self._ended`` (its last step, reward 0)
    without simulating, so a batched evaluation leaves finished envs alone.
    """

    _env: Any
    max_episode_steps: int
    terminate_on_success: bool
    _episodes: np.random.Generator  # each instance's own, made in its __init__
    _t: int = 0
    _ended: tuple | None = None  # what step returns once the episode is over

    def _start_episode(self, seed: int | None) -> int:
        """Restart the episode generator at ``seed`` (if given), record where this episode is drawn from
        (``reset_rng_state``) and return the seed of this episode's initial state, drawn from it."""
        super().reset(seed=seed)
        if seed is not None:
            self._episodes = np.random.default_rng(seed)
        self.reset_rng_state = self._episodes.bit_generator.state
        self._t, self._ended = 0, None
        return int(self._episodes.integers(2**31 - 1))

    def _end_step(self, obs: np.ndarray, reward: float, success: bool, terminated: bool) -> tuple:
        """The step's gymnasium tuple: one more step counted, truncated at ``max_episode_steps`` unless terminated."""
        self._t += 1
        truncated = self._t >= self.max_episode_steps and not terminated
        out = obs, float(reward), terminated, truncated, {"success": np.array([success])}
        if terminated or truncated:
            self._ended = (obs, 0.0, terminated, truncated, out[4])
        return out

    def close(self):
        self._env.close()


def wrap_tasks(make: Callable[[], gym.Env], *, num_envs: int | None, seed: int | None) -> TransformedEnv:
    """One task (``num_envs=None``) or ``num_envs`` copies in a ``SyncVectorEnv``, as a TorchRL env.

    Copy ``i`` is seeded ``seed + i``. The vector env runs with autoreset disabled and
    TorchRL resets finished copies itself: under gymnasium's ``SAME_STEP`` autoreset,
    TorchRL's ``VecGymEnvTransform`` hands a later full reset the cached autoreset
    observation of copies that were done on the previous rollout's last step.
    """
    if num_envs is None:
        gym_env: Any = make()  # one env, or the vector env of copies below
        batch: tuple[int, ...] = ()
    else:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        gym_env = _SyncVectorEnv([make] * num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
        batch = (num_envs,)
    env = GymWrapper(gym_env, categorical_action_encoding=True)
    _TASKS[env] = list(gym_env.envs) if num_envs is not None else [gym_env]
    success_spec = Composite({keys.SUCCESS: Categorical(2, (*batch, 1), dtype=torch.bool)}, shape=batch)
    env.set_info_dict_reader(default_info_dict_reader([keys.SUCCESS], spec=success_spec))
    env = TransformedEnv(env, StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env


class _SyncVectorEnv(gym.vector.SyncVectorEnv):
    """gymnasium's ``SyncVectorEnv`` that may step a finished copy before its reset.

    The task classes return a finished episode's last step again without simulating
    (``MetaWorldTask.step``), so a batched evaluation (TorchRL's ``rollout(break_when_all_done=True)``)
    leaves finished copies alone while the others play on; gymnasium's vector env asserts instead.
    """

    def step(self, actions):
        self._autoreset_envs[:] = False  # autoreset is disabled: the flag only guards against stepping a finished copy
        return super().step(actions)


def tasks(env) -> list[gym.Env]:
    """The gymnasium task objects under a :func:`wrap_tasks` env, one per copy (a ``TypeError`` for any other env)."""
    found = _TASKS.get(getattr(env, "base_env", env))
    if found is None:
        raise TypeError(f"{type(env).__name__} was not built by fdtorchrl.envs.common.wrap_tasks: it has no task objects")
    return found


def episode_rng_state(env, *, at_last_reset: bool = False) -> list[dict]:
    """The episode generators' states of every copy of a :func:`wrap_tasks` env.

    With ``at_last_reset``, the states its last reset started from: a collector resets a
    finished episode's env at once, so that is where the next episode was drawn from.
    """
    return [task.reset_rng_state if at_last_reset else task._episodes.bit_generator.state for task in tasks(env)]


def seed_episodes(env, seed: int) -> bool:
    """Where ``env.set_seed(seed)`` leaves a :func:`wrap_tasks` env's episode generators (copy ``i``'s
    restarted at ``seed + i`` and its seeding reset's episode drawn), without simulating that reset:
    the next reset starts the same episodes. A task class's reset draws one episode seed,
    ``_episodes.integers(2**31 - 1)``. False (nothing done) for an env :func:`wrap_tasks` did not build."""
    try:
        copies = tasks(env)
    except TypeError:
        return False
    for i, task in enumerate(copies):
        task._episodes = np.random.default_rng(seed + i)  # pyright: ignore[reportAttributeAccessIssue]  (the task classes' own generator)
        task._episodes.integers(2**31 - 1)  # the episode the seeding reset would have played
    return True


def set_episode_rng_state(env, states: list[dict]) -> None:
    """Restore :func:`episode_rng_state`: the next episodes start where the saved ones would have."""
    copies = tasks(env)
    if len(states) != len(copies):
        raise ValueError(f"{len(states)} saved episode generators for an env with {len(copies)} copies")
    for task, state in zip(copies, states):
        task._episodes.bit_generator.state = state  # pyright: ignore[reportAttributeAccessIssue]  (the task classes' own generator)
