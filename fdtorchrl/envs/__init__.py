"""Environments by task name: MetaWorld v3 tasks (``"assembly-v3"``, ...) and robosuite's ``"Lift"``."""
from __future__ import annotations

from torchrl.envs import TransformedEnv

from fdtorchrl.envs.robosuite import ROBOSUITE_TASKS

__all__ = ["ROBOSUITE_TASKS", "NoiseSpaceGym", "NoiseToChunk", "make_env", "make_noise_space_env"]


def make_env(task: str, **kwargs) -> TransformedEnv:
    """The TorchRL env of ``task``: :func:`~fdtorchrl.envs.robosuite.make_robosuite_env` for a
    robosuite task, else :func:`~fdtorchrl.envs.metaworld.make_metaworld_env`; ``kwargs`` are theirs
    (``num_envs``, ``seed``, ``max_episode_steps``, ``terminate_on_success``)."""
    if task in ROBOSUITE_TASKS:
        from fdtorchrl.envs.robosuite import make_robosuite_env

        return make_robosuite_env(task, **kwargs)
    from fdtorchrl.envs.metaworld import make_metaworld_env

    return make_metaworld_env(task, **kwargs)


# The noise-space env builds on make_env, so it is imported once make_env exists.
from fdtorchrl.envs.noise_space import NoiseSpaceGym, NoiseToChunk, make_noise_space_env  # noqa: E402
