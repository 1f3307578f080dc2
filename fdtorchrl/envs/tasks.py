"""The envs of task names: :data:`ENVS`, :func:`make_env`, :func:`task_names`, :class:`TaskEnv`.

A task is a name in :data:`ENVS` (robosuite's and gym-hil's tasks, and a user's or a plugin's), or else one of
MetaWorld v3's, the default suite. Register an env of your own with its scripted expert (what the
``"scripted"`` operator and pretraining's demos use)::

    @ENVS.register("reach2d-v0", expert=GoalOperator)
    def make_reach2d(*, max_episode_steps=300, **kwargs):
        return TransformedEnv(ReachEnv(horizon=max_episode_steps), ...)

The factory is called with ``max_episode_steps`` (and ``cameras``, ``image_size`` when a pixel base asks
for them); ``num_envs`` copies are a :class:`~torchrl.envs.SerialEnv` of it, unless it was registered
with ``batched=True`` (then it takes ``num_envs`` itself). ``expert`` is a zero-argument callable
(an :class:`~fdtorchrl.operators.base.Operator` class) or its ``"module:attribute"`` name.
"""

from __future__ import annotations

import functools

from torchrl.envs import SerialEnv, TransformedEnv

from fdtorchrl import keys
from fdtorchrl.envs.hil import GYM_HIL_TASKS
from fdtorchrl.envs.robosuite import ROBOSUITE_TASKS
from fdtorchrl.registry import Registry

#: envs by task name: ``@ENVS.register(task, expert=...)`` on a factory ``(**kwargs) -> EnvBase``.
ENVS: Registry = Registry("env", name="ENVS")


def _robosuite(task: str, **kwargs) -> TransformedEnv:
    from fdtorchrl.envs.robosuite import make_robosuite_env

    return make_robosuite_env(task, **kwargs)


for _task in ROBOSUITE_TASKS:
    ENVS.register(_task, functools.partial(_robosuite, _task), expert="fdtorchrl.operators.scripted:LiftExpert", batched=True, fps=20)

#: MetaWorld v3's control rate: 5 MuJoCo steps of 2.5 ms per env step
METAWORLD_FPS = 80


def _gym_hil(task: str, **kwargs) -> TransformedEnv:
    from fdtorchrl.envs.hil import make_gym_hil_env

    return make_gym_hil_env(task, **kwargs)


_GYM_HIL_EXPERTS = {"gym_hil/PandaPickCubeBase-v0": "PickCubeExpert", "gym_hil/PandaArrangeBoxesBase-v0": "ArrangeBoxesExpert"}
for _task in GYM_HIL_TASKS:
    ENVS.register(_task, functools.partial(_gym_hil, _task), expert=f"fdtorchrl.operators.scripted:{_GYM_HIL_EXPERTS[_task]}", batched=True)


def make_env(task: str, **kwargs) -> TransformedEnv:
    """The TorchRL env of ``task``: its factory in :data:`ENVS` (robosuite's
    :func:`~fdtorchrl.envs.robosuite.make_robosuite_env` for its tasks, gym-hil's
    :func:`~fdtorchrl.envs.hil.make_gym_hil_env`), else
    :func:`~fdtorchrl.envs.metaworld.make_metaworld_env`; ``kwargs`` are theirs (``num_envs``, ``seed``,
    ``max_episode_steps``, ``terminate_on_success``, and ``cameras``, ``image_size`` for a camera
    observation: :mod:`fdtorchrl.envs.cameras`)."""
    if task in ENVS:
        factory, num_envs = ENVS[task], kwargs.get("num_envs")
        if num_envs is None or ENVS.meta(task).get("batched"):
            return factory(**kwargs)
        rest = {k: v for k, v in kwargs.items() if k != "num_envs"}
        return SerialEnv(num_envs, functools.partial(factory, **rest))
    from fdtorchrl.envs.metaworld import make_metaworld_env

    return make_metaworld_env(task, **kwargs)


def task_fps(task: str) -> int | None:
    """Env steps per second of ``task`` (what a LeRobotDataset records as ``fps``): the ``fps`` it was registered
    with (robosuite's tasks: 20, their ``control_freq``), MetaWorld's 80; ``None`` for an env that gives none."""
    if task in ENVS:
        return ENVS.meta(task).get("fps")
    return METAWORLD_FPS if task in task_names() else None


def task_names() -> list[str]:
    """Every task :func:`make_env` builds: those of :data:`ENVS` (robosuite's, a user's), then MetaWorld v3's (empty without MetaWorld)."""
    try:
        from fdtorchrl.envs.metaworld import metaworld_task_names

        metaworld = metaworld_task_names()
    except ImportError:
        metaworld = []
    return [*ENVS, *metaworld]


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

            if not isinstance(env, TransformedEnv):
                env = TransformedEnv(env)
            key = (keys.OBS, keys.STATE) if self.cameras else keys.OBS
            env.append_transform(AppendConditioning(self.conditioning, key=key))
        return env

    def __repr__(self) -> str:
        cond = "" if self.conditioning is None else f", conditioning=[{len(self.conditioning)} values]"
        cams = f", cameras={self.cameras!r}, image_size={self.image_size}" if self.cameras else ""
        return f"TaskEnv({self.task!r}, max_episode_steps={self.max_episode_steps}{cond}{cams})"
