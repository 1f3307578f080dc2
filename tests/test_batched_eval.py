"""In-process evaluation through TorchRL's Evaluator: each copy's first episode, the same initial states, finished copies left alone."""
import itertools

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType

from conftest import LinearFieldPolicy
from fdtorchrl import keys
from fdtorchrl.collection import make_collector
from fdtorchrl.data.chunks import episode_segments
from fdtorchrl.envs import TaskEnv
from fdtorchrl.envs.common import seed_episodes
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.evaluation import Evaluation, _result
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from user_env import PointEnv


def _zero_noise_actor(base):
    zeros = TensorDictModule(lambda obs: torch.zeros(obs.shape[0], *base.noise_shape), in_keys=[keys.OBS], out_keys=[keys.NOISE])
    return SteeredPolicy(base, zeros)  # deterministic: the same chunk for the same observation


def _collector_path(env, actor, *, seed, max_steps):
    """The evaluation before the Evaluator: a collector runs every copy max_steps steps (resetting finished ones)."""
    env.set_seed(seed)
    collector = make_collector(env, ChunkExecutor(actor, execute_steps=2), backend="direct", frames_per_batch=env.batch_size.numel() * max_steps,
                               trajs_per_batch=None, total_frames=-1, exploration_type=ExplorationType.DETERMINISTIC)
    try:
        rollout = next(iter(collector))
        first = {b: stop for b, _, stop, _ in reversed(episode_segments(rollout)) if b < rollout.shape[0]}  # each copy's first end
        return _result(rollout, None, 0.0), sum(first.values())
    finally:
        collector.shutdown(close_env=False)


def test_seeding_without_the_reset_starts_the_same_episodes_as_set_seed(metaworld_base):
    make = DeploymentEnv(TaskEnv("assembly-v3", max_episode_steps=5), metaworld_base, num_envs=3)
    a, b = make(), make()
    a.set_seed(7)
    assert seed_episodes(b, 7)
    assert torch.equal(a.reset().get(keys.OBS), b.reset().get(keys.OBS))
    assert not seed_episodes(DeploymentEnv(PointEnv, metaworld_base)(), 7)  # not a built-in task env: set_seed it is


def test_each_copy_plays_its_first_episode_as_the_collector_did_and_the_finished_ones_wait(metaworld_base):
    horizons = itertools.count(3, 2)  # copies of different horizons: the first ones finish while the last plays on
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
    actor = _zero_noise_actor(base)
    env_fn = lambda: PointEnv(horizon=next(horizons))  # noqa: E731
    evaluation = Evaluation(env_fn, base, episodes=3, seed=0, execute_steps=2, max_steps=9)
    result = evaluation.run(actor)
    before, first_steps = _collector_path(evaluation.env, actor, seed=0, max_steps=9)
    assert result.env_steps == first_steps < 3 * 9  # only the first episodes' steps: nothing after a copy finished
    assert len(set(before.returns)) == 3  # episodes of different lengths
    assert result.successes == before.successes and result.returns == before.returns
    assert evaluation.run(actor).returns == result.returns  # the same episodes at every run
    evaluation.close()


def test_a_metaworld_evaluation_stops_when_every_copy_finished(metaworld_base):
    actor = _zero_noise_actor(metaworld_base)
    evaluation = Evaluation(TaskEnv("assembly-v3", max_episode_steps=6), metaworld_base, episodes=2, seed=3, execute_steps=2, max_steps=14)
    result = evaluation.run(actor)
    before, _ = _collector_path(evaluation.env, actor, seed=3, max_steps=14)
    assert result.env_steps == 2 * 6 and result.returns == before.returns and result.successes == before.successes
    evaluation.close()
