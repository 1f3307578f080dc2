"""The noise-space view of an env (DSRL): the action is the base policy's noise, bounded by tanh.

``make_noise_space_env(task, base)`` wraps the unbatched env of ``task`` (:func:`~fdtorchrl.envs.make_env`) with
TorchRL transforms, outermost first on the action path:

1. :class:`NoiseToChunk`: the policy's action ``w`` (``[H * A]``, in
   ``[-bound, bound]``) becomes the chunk ``base.sample(s, w)``, of which the
   first ``execute_steps`` actions are kept, clamped into the env's action bounds
   (:class:`~fdtorchrl.bounds.ActionBounds`, read from the action spec it replaces);
2. TorchRL's ``MultiAction``: plays those actions one env step each, stops at a
   done, and sums the rewards of the executed steps;
3. TorchRL's ``SuccessReward`` (``reward="success"``, DSRL's sparse task
   reward): the per-step reward is 1 on success, 0 otherwise.

One step of this env is one chunk of the action-space env, the same chunk
:class:`~fdtorchrl.policies.steered.ChunkExecutor` executes there.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded
from torchrl.envs import Compose, MultiAction, TransformedEnv
from torchrl.envs.transforms import SuccessReward, Transform

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.envs.tasks import make_env
from fdtorchrl.policies.base import GenerativePolicy


class NoiseToChunk(Transform):
    """Inverse-path transform: ``"action"`` noise ``[*B, H * A]`` -> ``"action"`` chunk ``[*B, E, A]``.

    The executed actions are clamped into the env's action bounds: ``action_bounds``, else those of
    the action spec this transform replaces (its parent env's, read at the first call).

    Args:
        base: the frozen base policy.
        execute_steps: actions ``E`` of each chunk passed on to the env.
        bound: the noise action spec is ``[-bound, bound]^(H * A)``.
        action_bounds: the env's action bounds (``None``: its parent's action spec's).
    """

    def __init__(self, base: GenerativePolicy, *, execute_steps: int, bound: float = 1.5, action_bounds: ActionBounds | None = None):
        super().__init__(in_keys_inv=[keys.ACTION], out_keys_inv=[keys.ACTION])
        h, a = base.noise_shape
        if not 1 <= execute_steps <= h:
            raise ValueError(f"execute_steps must be in [1, H={h}], got {execute_steps}")
        if not bound > 0:
            raise ValueError(f"bound must be > 0, got {bound}")
        self.base, self.execute_steps, self.bound, self.action_bounds = base, execute_steps, bound, action_bounds

    def _bounds(self) -> ActionBounds:
        if self.action_bounds is None:
            if self.parent is None:
                raise RuntimeError("NoiseToChunk clamps to the env's action bounds: append it to an env, or pass action_bounds=")
            self.action_bounds = ActionBounds.of_env(self.parent)  # the action spec as this transform receives it
        return self.action_bounds

    @torch.no_grad()
    def _inv_call(self, td: TensorDictBase) -> TensorDictBase:
        noise = td.get(keys.ACTION)
        shape = (*noise.shape[:-1], *self.base.noise_shape)
        chunk = self.base.sample(td.get(keys.OBS), noise.reshape(shape))
        td.set(keys.ACTION, self._bounds().clamp(chunk[..., : self.execute_steps, :]))
        return td

    def transform_input_spec(self, input_spec):
        action_spec = input_spec["full_action_spec"]
        d = self.base.noise_shape[0] * self.base.noise_shape[1]
        action_spec[keys.ACTION] = Bounded(-self.bound, self.bound, (*input_spec.shape, d), dtype=torch.float32, device=input_spec.device)
        input_spec["full_action_spec"] = action_spec
        return input_spec


def make_noise_space_env(
    task: str,
    base: GenerativePolicy,
    *,
    execute_steps: int = 4,
    bound: float = 1.5,
    reward: str = "success",
    seed: int | None = None,
    max_episode_steps: int = 300,
) -> TransformedEnv:
    """The DSRL env over MetaWorld ``task``: action = noise of ``base``, one step = one executed chunk.

    Args:
        task: MetaWorld v3 task.
        base: the frozen base policy.

    Keyword Args:
        execute_steps: actions of each chunk executed per step.
        bound: noise bound (DSRL's default 1.5).
        reward: ``"success"`` (sparse, DSRL's default) or ``"dense"`` (the env's own reward: MetaWorld's is shaped, Lift's is sparse).
        seed: seeds the episode generator.
        max_episode_steps: horizon in env steps (not chunks).
    """
    if reward not in ("success", "dense"):
        raise ValueError(f"reward must be 'success' or 'dense', got {reward!r}")
    env = make_env(task, seed=seed, max_episode_steps=max_episode_steps)
    per_step = [SuccessReward(success_key=keys.SUCCESS)] if reward == "success" else []
    # append_transform extends make_env's TransformedEnv in place (wrapping it again would nest TransformedEnvs)
    return env.append_transform(Compose(*per_step, MultiAction(reward_aggregation="sum"), NoiseToChunk(base, execute_steps=execute_steps, bound=bound)))


class NoiseSpaceGym(gym.Env):
    """The same noise-space env as a plain gymnasium env, for RL libraries outside TorchRL (e.g. SB3).

    ``step(w)`` runs ``base.sample(s, w)`` and plays its first ``execute_steps``
    actions on a :class:`~fdtorchrl.envs.metaworld.MetaWorldTask`, stopping at a
    done, with the reward summed over the executed steps (``"success"``: 1 on
    success). With ``normalize_obs`` the observations are passed through the
    base's own normaliser (what our DSRL's networks see first). ``conditioning`` (a generalist
    base's task one-hot, any vector) is appended to every observation, as
    :class:`~fdtorchrl.envs.conditioning.AppendConditioning` appends it to a TorchRL env's.
    """

    metadata: dict = {"render_modes": []}

    def __init__(
        self, task: str, base: GenerativePolicy, *, execute_steps: int = 4, bound: float = 1.5, reward: str = "success", max_episode_steps: int = 300, normalize_obs: bool = False, conditioning=None
    ):
        from fdtorchrl.envs.metaworld import MetaWorldTask

        if reward not in ("success", "dense"):
            raise ValueError(f"reward must be 'success' or 'dense', got {reward!r}")
        self.task = MetaWorldTask(task, max_episode_steps=max_episode_steps)
        self.base, self.execute_steps, self.reward, self.normalize_obs = base, execute_steps, reward, normalize_obs
        d = base.noise_shape[0] * base.noise_shape[1]
        space = self.task.observation_space
        self.conditioning = None if conditioning is None else np.asarray(conditioning, dtype=space.dtype).ravel()
        if self.conditioning is not None:
            space = gym.spaces.Box(np.concatenate([space.low, self.conditioning]), np.concatenate([space.high, self.conditioning]), dtype=space.dtype)
        self.observation_space = space
        self.action_space = gym.spaces.Box(-bound, bound, (d,), np.float32)
        box = self.task.action_space
        assert isinstance(box, gym.spaces.Box)
        self.action_bounds = ActionBounds(torch.from_numpy(box.low), torch.from_numpy(box.high))  # the task's own
        self._obs: np.ndarray | None = None
        self.env_steps = 0  # env steps executed so far

    def _conditioned(self, obs: np.ndarray) -> np.ndarray:
        return obs if self.conditioning is None else np.concatenate([obs, self.conditioning])

    def _out(self, obs: np.ndarray) -> np.ndarray:
        if not self.normalize_obs:
            return obs
        with torch.no_grad():
            return self.base.obs_norm(torch.from_numpy(obs)).numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.task.reset(seed=seed)
        self._obs = self._conditioned(obs)
        return self._out(self._obs), info

    @torch.no_grad()
    def step(self, action):
        noise = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, *self.base.noise_shape)
        chunk = self.action_bounds.clamp(self.base.sample(torch.from_numpy(self._obs)[None], noise)[0, : self.execute_steps]).numpy()
        total, terminated, truncated, info = 0.0, False, False, {}
        for a in chunk:
            obs, r, terminated, truncated, info = self.task.step(a)
            self._obs = self._conditioned(obs)
            self.env_steps += 1
            total += float(info["success"][0]) if self.reward == "success" else r
            if terminated or truncated:
                break
        return self._out(self._obs), total, terminated, truncated, info
