"""Environments by task name: MetaWorld v3 tasks (``"assembly-v3"``, ...) and robosuite's ``"Lift"``."""
from __future__ import annotations

from torchrl.envs import TransformedEnv

from fdtorchrl import keys
from fdtorchrl.envs.robosuite import ROBOSUITE_TASKS

__all__ = ["ROBOSUITE_TASKS", "NoiseSpaceGym", "NoiseToChunk", "TaskEnv", "make_env", "make_noise_space_env", "task_names"]


def make_env(task: str, **kwargs) -> TransformedEnv:
    """The TorchRL env of ``task``: :func:`~fdtorchrl.envs.robosuite.make_robosuite_env` for a
    robosuite task, else :func:`~fdtorchrl.envs.metaworld.make_metaworld_env`; ``kwargs`` are theirs
    (``num_envs``, ``seed``, ``max_episode_steps``, ``terminate_on_success``, and ``cameras``,
    ``image_size`` for a camera observation: :mod:`fdtorchrl.envs.cameras`)."""
    if task in ROBOSUITE_TASKS:
        from fdtorchrl.envs.robosuite import make_robosuite_env

        return make_robosuite_env(task, **kwargs)
    from fdtorchrl.envs.metaworld import make_metaworld_env

    return make_metaworld_env(task, **kwargs)


def task_names() -> list[str]:
    """Every task :func:`make_env` builds: robosuite's, then MetaWorld v3's (empty without MetaWorld)."""
    try:
        from fdtorchrl.envs.metaworld import metaworld_task_names

        metaworld = metaworld_task_names()
    except ImportError:
        metaworld = []
    return [*ROBOSUITE_TASKS, *metaworld]


class TaskEnv:
    """The env factory of a task name, picklable for collector workers: ``TaskEnv("hammer-v3")()``.

    ``batched(n)`` builds ``n`` copies in one vector env (faster than a ``SerialEnv`` of
    wrappers); :class:`~fdtorchrl.envs.deployment.DeploymentEnv` uses it. ``conditioning``
    (a vector, e.g. the task's one-hot of a generalist base's
    :class:`~fdtorchrl.envs.conditioning.TaskSet`) is appended to ``"observation"``
    (:class:`~fdtorchrl.envs.conditioning.AppendConditioning`), or to ``("observation", "state")``
    with cameras. ``cameras`` (e.g.
    ``("corner",)``) makes the observation a dict of proprioception and ``image_size``
    pixel images (:mod:`fdtorchrl.envs.cameras`); ``()`` is the vector env.
    """

    def __init__(self, task: str, *, max_episode_steps: int = 300, conditioning=None, cameras=(), image_size: int = 64):
        self.task, self.max_episode_steps = task, max_episode_steps
        self.conditioning = None if conditioning is None else tuple(float(x) for x in conditioning)
        if isinstance(cameras, str):
            raise ValueError(f"cameras must be a sequence of camera names, got the string {cameras!r}; write ({cameras!r},)")
        self.cameras, self.image_size = tuple(cameras), int(image_size)

    def __call__(self) -> TransformedEnv:
        return self._conditioned(make_env(self.task, max_episode_steps=self.max_episode_steps, **self._camera_kwargs()))

    def batched(self, num_envs: int) -> TransformedEnv:
        return self._conditioned(make_env(self.task, num_envs=num_envs, max_episode_steps=self.max_episode_steps, **self._camera_kwargs()))

    def _camera_kwargs(self) -> dict:
        return {"cameras": self.cameras, "image_size": self.image_size} if self.cameras else {}

    def _conditioned(self, env: TransformedEnv) -> TransformedEnv:
        if self.conditioning is not None:
            from fdtorchrl.envs.conditioning import AppendConditioning

            key = (keys.OBS, keys.STATE) if self.cameras else keys.OBS
            env.append_transform(AppendConditioning(self.conditioning, key=key))
        return env

    def __repr__(self) -> str:
        cond = "" if self.conditioning is None else f", conditioning=[{len(self.conditioning)} values]"
        cams = f", cameras={self.cameras!r}, image_size={self.image_size}" if self.cameras else ""
        return f"TaskEnv({self.task!r}, max_episode_steps={self.max_episode_steps}{cond}{cams})"


# The noise-space env builds on make_env, so it is imported once make_env exists.
from fdtorchrl.envs.noise_space import NoiseSpaceGym, NoiseToChunk, make_noise_space_env  # noqa: E402
