"""``Session.create`` checks what the algorithm and the collectors will need, before any file; the docs'
bring-your-own-gymnasium recipe runs as written, and its velocity example takes a scalar or a ``[B]`` time."""
import numpy as np
import pytest
import torch
from torchrl.data import Categorical, Unbounded
from torchrl.envs import GymWrapper, default_info_dict_reader

from conftest import LinearFieldPolicy
from docs_blocks import doc_block
from fdtorchrl import keys
from fdtorchrl.algorithms.base import check_base
from fdtorchrl.envs.deployment import check_env_step
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.policies.world_action import WorldActionConfig, WorldActionModel
from fdtorchrl.session import Session
from user_env import GoalOperator, PointEnv

RECIPE_PAGE = "how-to/own-base-and-env.md"


def readme_block(marker: str, name: str) -> dict:
    """Run the docs' python block after ``<!-- marker -->`` (docs/how-to/own-base-and-env.md) as a module named ``name``; returns its globals."""
    scope: dict = {"__name__": name}
    exec(compile(doc_block(RECIPE_PAGE, marker), f"docs/{RECIPE_PAGE}", "exec"), scope)  # noqa: S102  (our own docs)
    return scope


def point_config(tmp_path, **overrides) -> ExperimentConfig:
    settings = dict(task="point", episodes=1, eval_every=1, eval_episodes=1, max_episode_steps=10, run_dir=str(tmp_path / "run"), progress=False, logger="")
    return ExperimentConfig(**{**settings, **overrides})


@pytest.mark.parametrize("algorithm", ["sft", "lora_dagger"])
def test_an_algorithm_that_trains_with_the_bases_loss_refuses_a_base_without_one_before_any_file(tmp_path, algorithm):
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)  # the contract's abstract methods only
    with pytest.raises(TypeError, match=rf"^algorithm '{algorithm}' needs the base's 'training_loss' \(.*\); LinearFieldPolicy does not define it$"):
        Session.create(point_config(tmp_path, algorithm=algorithm), base=base, env_fn=PointEnv, operator=GoalOperator())
    assert not (tmp_path / "run").exists()


def test_check_base_accepts_the_families_that_define_what_an_algorithm_needs_and_refuses_a_removed_loss():
    flow = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=4, action_dim=2, horizon=4, hidden=8, depth=1, cond_dim=8))
    for algorithm in ("sft", "lora_dagger", "flowdagger", "dsrl"):
        check_base(algorithm, flow)
    check_base("flowdagger", LinearFieldPolicy(rate=-1.0))  # needs nothing past the contract
    wam = WorldActionModel(WorldActionConfig(obs_dim=4, action_dim=2, channels=4, hidden=8, depth=1, cond_dim=8))
    with pytest.raises(TypeError, match="algorithm 'sft' needs the base's 'training_loss'.*WorldActionModel does not define it"):
        check_base("sft", wam)


class FloatSuccessSpec(PointEnv):
    """Declares ``"success"`` as a float."""

    def __init__(self):
        super().__init__()
        spec = self.observation_spec.clone()
        spec[keys.SUCCESS] = Unbounded(shape=(1,))
        self.observation_spec = spec


class Float64Observation(PointEnv):
    """Steps to float64 observations (its spec says float32)."""

    def _step(self, td):
        return super()._step(td).apply(lambda x: x.double() if x.dtype == torch.float32 else x)


class ScalarSuccess(PointEnv):
    """Reports ``"success"`` as a bool of shape [] (its spec says [1])."""

    def _step(self, td):
        out = super()._step(td)
        return out.set(keys.SUCCESS, out.get(keys.SUCCESS).reshape(()))


@pytest.mark.parametrize("env_fn, message", [
    (FloatSuccessSpec, r"the env of env_fn's 'success' spec is torch.float32 of shape \[1\], expected torch.bool of shape \[1\]"),
    (Float64Observation, r"the env of env_fn's 'observation' after its first step is torch.float64 of shape \[4\], but its spec says torch.float32 of shape \[4\]"),
    (ScalarSuccess, r"the env of env_fn's 'success' after its first step is torch.bool of shape \[\], but its spec says torch.bool of shape \[1\]"),
])
def test_create_refuses_an_env_whose_success_or_observation_does_not_match_its_specs(tmp_path, env_fn, message):
    with pytest.raises(ValueError, match=f"^{message}"):
        Session.create(point_config(tmp_path), base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2), env_fn=env_fn, operator=GoalOperator())
    assert not (tmp_path / "run").exists()


@pytest.fixture
def gym_recipe():
    return readme_block("gym-recipe", "gym_recipe")  # its definitions, without running its session


def test_a_gymnasium_env_whose_success_is_a_python_bool_or_a_float_spec_is_refused_at_create(tmp_path, gym_recipe):
    Reach2D, base = gym_recipe["Reach2D"], LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
    bool_spec = [Categorical(2, shape=(1,), dtype=torch.bool)]

    class PythonBool(Reach2D):
        def step(self, action):
            *out, info = super().step(action)
            return (*out, {keys.SUCCESS: bool(info[keys.SUCCESS][0])})

    python_bool = lambda: GymWrapper(PythonBool()).set_info_dict_reader(default_info_dict_reader([keys.SUCCESS], spec=bool_spec))  # noqa: E731
    with pytest.raises(ValueError, match=r"^the env of env_fn failed at its first step reading info\['success'\] \(expected a numpy array.*'bool' object"):
        Session.create(point_config(tmp_path), base=base, env_fn=python_bool, operator=gym_recipe["GoToGoal"]())
    float_spec = lambda: GymWrapper(Reach2D()).set_info_dict_reader(default_info_dict_reader([keys.SUCCESS]))  # TorchRL's default: float32, shape []  # noqa: E731
    with pytest.raises(ValueError, match=r"'success' spec is torch.float32 of shape \[\], expected torch.bool of shape \[1\]"):
        Session.create(point_config(tmp_path), base=base, env_fn=float_spec, operator=gym_recipe["GoToGoal"]())
    assert not (tmp_path / "run").exists()
    check_env_step(gym_recipe["make_env"](), name="the recipe's env")  # the README's own passes


def test_check_env_step_resets_and_steps_once_and_leaves_torchs_generator_alone():
    calls = {"reset": 0, "step": 0}

    class Counted(PointEnv):
        def _reset(self, td):
            calls["reset"] += 1
            return super()._reset(td)

        def _step(self, td):
            calls["step"] += 1
            return super()._step(td)

    env, state = Counted(), torch.get_rng_state()
    check_env_step(env)
    assert calls == {"reset": 1, "step": 1}
    assert torch.equal(torch.get_rng_state(), state)  # the random action's draw is put back


@pytest.mark.parametrize("task, operator, expected", [
    ("reach2d", None, r"^task 'reach2d' is none of fdtorchrl's: for your own env, pass env_fn= \(your TorchRL env\) and operator= .*task_names\(\) lists them"),
    ("reach2d", GoalOperator(), r"for your own env, pass env_fn= \(your TorchRL env\) to Session.create(;|$)"),
    ("assembly-v2", None, r"; did you mean 'assembly-v3'"),
])
def test_an_unknown_task_without_env_fn_says_to_pass_env_fn_and_operator(tmp_path, task, operator, expected):
    with pytest.raises(ValueError, match=expected):
        Session.create(point_config(tmp_path, task=task), base=LinearFieldPolicy(rate=-1.0), operator=operator)
    assert not (tmp_path / "run").exists()


def test_readme_gym_recipe_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    metrics = readme_block("gym-recipe", "__main__")["metrics"]  # as a script runs it
    assert metrics["task"] == "reach2d" and len(metrics["evaluations"]) == 2
    assert metrics["totals"]["corrections"] > 0 and metrics["totals"]["updates"] == 10  # the user's operator corrected; 2 x 5 steps


def test_readme_velocity_example_takes_a_scalar_time_and_one_per_row():
    policy = readme_block("user-recipe", "readme_recipe")["MyFlowPolicy"]()  # its definitions, without running its session
    x, cond = torch.randn(3, 4, 4), torch.randn(3, 39)
    scalar, rows = policy.velocity(x, 0.3, cond), policy.velocity(x, torch.full((3,), 0.3), cond)
    assert rows.shape == x.shape and torch.equal(scalar, rows)
    mixed = policy.velocity(x, torch.tensor([0.0, 0.3, 1.0]), cond)
    assert torch.equal(mixed[1], scalar[1]) and not torch.equal(mixed[0], scalar[0])  # each row at its own time
    assert policy.sample(cond, torch.randn(3, 4, 4)).shape == (3, 4, 4)
