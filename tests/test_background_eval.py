"""Evaluations in a worker process beside the adaptation loop: the same numbers as in-process, and resumable."""
import pytest

from conftest import LinearFieldPolicy
from fdtorchrl.evaluation import BackgroundEvaluation, Evaluation
from fdtorchrl.io import safe_torch_load
from fdtorchrl.session import CHECKPOINT, Session
from test_open_library import point_config
from tiny import crash_on_update
from user_env import GoalOperator, PointEnv


def _session(tmp_path, name: str, **overrides) -> Session:
    cfg = point_config(tmp_path, run_dir=str(tmp_path / name), episodes=4, eval_every=1, eval_episodes=4, **overrides)
    return Session.create(cfg, base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2), env_fn=PointEnv, operator=GoalOperator())


@pytest.mark.parametrize("algorithm", ["flowdagger", "frozen"])  # a trained noise policy; N(0, I) draws from the actor's generator
@pytest.mark.slow
def test_background_evaluations_give_the_in_process_numbers(tmp_path, algorithm):
    settings = {"algorithm": algorithm} | ({"algo": {}} if algorithm == "frozen" else {})
    inline = _session(tmp_path, "inline", eval_in_background=False, **settings)
    assert type(inline.evaluation) is Evaluation
    a = inline.run()  # a session seeds torch's global generator when built: run each before building the next
    background = _session(tmp_path, "background", **settings)
    assert type(background.evaluation) is BackgroundEvaluation
    b = background.run()
    assert [e["episode"] for e in b["evaluations"]] == [0, 1, 2, 3, 4]
    assert [e["successes"] for e in b["evaluations"]] == [e["successes"] for e in a["evaluations"]]
    assert [e["returns"] for e in b["evaluations"]] == [e["returns"] for e in a["evaluations"]]  # bit for bit
    assert len({tuple(e["returns"]) for e in a["evaluations"]}) == 5  # each evaluation saw another policy (or other draws)
    assert b["totals"] == a["totals"]  # an evaluation, wherever it runs, moves none of the episodes' draws


@pytest.mark.slow
def test_an_evaluation_pending_at_a_crash_is_run_again_on_resume(tmp_path, monkeypatch):
    expected = _session(tmp_path, "reference", eval_in_background=False).run()
    session = _session(tmp_path, "crashed")
    monkeypatch.setattr(BackgroundEvaluation, "results", lambda self, wait=False: [])  # no evaluation ever comes back
    crash_on_update(session, 3)
    with pytest.raises(KeyboardInterrupt):
        session.run()
    state = safe_torch_load(tmp_path / "crashed" / CHECKPOINT)
    assert state["episode"] == 2 and sorted(state["pending_evals"]) == [0, 1, 2] and state["evals"] == []
    snapshots = [state["pending_evals"][e]["state"] for e in (1, 2)]
    assert all(snapshot and not any(k.endswith("dummy") for k in snapshot) for snapshot in snapshots)  # the noise policy's weights, not the base's
    monkeypatch.undo()
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2)
    resumed = Session.open(tmp_path / "crashed", base=base, env_fn=PointEnv, operator=GoalOperator()).run()
    # the three pending evaluations ran again from their snapshots: the numbers of a session never killed
    # (later episodes differ: a user's env does not checkpoint its episode generator, the built-in ones do)
    assert [e["returns"] for e in resumed["evaluations"][:3]] == [e["returns"] for e in expected["evaluations"][:3]]
    assert [e["episode"] for e in resumed["evaluations"]] == [0, 1, 2, 3, 4]


def test_an_env_factory_that_cannot_be_sent_to_a_worker_is_evaluated_in_process(tmp_path):
    cfg = point_config(tmp_path, episodes=1, eval_every=1)
    session = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2), env_fn=lambda: PointEnv(), operator=GoalOperator())
    assert type(session.evaluation) is Evaluation
    assert len(session.run()["evaluations"]) == 2


def test_a_snapshot_refers_to_the_frozen_base_instead_of_carrying_its_weights():
    import pickle

    import torch

    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
    from fdtorchrl.policies.steered import SteeredPolicy

    base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4))
    evaluation = BackgroundEvaluation(PointEnv, base, episodes=2, seed=0, execute_steps=2, max_steps=8)
    steered = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0)))
    whole = len(pickle.dumps(steered))
    assert len(evaluation.snapshot(steered)) < whole / 20  # the base's weights are sent once, at the worker's start
    copied = SteeredPolicy(FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4)), StandardNormalNoise(base.noise_shape))
    assert len(evaluation.snapshot(copied)) > whole / 2  # another base (a fine-tuned copy) travels whole
