"""Explicit randomness: a user's component declares its generators, and the session reseeds and restores exactly those.

The operators and the base here are defined in this module, as a user's would be: nothing about
their type tells the library that they hold a generator, only their ``generators()`` method.
"""
import os
import warnings
from functools import partial
from pathlib import Path

import pytest
import torch

from conftest import LinearFieldPolicy
from fdtorchrl import keys
from fdtorchrl.collection import episodes, make_collector
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.evaluation import Evaluation
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.operators.base import Operator
from fdtorchrl.operators.gating import AnyGate, DisagreementGate, RandomStepGate
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.randomness import generators
from fdtorchrl.session import Session
from user_env import PointEnv


class DrawingOperator(Operator):
    """A user's operator whose actions are draws from its own generator."""

    def __init__(self, seed: int = 0):
        self.rng = torch.Generator().manual_seed(seed)

    def act(self, obs):
        return torch.rand(obs.shape[0], 2, generator=self.rng) * 2 - 1

    def generators(self):
        return [self.rng]


class UndeclaredOperator(DrawingOperator):
    """The same operator, without declaring its generator."""

    def generators(self):
        return []


class Jitter:
    """A plain helper object (not a module) of a user's base, drawing from its own generator."""

    def __init__(self, seed: int):
        self.rng, self.draws = torch.Generator().manual_seed(seed), 0

    def __call__(self, x):
        self.draws += 1
        return 1e-3 * torch.randn(x.shape, generator=self.rng)


class JitteredBase(LinearFieldPolicy):
    """A user's base whose velocity field is jittered by :class:`Jitter`: its sampling draws from the helper's generator."""

    def __init__(self):
        super().__init__(rate=-1.0, horizon=4, action_dim=2)
        self.jitter = Jitter(seed=5)

    def velocity(self, x, t, cond):
        return super().velocity(x, t, cond) + self.jitter(x)

    def generators(self):
        return [self.jitter.rng]


def point_config(tmp_path, **overrides) -> ExperimentConfig:
    settings = dict(task="point", episodes=1, eval_every=1, eval_episodes=1, max_episode_steps=4, run_dir=str(tmp_path / "run"), progress=False, logger="",
                    eval_in_background=False, algo={"updates_per_episode": 1, "batch_size": 4, "hidden": 8, "successful_only": False})
    return ExperimentConfig(**{**settings, **overrides})


def test_the_library_components_declare_their_generators_in_the_order_the_session_reseeds_them():
    base = LinearFieldPolicy(rate=-1.0)
    noise, gate_rng, op = torch.Generator(), torch.Generator(), DrawingOperator()
    executor = ChunkExecutor(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=noise)), execute_steps=2)
    gate = AnyGate(DisagreementGate(threshold=1.0), RandomStepGate(low=0, high=3, generator=gate_rng))
    behaviour = InterventionPolicy(executor, op, gate, takeover_steps=2)
    assert [id(g) for g in generators(behaviour)] == [id(noise), id(gate_rng), id(op.rng)]  # the noise first: worker seeds as before


def test_a_generators_method_returning_something_else_is_one_error_line():
    class Wrong(DrawingOperator):
        def generators(self):
            return [self.rng.initial_seed()]

    with pytest.raises(TypeError, match=r"^Wrong.generators\(\) returned a int, expected only torch.Generator objects$"):
        generators(Wrong())


@pytest.mark.slow
def test_a_users_operator_draws_apart_in_each_process_worker(monkeypatch):
    """Worker 0 continues the caller's generator (it replays the in-process backend), worker 1 draws from its own seed."""
    here = Path(__file__).parent
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(here), str(here.parent), os.environ.get("PYTHONPATH", "")]))  # the workers import this module
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
    executor = ChunkExecutor(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0))), execute_steps=2)
    behaviour = InterventionPolicy(executor, DrawingOperator(seed=0), DisagreementGate(threshold=100.0), takeover_steps=1)  # never takes over
    fns = [DeploymentEnv(partial(PointEnv, horizon=3), base, num_envs=1, seed=1000 * i) for i in range(2)]
    collector = make_collector(fns, behaviour, backend="process", frames_per_batch=6, worker_seed=0)
    try:
        stream = episodes(collector)
        firsts = [next(stream).get(keys.EXPERT_ACTION)[0, 0] for _ in range(4)]  # each episode's first draw
    finally:
        collector.shutdown()
    assert len({tuple(a.tolist()) for a in firsts}) == len(firsts)  # no two workers replay the same draws
    caller = torch.rand(1, 2, generator=torch.Generator().manual_seed(0))[0] * 2 - 1
    assert any(torch.equal(a, caller) for a in firsts)  # worker 0: the caller's own draws


def test_an_evaluation_puts_back_the_generators_a_users_components_declare(tmp_path, monkeypatch):
    """The session's evaluation of the frozen base draws from the base's helper generator, then puts it back."""
    seen = {}
    submit = Evaluation.submit

    def recording(self, chunk_policy, tag):
        seen["before"], seen["draws"] = base.jitter.rng.get_state(), base.jitter.draws
        seen["op"] = operator.rng.get_state()
        submit(self, chunk_policy, tag)
        seen["drawn"] = base.jitter.draws - seen["draws"]

    monkeypatch.setattr(Evaluation, "submit", recording)
    base, operator = JitteredBase(), DrawingOperator(seed=1)
    cfg = point_config(tmp_path, algorithm="frozen", algo={})  # its sampler is stochastic: nothing to invert
    session = Session.create(cfg, base=base, env_fn=PointEnv, operator=operator)  # evaluates the frozen base in this process
    try:
        assert seen["drawn"] > 0 and base.jitter.draws == seen["draws"] + seen["drawn"]  # the evaluation drew from it, nothing after it
        assert torch.equal(base.jitter.rng.get_state(), seen["before"])  # and it is back where the evaluation found it
        assert torch.equal(operator.rng.get_state(), seen["op"])  # the operator's too (an evaluation never runs the operator)
        assert [tag for tag, _ in session.evaluation.results()] == [0]  # the evaluation of episode 0 ran
    finally:
        session.close()


def test_a_generator_an_operator_holds_but_does_not_declare_is_named_in_one_warning(tmp_path):
    with pytest.warns(UserWarning, match=r"^UndeclaredOperator\.rng is a torch.Generator that UndeclaredOperator\.generators\(\) does not return: "
                                         r"the session neither reseeds it per worker nor restores it around evaluations \(return it from generators\(\)\)$"):
        Session.create(point_config(tmp_path, run_dir=str(tmp_path / "a")), base=LinearFieldPolicy(rate=-1.0), env_fn=PointEnv, operator=UndeclaredOperator()).close()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        Session.create(point_config(tmp_path, run_dir=str(tmp_path / "b")), base=LinearFieldPolicy(rate=-1.0), env_fn=PointEnv, operator=DrawingOperator()).close()
    assert not [w for w in caught if "torch.Generator" in str(w.message)]  # a declared generator: no warning


def test_a_resumed_session_restores_the_generators_its_operator_declares(tmp_path):
    """The operator's declared generators are checkpointed with the session and put back on resume, so its draws continue."""
    operator = DrawingOperator(seed=3)
    cfg = point_config(tmp_path, episodes=2, gate="random", random_takeover=(0, 1), takeover_steps=2)
    session = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0), env_fn=PointEnv, operator=operator)
    try:
        session.run()
    finally:
        session.close()
    after = operator.rng.get_state()
    assert not torch.equal(after, DrawingOperator(seed=3).rng.get_state())  # the operator drew during the episodes
    fresh = DrawingOperator(seed=3)
    resumed = Session.open(cfg.run_dir, base=LinearFieldPolicy(rate=-1.0), env_fn=PointEnv, operator=fresh)
    try:
        assert torch.equal(fresh.rng.get_state(), after)  # where the first process left it
    finally:
        resumed.close()
    with pytest.raises(ValueError, match="holds 1 generator state\\(s\\) of the operator, but this operator declares 0"):
        Session.open(cfg.run_dir, base=LinearFieldPolicy(rate=-1.0), env_fn=PointEnv, operator=GoalLikeOperator())


class GoalLikeOperator(Operator):
    """An operator without generators."""

    def act(self, obs):
        return torch.zeros(obs.shape[0], 2)
