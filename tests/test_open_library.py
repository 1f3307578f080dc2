"""A user's own base, env and operator through ``Session.create(...).run()``, on TorchRL's collectors."""

import dataclasses
import os
from pathlib import Path

import pytest
import torch

from conftest import LinearFieldPolicy
from docs_blocks import doc_block
from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.collection import make_collector
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.experiment import ExperimentConfig, format_summary
from fdtorchrl.io import safe_torch_load
from fdtorchrl.policies.steered import ChunkExecutor
from fdtorchrl.session import Session
from user_env import GoalOperator, PointEnv


def point_config(tmp_path, **overrides) -> ExperimentConfig:
    settings = dict(
        task="point",
        episodes=3,
        eval_every=3,
        eval_episodes=3,
        max_episode_steps=30,
        disagreement_threshold=0.3,
        takeover_steps=8,
        algo={"updates_per_episode": 3, "batch_size": 8, "hidden": 16, "successful_only": False, "max_noise_sq_norm": None, "max_recon_error": 1.0},
        run_dir=str(tmp_path / "run"),
        progress=False,
        logger="",
    )
    return ExperimentConfig(**{**settings, **overrides})


@pytest.mark.slow
def test_a_users_own_base_env_and_operator_adapt_end_to_end(tmp_path):
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
    before = [p.clone() for p in base.parameters()]
    metrics = Session.create(point_config(tmp_path), base=base, env_fn=PointEnv, operator=GoalOperator()).run()
    t = metrics["totals"]
    assert t["updates"] == 9 and t["corrections"] > 0 and t["kept"] > 0  # every episode's optimiser steps ran
    assert t["env_steps"] > 0 and len(metrics["evaluations"]) == 2
    weights = safe_torch_load(tmp_path / "run" / "noise_policy.pt")["state_dict"]
    last = [k for k in weights if k.startswith("mlp.") and k.endswith("weight")][-1]
    assert weights[last].abs().sum() > 0  # the zero-initialised output layer was trained
    assert all(torch.equal(a, b) for a, b in zip(before, base.parameters()))  # the base is frozen, bit for bit


def test_a_session_gives_the_callers_torch_thread_count_back_when_it_closes(tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        session = Session.create(
            point_config(tmp_path, episodes=1, eval_every=1, eval_episodes=1, torch_threads=1), base=LinearFieldPolicy(rate=-1.0, action_dim=2), env_fn=PointEnv, operator=GoalOperator()
        )
        assert torch.get_num_threads() == 1  # the session's own setting while it runs
        session.close()
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_the_session_checks_a_users_env_before_any_work(tmp_path):
    from torchrl.envs import RenameTransform, TransformedEnv

    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=3)  # 3 action dims, the env has 2
    with pytest.raises(ValueError, match="'action' has 2 dims, but the base's chunks have 3"):
        Session.create(point_config(tmp_path), base=base, env_fn=PointEnv, operator=GoalOperator())
    renamed = lambda: TransformedEnv(PointEnv(), RenameTransform([keys.OBS], ["obs"]))  # noqa: E731
    with pytest.raises(ValueError, match="has no 'observation' in its observation spec"):
        Session.create(point_config(tmp_path), base=LinearFieldPolicy(rate=-1.0, action_dim=2), env_fn=renamed)
    with pytest.raises(KeyError, match="unknown algorithm 'nope'"):
        Session.create(point_config(tmp_path, algorithm="nope"), base=base, env_fn=PointEnv)
    with pytest.raises(ValueError, match="algo.lr_typo is no algorithm's setting, not of flowdagger"):  # refused when the config is built
        Session.create(point_config(tmp_path, algo={"lr_typo": 1.0}), base=base, env_fn=PointEnv)
    assert not (tmp_path / "run").exists()  # nothing written for a refused run


def test_dsrl_explores_while_collecting_and_acts_by_its_mode_in_evaluation(tmp_path):
    """Every observation of a still point is the same: collection must still draw different noise."""
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
    adapter = build("dsrl", base, obs_dim=4, config=make_config("dsrl", hidden=16))
    collector = make_collector(DeploymentEnv(lambda: PointEnv(still=True), base, seed=0), ChunkExecutor(adapter.actor, execute_steps=4))
    try:
        episode = next(iter(collector))
    finally:
        collector.shutdown()
    obs, noise = episode.get(keys.OBS)[0], episode.get(keys.NOISE)[0]
    starts = episode.get(keys.CHUNK_START)[0, :, 0]
    assert torch.equal(obs[0], obs[-1])
    chunk_noise = noise[starts]
    assert chunk_noise.shape[0] >= 2 and not torch.equal(chunk_noise[0], chunk_noise[1])  # two actions for one observation differ

    from fdtorchrl.evaluation import Evaluation

    evaluation = Evaluation(lambda: PointEnv(still=True), base, episodes=2, seed=0, execute_steps=4, max_steps=8)
    results = [evaluation.run(adapter.actor) for _ in range(2)]
    assert results[0].successes == results[1].successes  # the mode: deterministic


@pytest.mark.slow
def test_readme_recipe_runs_as_written(tmp_path, monkeypatch):
    block = doc_block("how-to/own-base-and-env.md", "user-recipe")
    lines = block.strip().splitlines()
    assert 15 <= len(lines) <= 32
    monkeypatch.chdir(tmp_path)
    scope: dict = {"__name__": "__main__"}  # as a script runs it
    exec(compile(block, "docs/how-to/own-base-and-env.md", "exec"), scope)  # noqa: S102  (our own docs)
    assert scope["metrics"]["totals"]["updates"] > 0


@pytest.mark.slow
def test_a_session_on_local_ray_matches_the_in_process_one(tmp_path, monkeypatch):
    """One Ray worker replays the in-process session exactly; two workers run the same recipe."""
    pytest.importorskip("ray", reason="the ray extra is part of the README install; CI installs it")
    import ray

    here = Path(__file__).parent
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(here), str(here.parent), os.environ.get("PYTHONPATH", "")]))  # the workers import user_env
    runs = {}
    try:
        for backend, workers in (("direct", 1), ("ray", 1), ("ray", 2)):
            cfg = point_config(tmp_path, run_dir=str(tmp_path / f"{backend}-{workers}"), backend=backend, workers=workers, frames_per_batch=workers)
            base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
            runs[backend, workers] = Session.create(cfg, base=base, env_fn=PointEnv, operator=GoalOperator()).run()
    finally:
        ray.shutdown()
    direct, one, two = runs["direct", 1], runs["ray", 1], runs["ray", 2]
    same = ("intervened_episodes", "intervened_steps", "successful_episodes", "updates", "kept", "dropped", "corrections", "autonomous", "env_steps")
    assert {k: one["totals"][k] for k in same} == {k: direct["totals"][k] for k in same}  # the same stored chunks
    assert [e["successes"] for e in one["evaluations"]] == [e["successes"] for e in direct["evaluations"]]  # the same evaluation
    assert direct["totals"]["sync_bytes"] == 0 < one["totals"]["sync_bytes"]  # in-process nothing is sent; Ray gets the weights
    # two workers collect other episodes (worker 1's env and generators are seeded apart), with as many updates
    assert two["totals"]["updates"] == direct["totals"]["updates"] and two["totals"]["env_steps"] > 0
    assert [len(e["successes"]) for e in two["evaluations"]] == [3, 3]


def test_dsrl_is_evaluated_untrained_as_its_own_starting_point(tmp_path):
    """DSRL's untrained tanh-Gaussian actor is not the base's N(0, I): its session evaluates it before any update and
    reports the gain over the frozen base and over that starting point (as the DSRL code evaluates its actor at step 0)."""
    from tiny import tiny_config

    cfg = tiny_config(tmp_path, algorithm="dsrl", algo={"hidden": 16}, updates_per_episode=0, episodes=1, eval_every=1, eval_episodes=3, eval_in_background=False)
    metrics = Session.create(cfg).run()
    assert 0.0 <= metrics["start_sr"] <= 1.0 and metrics["totals"]["updates"] == 0
    assert metrics["gain_over_start"] == pytest.approx(metrics["adapted_sr"] - metrics["start_sr"])
    assert metrics["adapted_sr"] == metrics["start_sr"]  # no update: the adapted actor is the untrained one, evaluated alike
    assert "untrained actor SR / gain over it" in format_summary(metrics)
    flow = Session.create(point_config(tmp_path, run_dir=str(tmp_path / "fd")), base=LinearFieldPolicy(rate=-1.0, action_dim=2), env_fn=PointEnv, operator=GoalOperator()).run()
    assert "start_sr" not in flow  # FlowDAgger deploys N(0, I) until its first update: it starts from the base


def test_dsrl_runs_on_an_env_that_reports_only_done(tmp_path):
    """A user's env whose done spec holds "done" alone (no "terminated" / "truncated"): DSRL reads done as terminal."""
    cfg = point_config(tmp_path, algorithm="dsrl", algo={"hidden": 16, "learning_starts": 4}, updates_per_episode=2, batch_size=4, episodes=2, eval_every=2, eval_episodes=1)
    metrics = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0, action_dim=2), env_fn=PointEnv).run()
    assert metrics["totals"]["autonomous"] > 0 and metrics["totals"]["updates"] > 0


@pytest.mark.parametrize("frames_per_batch", [1, 7])
def test_episodes_joined_from_steps_are_torchrls_own_episodes(frames_per_batch):
    """The in-process session reads steps and joins them at each episode's end: the same episodes, key for key, as TorchRL's ``trajs_per_batch=1``."""
    from tensordict import assert_close

    from fdtorchrl.collection import episodes
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.operators.gating import RandomStepGate
    from fdtorchrl.operators.intervention import InterventionPolicy
    from fdtorchrl.policies.steered import SteeredPolicy

    def first_episodes(trajs_per_batch, n=3):
        base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
        env = DeploymentEnv(lambda: PointEnv(horizon=40), base, seed=0)
        noise = StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0))
        # the operator takes over at a random step and drives to the goal: episodes end on success, at different lengths
        gate = RandomStepGate(low=0, high=8, generator=torch.Generator().manual_seed(1))
        policy = InterventionPolicy(ChunkExecutor(SteeredPolicy(base, noise), execute_steps=3), GoalOperator(), gate, takeover_steps=None)
        collector = make_collector(env, policy, frames_per_batch=frames_per_batch, trajs_per_batch=trajs_per_batch)
        try:
            return [ep for _, ep in zip(range(n), episodes(collector))]
        finally:
            collector.shutdown()

    joined, torchrl = first_episodes(None), first_episodes(1)
    assert [ep.batch_size for ep in joined] == [ep.batch_size for ep in torchrl]
    assert len({ep.shape[1] for ep in joined}) > 1  # episodes of different lengths: some end on success
    for a, b in zip(joined, torchrl, strict=True):
        b = b.exclude(("collector", "mask"))
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        assert_close(a, b)
        assert bool(a.get(("next", "done"))[0, -1]) and not a.get(("next", "done"))[0, :-1].any()


def test_episodes_from_steps_refuses_a_batched_env():
    """Steps of several copies cannot be joined into one episode: one line saying how to collect them instead."""
    from fdtorchrl.collection import episodes
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import SteeredPolicy

    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
    env = DeploymentEnv(lambda: PointEnv(horizon=6), base, num_envs=2, seed=0)
    noise = StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0))
    collector = make_collector(env, ChunkExecutor(SteeredPolicy(base, noise), execute_steps=4), frames_per_batch=2, trajs_per_batch=None)
    try:
        with pytest.raises(ValueError, match=r"^episodes\(\) joins the steps of one env, but this collector's env runs 2 copies: build it with trajs_per_batch=1$"):
            next(episodes(collector))
    finally:
        collector.shutdown()


def test_an_env_factory_that_is_not_one_is_refused_in_one_line_before_any_work(tmp_path):
    base = LinearFieldPolicy(rate=-1.0, action_dim=2)
    with pytest.raises(TypeError, match=r"^env_fn must be a callable that returns a TorchRL env, got int$"):
        Session.create(point_config(tmp_path), base=base, env_fn=5)
    with pytest.raises(TypeError, match=r"^env_fn\(\) returned dict, expected a TorchRL env \(torchrl.envs.EnvBase; a gymnasium env: torchrl.envs.GymWrapper\(env\)\)$"):
        Session.create(point_config(tmp_path), base=base, env_fn=dict)
    with pytest.raises(TypeError, match=r"^eval_env_fn\(\) returned int, expected a TorchRL env"):
        Session.create(point_config(tmp_path), base=base, env_fn=PointEnv, operator=GoalOperator(), eval_env_fn=lambda: 5)
    with pytest.raises(TypeError, match=r"^eval_env_fn must be a callable that returns a TorchRL env, got str$"):
        Session.create(point_config(tmp_path), base=base, env_fn=PointEnv, operator=GoalOperator(), eval_env_fn="PointEnv")
    assert not (tmp_path / "run").exists()
