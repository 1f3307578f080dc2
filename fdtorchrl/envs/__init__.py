"""Environments by task name: MetaWorld v3 tasks (``"assembly-v3"``, ...) and robosuite's ``"Lift"``."""
from __future__ import annotations

from torchrl.envs import TransformedEnv

from fdtorchrl.envs.robosuite import ROBOSUITE_TASKS


def make_env(task: str, **kwargs) -> TransformedEnv:
    """The TorchRL env of ``task``: :func:`~fdtorchrl.envs.robosuite.make_robosuite_env` for a
    robosuite task, else :func:`~fdtorchrl.envs.metaworld.make_metaworld_env`; ``kwargs`` are theirs
    (``num_envs``, ``seed``, ``max_episode_steps``, ``terminate_on_success``)."""
    if task in ROBOSUITE_TASKS:
        from fdtorchrl.envs.robosuite import make_robosuite_env

        return make_robosuite_env(task, **kwargs)
    from fdtorchrl.envs.metaworld import make_metaworld_env

    return make_metaworld_env(task, **kwargs)
