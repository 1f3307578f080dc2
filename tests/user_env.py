"""A user's own env and operator, written as a user of the library would: a point that must reach its goal.

Nothing here comes from fdtorchrl's envs: a plain TorchRL ``EnvBase`` with an
``"observation"`` (position, goal), an ``"action"`` (a velocity), a ``"success"`` flag,
and a scripted operator that heads for the goal.
"""
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from fdtorchrl import keys
from fdtorchrl.operators.base import Operator


class PointEnv(EnvBase):
    """A 2-d point moved by ``0.1 * action``; success within 0.1 of the goal; truncated at ``horizon`` steps.

    ``still=True`` freezes the point and the goal: every observation is the same (for exploration tests).
    """

    def __init__(self, horizon: int = 30, still: bool = False):
        super().__init__()
        self.horizon, self.still = horizon, still
        self.observation_spec = Composite(
            observation=Unbounded(shape=(4,)), success=Categorical(2, shape=(1,), dtype=torch.bool), t=Unbounded(shape=(1,), dtype=torch.long)
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))
        self.rng = torch.Generator().manual_seed(0)

    def _reset(self, td):
        pos = torch.zeros(2) if self.still else torch.rand(2, generator=self.rng) * 2 - 1
        goal = torch.full((2,), 0.5) if self.still else torch.rand(2, generator=self.rng) * 2 - 1
        return TensorDict({keys.OBS: torch.cat([pos, goal]), keys.SUCCESS: torch.zeros(1, dtype=torch.bool), "t": torch.zeros(1, dtype=torch.long)}, [])

    def _step(self, td):
        obs, t = td.get(keys.OBS), td.get("t") + 1
        pos, goal = obs[:2], obs[2:]
        if not self.still:
            pos = pos + 0.1 * td.get(keys.ACTION).clamp(-1, 1)
        success = (pos - goal).norm() < 0.1
        return TensorDict(
            {
                keys.OBS: torch.cat([pos, goal]), "t": t, keys.SUCCESS: success.reshape(1), keys.REWARD: -(pos - goal).norm().reshape(1),
                keys.TERMINATED: success.reshape(1), keys.TRUNCATED: (t >= self.horizon) & ~success, keys.DONE: success.reshape(1) | (t >= self.horizon),
            },
            [],
        )

    def _set_seed(self, seed):
        self.rng.manual_seed(int(seed))


class GoalOperator(Operator):
    """Heads straight for the goal at full speed."""

    def act(self, obs):
        return ((obs[..., 2:] - obs[..., :2]) * 10).clamp(-1, 1)


class CameraPointEnv(EnvBase):
    """:class:`PointEnv` seen through a camera: the goal is only in the image.

    ``"observation"`` is a dict (fdtorchrl.observations): ``"state"`` (the point's position, float32 [2])
    and ``("images", camera)`` for each of ``cameras`` (uint8 [3, size, size]: the goal as a bright pixel, the
    point as a dim one; a second camera sees the scene transposed);
    the full state (position, goal) is ``"privileged_state"``, which the operator reads. A frame is
    rendered only where the step's input says ``"render"`` (or carries no such flag), and at resets;
    :attr:`renders` counts them.
    """

    def __init__(self, horizon: int = 30, size: int = 8, batch_size=(), cameras=("top",)):
        super().__init__(batch_size=batch_size)
        self.horizon, self.size, self.cameras = horizon, size, tuple(cameras)
        b = tuple(self.batch_size)
        self.observation_spec = Composite(
            {
                keys.OBS: Composite(
                    {keys.STATE: Unbounded(shape=(*b, 2)), keys.IMAGES: Composite({c: Bounded(0, 255, (*b, 3, size, size), dtype=torch.uint8) for c in self.cameras}, shape=b)}, shape=b
                ),
                keys.PRIVILEGED: Unbounded(shape=(*b, 4)),
                keys.SUCCESS: Categorical(2, shape=(*b, 1), dtype=torch.bool),
                "t": Unbounded(shape=(*b, 1), dtype=torch.long),
            },
            shape=b,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*b, 2))
        self.reward_spec = Unbounded(shape=(*b, 1))
        self.rng = torch.Generator().manual_seed(0)
        self.renders = 0
        self.frame = torch.zeros(*b, 3, size, size, dtype=torch.uint8)

    def _pixel(self, xy):
        return ((xy.clamp(-1, 1) + 1) / 2 * (self.size - 1)).round().long()

    def _render(self, full, mask):
        frame = self.frame.clone()
        for i in mask.reshape(-1).nonzero().flatten().tolist():
            img = torch.zeros(3, self.size, self.size, dtype=torch.uint8)
            pos, goal = full.reshape(-1, 4)[i, :2], full.reshape(-1, 4)[i, 2:]
            gx, gy = self._pixel(goal).tolist()
            px, py = self._pixel(pos).tolist()
            img[0, gy, gx] = 255
            img[1, py, px] = 128
            frame.view(-1, 3, self.size, self.size)[i] = img
            self.renders += 1
        self.frame = frame
        return frame

    def _obs(self, full, t, mask):
        frame = self._render(full, mask)
        views = {c: frame if i == 0 else frame.transpose(-1, -2).contiguous() for i, c in enumerate(self.cameras)}  # "side": the same scene, transposed
        return {keys.OBS: TensorDict({keys.STATE: full[..., :2].clone(), keys.IMAGES: views}, self.batch_size),
                keys.PRIVILEGED: full, "t": t}

    def _reset(self, td):
        b = tuple(self.batch_size)
        full = torch.rand(*b, 4, generator=self.rng) * 2 - 1
        everyone = torch.ones(b or (1,), dtype=torch.bool)
        return TensorDict({**self._obs(full, torch.zeros(*b, 1, dtype=torch.long), everyone), keys.SUCCESS: torch.zeros(*b, 1, dtype=torch.bool)}, self.batch_size)

    def _step(self, td):
        full, t = td.get(keys.PRIVILEGED), td.get("t") + 1
        pos = full[..., :2] + 0.1 * td.get(keys.ACTION).clamp(-1, 1)
        full = torch.cat([pos, full[..., 2:]], -1)
        render = td.get(keys.RENDER, None)
        mask = torch.ones(tuple(self.batch_size) or (1,), dtype=torch.bool) if render is None else render.reshape(tuple(self.batch_size) or (1,))
        success = ((pos - full[..., 2:]).norm(dim=-1, keepdim=True) < 0.1)
        done = success | (t >= self.horizon)
        return TensorDict({**self._obs(full, t, mask), keys.SUCCESS: success, keys.REWARD: -(pos - full[..., 2:]).norm(dim=-1, keepdim=True),
                           keys.TERMINATED: success, keys.TRUNCATED: done & ~success, keys.DONE: done}, self.batch_size)

    def _set_seed(self, seed):
        self.rng.manual_seed(int(seed))


class PrivilegedGoalOperator(Operator):
    """Heads for the goal, reading the full state (position, goal) the policy does not see."""

    def act(self, obs):
        return ((obs[..., 2:] - obs[..., :2]) * 10).clamp(-1, 1)


class TeleopPointEnv(PointEnv):
    """:class:`PointEnv` with its operator inside, as a user's teleop env would be: on the steps of ``spans``
    (``(start, stop)`` pairs of episode steps) it drives the point toward the goal itself instead of the
    policy's action, and reports each step ``"is_intervention"`` and ``"teleop_action"`` (gym-hil's keys).

    ``bad`` (``{episode: (step, action)}``, episodes counted from 1 by resets) makes it report ``action`` at
    that step of that episode instead, with the flag set: a glitching device.
    """

    def __init__(self, horizon: int = 30, still: bool = False, spans=((3, 12),), bad=None):
        super().__init__(horizon=horizon, still=still)
        self.spans, self.bad, self.episode = tuple(spans), dict(bad or {}), 0
        self.observation_spec["is_intervention"] = Categorical(2, shape=(1,), dtype=torch.bool)
        self.observation_spec["teleop_action"] = Unbounded(shape=(2,))

    def _reset(self, td):
        self.episode += 1
        out = super()._reset(td)
        out.set("is_intervention", torch.zeros(1, dtype=torch.bool))
        out.set("teleop_action", torch.zeros(2))
        return out

    def _step(self, td):
        t = int(td.get("t"))
        driven = any(a <= t < b for a, b in self.spans)
        action = GoalOperator().act(td.get(keys.OBS)) if driven else td.get(keys.ACTION)
        out = super()._step(td.clone().set(keys.ACTION, action))
        report = self.bad.get(self.episode)
        if report is not None and report[0] == t:
            driven, action = True, torch.as_tensor(report[1], dtype=torch.float32)
        out.set("is_intervention", torch.tensor([driven]))
        out.set("teleop_action", action)
        return out


class PointGym:
    """:class:`PointEnv` as a gymnasium env whose keyboard "person" takes over on the steps of ``spans``,
    reporting ``info["is_intervention"]`` and ``info["teleop_action"]`` as gym-hil's wrappers do (the executed
    action, every step), and ``info["success"]``. Built lazily so that importing this module needs no gymnasium."""

    @staticmethod
    def make(horizon: int = 30, spans=((3, 12),)):
        import gymnasium as gym
        import numpy as np

        class _PointGym(gym.Env):
            observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
            action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

            def reset(self, *, seed=None, options=None):
                super().reset(seed=seed)
                self.t = 0
                self.state = self.np_random.uniform(-1, 1, 4).astype(np.float32)
                return self.state.copy(), {}

            def step(self, action):
                driven = any(a <= self.t < b for a, b in spans)
                if driven:
                    action = np.clip((self.state[2:] - self.state[:2]) * 10, -1, 1).astype(np.float32)
                self.state[:2] += 0.1 * np.clip(action, -1, 1)
                self.t += 1
                success = bool(np.linalg.norm(self.state[:2] - self.state[2:]) < 0.1)
                info = {"is_intervention": driven, "teleop_action": np.asarray(action, dtype=np.float32), "success": np.array([success])}
                return self.state.copy(), -float(np.linalg.norm(self.state[:2] - self.state[2:])), success, self.t >= horizon, info

        return _PointGym()


def point_gym_env(horizon: int = 30, spans=((3, 12),)):
    """The TorchRL env of :class:`PointGym`: ``GymWrapper``, its intervention report read by
    :func:`fdtorchrl.operators.env_reported.read_interventions`, ``"success"`` by TorchRL's default reader."""
    from torchrl.envs import GymWrapper, default_info_dict_reader

    from fdtorchrl.operators.env_reported import read_interventions

    env = GymWrapper(PointGym.make(horizon, spans))
    env.set_info_dict_reader(default_info_dict_reader([keys.SUCCESS], spec=[Categorical(2, shape=(1,), dtype=torch.bool)]))
    return read_interventions(env)
