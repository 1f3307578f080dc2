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
