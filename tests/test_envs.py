import warnings

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from fdtorchrl import keys
from fdtorchrl.envs import TaskEnv
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.envs.metaworld import make_metaworld_env
from fdtorchrl.operators.scripted import MetaWorldExpert

GOAL = slice(36, 39)


def test_specs_dtype_and_success_key():
    env = make_metaworld_env("assembly-v3", seed=0, max_episode_steps=10)
    check_env_specs(env)
    td = env.rollout(10)
    assert td[keys.OBS].dtype == torch.float32
    assert (keys.NEXT, keys.SUCCESS) in td.keys(True)
    assert td[keys.NEXT, keys.TRUNCATED][-1].item()  # truncates at the configured horizon


def test_batched_env_passes_check_env_specs():
    check_env_specs(make_metaworld_env("hammer-v3", num_envs=3, seed=0, max_episode_steps=10))


def test_same_seed_same_state_distinct_seeds_distinct_states():
    env = make_metaworld_env("assembly-v3", max_episode_steps=10)
    states = {}
    for seed in (3, 4, 3, 5):
        env.set_seed(seed)
        states.setdefault(seed, []).append(env.reset()[keys.OBS])
    torch.testing.assert_close(states[3][0], states[3][1], rtol=0, atol=0)
    goals = [states[s][0][GOAL] for s in (3, 4, 5)]
    assert all((a - b).abs().max() > 1e-3 for i, a in enumerate(goals) for b in goals[i + 1 :])


def test_batched_copies_start_from_distinct_reproducible_states():
    env = make_metaworld_env("assembly-v3", num_envs=4, max_episode_steps=10)
    env.set_seed(7)
    a = env.reset()[keys.OBS]
    env.set_seed(7)
    b = env.reset()[keys.OBS]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert torch.cdist(a[:, GOAL], a[:, GOAL]).add(torch.eye(4)).min() > 1e-3


def test_scripted_expert_solves_assembly():
    env = make_metaworld_env("assembly-v3", seed=1, max_episode_steps=200)
    expert = MetaWorldExpert("assembly-v3")
    td = env.reset()
    for _ in range(200):
        td["action"] = expert.act(td[keys.OBS][None])[0]
        td = env.step(td)
        if td[keys.NEXT, keys.SUCCESS].item():
            break
        td = td["next"]
    assert td[keys.NEXT, keys.SUCCESS].item()
    assert td[keys.NEXT, keys.TERMINATED].item()  # success ends the episode by default


def test_unknown_task_is_named():
    with pytest.raises(ValueError, match="unknown MetaWorld task 'assembly-v9'"):
        make_metaworld_env("assembly-v9")


def test_every_metaworld_task_has_a_scripted_operator():
    from fdtorchrl.envs.metaworld import metaworld_task_names

    names = metaworld_task_names()
    assert len(names) == 50
    for task in names:
        assert MetaWorldExpert(task).act(torch.zeros(2, 39)).shape == (2, 4)


def test_set_seed_restores_initial_states_after_copies_finished_at_different_times():
    """Regression: with gymnasium's SAME_STEP autoreset, TorchRL's VecGymEnvTransform returned the
    cached autoreset observation of copies that were done on the previous rollout's last step,
    so a later evaluation saw other initial states than the first one."""
    from tensordict.nn import TensorDictModule

    from fdtorchrl.operators.scripted import MetaWorldExpert

    env = make_metaworld_env("hammer-v3", num_envs=3, max_episode_steps=300)
    expert = MetaWorldExpert("hammer-v3")
    policy = TensorDictModule(expert.act, in_keys=[keys.OBS], out_keys=[keys.ACTION])
    env.set_seed(3)
    first = env.reset().get(keys.OBS).clone()
    rollout = env.rollout(130, policy, break_when_any_done=False)
    done_steps = [rollout.get((keys.NEXT, keys.DONE))[i].flatten().nonzero().flatten().tolist() for i in range(3)]
    assert len({tuple(s) for s in done_steps}) > 1 and all(done_steps)  # the copies finished at different steps
    env.set_seed(3)
    assert torch.equal(env.reset().get(keys.OBS), first)


@pytest.mark.slow
def test_lift_env_specs_seeding_and_scripted_expert():
    pytest.importorskip("robosuite", reason="robosuite is in the [robosuite] extra, which the README's install includes")
    from fdtorchrl.envs import make_env
    from fdtorchrl.envs.robosuite import OBS_DIM
    from fdtorchrl.operators.scripted import scripted_expert

    env = make_env("Lift", num_envs=3, max_episode_steps=80)
    check_env_specs(env)
    other = make_env("Lift", num_envs=3, max_episode_steps=80)  # another instance: the same cube, the same states
    env.set_seed(5)
    other.set_seed(5)
    a, b = env.reset()[keys.OBS], other.reset()[keys.OBS]
    assert a.shape == (3, OBS_DIM) and a.dtype == torch.float32
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    cubes = a[:, 7:9]  # cube x, y: distinct per copy
    assert torch.cdist(cubes, cubes).add(torch.eye(3)).min() > 1e-3
    # the scripted expert lifts the cube in every one of these episodes (LiftExpert: 30 / 30 over seeds 0-29)
    rollout = env.rollout(80, _act_with(scripted_expert("Lift")), break_when_any_done=False)
    lifted = rollout[keys.NEXT, keys.SUCCESS].reshape(3, -1).any(1)
    assert lifted.all()
    assert rollout[keys.NEXT, keys.TERMINATED].reshape(3, -1).any(1).all()  # success ends the episode


def _act_with(operator):
    def policy(td):
        td[keys.ACTION] = operator.act(td[keys.OBS])
        return td

    return policy


@pytest.mark.slow
def test_an_in_process_evaluation_of_lift_runs_again_on_the_same_envs():
    # TorchRL's collector closes its env once it reaches total_frames, and a closed robosuite env has no sim:
    # the second evaluation of a session used to fail with "'NoneType' object has no attribute 'reset'"
    pytest.importorskip("robosuite", reason="robosuite is in the [robosuite] extra, which the README's install includes")
    from fdtorchrl.envs import TaskEnv
    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.diffusion import DDIMPolicy
    from fdtorchrl.policies.flow_matching import FlowMatchingConfig
    from fdtorchrl.policies.steered import SteeredPolicy

    base = DDIMPolicy(FlowMatchingConfig(obs_dim=17, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1))
    evaluation = Evaluation(TaskEnv("Lift", max_episode_steps=6), base, episodes=2, seed=0, execute_steps=2, max_steps=6)
    try:
        runs = [evaluation.run(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0)))) for _ in range(3)]
    finally:
        evaluation.close()
    assert [r.env_steps for r in runs] == [12, 12, 12]


def test_deployment_env_extends_a_batched_factory_env_flat(metaworld_base):
    """The evaluator's path: ``TaskEnv.batched`` builds a TransformedEnv, which DeploymentEnv extends in place."""
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="Nested TransformedEnvs")
        env = DeploymentEnv(TaskEnv("assembly-v3", max_episode_steps=5), metaworld_base, num_envs=2, seed=0)()
    assert not isinstance(env.base_env, TransformedEnv) and env.batch_size == (2,)
    check_env_specs(env)
