"""DSRL's noise-space env and the transitions DSRL derives from ordinary rollouts."""
import warnings

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from fdtorchrl import keys
from fdtorchrl.data.chunks import chunk_transitions
from fdtorchrl.envs.metaworld import make_metaworld_env
from fdtorchrl.envs.noise_space import make_noise_space_env
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy


class _FixedNoise(TensorDictModuleBase):
    def __init__(self, noise):
        super().__init__()
        self.noise, self.in_keys, self.out_keys = noise, [keys.OBS], [keys.NOISE]

    def forward(self, td):
        td.set(keys.NOISE, self.noise.expand(*td.batch_size, *self.noise.shape))
        return td


def test_noise_space_env_passes_specs_and_steps_one_chunk_per_action(metaworld_base):
    base = metaworld_base
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="Nested TransformedEnvs")  # built flat, not wrapped twice
        env = make_noise_space_env("assembly-v3", base, execute_steps=3, seed=0, max_episode_steps=12)
    assert not isinstance(env.base_env, TransformedEnv)
    check_env_specs(env)
    spec = env.action_spec
    assert spec.shape == (16,) and float(spec.space.low.min()) == -1.5 and float(spec.space.high.max()) == 1.5
    rollout = env.rollout(10)
    assert rollout.get((keys.NEXT, keys.STEP_COUNT)).flatten().tolist() == [3, 6, 9, 12]  # 4 chunks fill 12 steps
    with pytest.raises(ValueError, match="execute_steps must be in \\[1, H=4\\], got 5"):
        make_noise_space_env("assembly-v3", base, execute_steps=5)


@pytest.mark.parametrize("reward", ["success", "dense"])
def test_chunk_transitions_match_the_noise_space_env(reward, metaworld_base):
    base = metaworld_base
    noise = torch.randn(4, 4, generator=torch.Generator().manual_seed(1)).clamp(-1.5, 1.5)
    action_env = make_metaworld_env("assembly-v3", num_envs=1, seed=5, max_episode_steps=16)
    rollout = action_env.rollout(16, ChunkExecutor(SteeredPolicy(base, _FixedNoise(noise)), execute_steps=4), break_when_any_done=True)
    derived = chunk_transitions(rollout, reward=reward)

    noise_env = make_noise_space_env("assembly-v3", base, execute_steps=4, seed=5, max_episode_steps=16, reward=reward)
    direct = noise_env.rollout(4, TensorDictModule(lambda o: noise.flatten().expand(*o.shape[:-1], 16), in_keys=[keys.OBS], out_keys=[keys.ACTION]))
    assert derived.batch_size[0] == direct.batch_size[0] == 4
    torch.testing.assert_close(derived.get(keys.ACTION), direct.get(keys.ACTION))
    torch.testing.assert_close(derived.get(keys.OBS), direct.get(keys.OBS))
    for key in (keys.OBS, keys.REWARD, keys.DONE, keys.TRUNCATED):
        torch.testing.assert_close(derived.get((keys.NEXT, key)), direct.get((keys.NEXT, key)))


def test_gym_noise_space_env_appends_the_conditioning_the_base_reads():
    from fdtorchrl.envs.noise_space import NoiseSpaceGym

    torch.manual_seed(0)
    base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=41, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()
    seen = []
    sample = base.sample
    base.sample = lambda obs, noise: seen.append(obs.clone()) or sample(obs, noise)
    env = NoiseSpaceGym("assembly-v3", base, max_episode_steps=16, conditioning=[0.0, 1.0])
    obs, _ = env.reset(seed=5)
    assert env.observation_space.shape == (41,) and env.observation_space.contains(obs) and obs[-2:].tolist() == [0.0, 1.0]
    obs, *_ = env.step(np.zeros(16, dtype=np.float32))
    assert obs.shape == (41,) and obs[-2:].tolist() == [0.0, 1.0]
    assert len(seen) == 1 and seen[0].shape == (1, 41) and seen[0][0, -2:].tolist() == [0.0, 1.0]


def test_gym_noise_space_env_gives_the_same_transitions(metaworld_base):
    from fdtorchrl.envs.noise_space import NoiseSpaceGym

    base = metaworld_base
    noise = torch.randn(16, generator=torch.Generator().manual_seed(2)).clamp(-1.5, 1.5)
    torchrl_env = make_noise_space_env("assembly-v3", base, seed=5, max_episode_steps=16, reward="dense")
    direct = torchrl_env.rollout(4, TensorDictModule(lambda o: noise.expand(*o.shape[:-1], 16), in_keys=[keys.OBS], out_keys=[keys.ACTION]))
    gym_env = NoiseSpaceGym("assembly-v3", base, max_episode_steps=16, reward="dense")
    gym_env.reset(seed=5)  # TorchRL's set_seed resets once; the rollout's reset is the next episode
    obs, _ = gym_env.reset()
    torch.testing.assert_close(torch.from_numpy(obs), direct.get(keys.OBS)[0])
    for t in range(4):
        obs, reward, terminated, truncated, _ = gym_env.step(noise.numpy())
        torch.testing.assert_close(torch.from_numpy(obs), direct.get((keys.NEXT, keys.OBS))[t])
        assert reward == pytest.approx(float(direct.get((keys.NEXT, keys.REWARD))[t]), rel=1e-5)
    assert truncated and not terminated
