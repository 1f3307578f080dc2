"""Interventions reported by the env (gym-hil's info keys): the mapping onto the library's keys, the chunk rules,
bad reports, and a session whose operator is the env."""
import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import LinearFieldPolicy
from docs_blocks import doc_block
from tensordict import TensorDict
from test_open_library import point_config
from torchrl.envs import RenameTransform, StepCounter, TransformedEnv
from user_env import GoalOperator, PointEnv, TeleopPointEnv, point_gym_env

from fdtorchrl import keys
from fdtorchrl.collection import episodes, make_collector
from fdtorchrl.data.chunks import autonomous_chunks, correction_chunks
from fdtorchrl.data.corrections import session_corrections
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.io import safe_torch_load
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.operators.base import Gate
from fdtorchrl.operators.env_reported import EnvInterventionPolicy, EnvOperator, InterventionInfoReader, InterventionReport, ScriptedTakeover, check_report
from fdtorchrl.operators.gating import DisagreementGate, RandomStepGate
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.session import Session

H = 4  # the test base's horizon
BASE = LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2).freeze()


class SpansGate(Gate):
    """Takes over at each span's first step and hands back at its stop (``(start, stop)`` episode steps)."""

    def __init__(self, *spans):
        self.spans = spans

    def __call__(self, td):
        step = td.get(keys.STEP_COUNT).reshape(td.batch_size)
        return torch.stack([step == a for a, _ in self.spans]).any(0)

    def release(self, td):
        step = td.get(keys.STEP_COUNT).reshape(td.batch_size)
        return torch.stack([step == b for _, b in self.spans]).any(0)


def collect(side, gate, *, episodes_n=1, execute_steps=H, takeover_steps=None, env_fn=PointEnv):
    """``episodes_n`` episodes of the base (noise from seed 5) with ``GoalOperator`` under ``gate``: taken over by
    the policy-side ``InterventionPolicy`` (``side="policy"``) or by a ``ScriptedTakeover`` in the env, read back
    through the env's report (``side="env"``)."""
    executor = ChunkExecutor(SteeredPolicy(BASE, StandardNormalNoise(BASE.noise_shape, generator=torch.Generator().manual_seed(5))), execute_steps=execute_steps)
    if side == "policy":
        policy, env, post = InterventionPolicy(executor, GoalOperator(), gate, takeover_steps=takeover_steps), DeploymentEnv(env_fn, BASE, seed=0), None
    else:
        op = EnvOperator.scripted(GoalOperator(), gate, takeover_steps=takeover_steps)
        policy, env, post = EnvInterventionPolicy(executor, op), DeploymentEnv(env_fn, BASE, seed=0, transforms=op.env_transforms), op.report()
    collector = make_collector(env, policy, postproc=post)
    try:
        return [ep for _, ep in zip(range(episodes_n), episodes(collector))]
    finally:
        collector.shutdown()


def still():
    return PointEnv(still=True)  # never succeeds: every episode is 30 steps


def chunk_starts(chunks):
    return chunks[keys.STEP].tolist()


def assert_same_chunks(a, b):
    ca, cb = correction_chunks(a, H), correction_chunks(b, H)
    assert ca.batch_size == cb.batch_size
    for k in (keys.OBS, keys.EXPERT_CHUNK, keys.PROPOSED_ACTION, keys.STEP, keys.EPISODE):
        assert torch.equal(ca[k], cb[k]), k
    aa, ab = autonomous_chunks(a, successful_only=False), autonomous_chunks(b, successful_only=False)
    assert torch.equal(aa[keys.OBS], ab[keys.OBS]) and torch.equal(aa[keys.NOISE_TARGET], ab[keys.NOISE_TARGET])


def one_episode(*spans, execute_steps=H):
    """The env side's episode (PointEnv held still) with takeovers on ``spans``, checked equal to the policy side's."""
    env_ep = collect("env", SpansGate(*spans), env_fn=still, execute_steps=execute_steps)[0]
    policy_ep = collect("policy", SpansGate(*spans), env_fn=still, execute_steps=execute_steps)[0]
    assert_same_chunks(env_ep, policy_ep)
    return env_ep


def intervened_steps(ep):
    return ep[keys.INTERVENED].reshape(-1).nonzero().flatten().tolist()


def autonomous_starts(ep):
    """The steps the autonomous chunks of ``ep`` start on (each chunk's noise is its own draw: found by it)."""
    noise = ep[keys.NOISE][0]
    starts = ep[keys.CHUNK_START].reshape(-1).nonzero().flatten().tolist()
    return [t for t in starts if any(torch.equal(noise[t], w) for w in autonomous_chunks(ep, successful_only=False)[keys.NOISE_TARGET])]


# --- the mapping: the same corrections as the policy-side operator ---------------------------------------
@pytest.mark.parametrize("gate", ["random", "disagreement"])
def test_env_reported_interventions_give_the_policy_side_operators_correction_chunks(gate):
    make = {"random": lambda: RandomStepGate(low=3, high=12, generator=torch.Generator().manual_seed(7)), "disagreement": lambda: DisagreementGate(threshold=0.8)}[gate]
    env_eps = collect("env", make(), episodes_n=3, execute_steps=2, takeover_steps=6)
    policy_eps = collect("policy", make(), episodes_n=3, execute_steps=2, takeover_steps=6)
    assert sum(int(e[keys.INTERVENED].sum()) for e in env_eps) > 0
    for e, p in zip(env_eps, policy_eps, strict=True):
        for k in (keys.OBS, keys.ACTION, keys.PROPOSED_ACTION, keys.INTERVENED, keys.CHUNK_START, keys.NOISE):
            assert torch.equal(e[k], p[k]), k
        assert torch.equal(e[keys.EXPERT_ACTION][e[keys.INTERVENED].squeeze(-1)], p[keys.EXPERT_ACTION][p[keys.INTERVENED].squeeze(-1)])
        assert_same_chunks(e, p)
    assert sum(correction_chunks(e, H).batch_size[0] for e in env_eps) > 0


def test_the_report_maps_each_step_onto_the_librarys_keys():
    ep = one_episode((5, 11))
    iv = ep[keys.INTERVENED].reshape(-1)
    assert intervened_steps(ep) == list(range(5, 11))
    executed, proposed = ep[keys.ACTION][0], ep[keys.PROPOSED_ACTION][0]
    assert torch.equal(executed[~iv], proposed[~iv])  # the policy's own steps: executed what it asked for
    assert torch.equal(executed[iv], GoalOperator().act(ep[keys.OBS][0][iv]))  # the person's: their action
    assert torch.equal(ep[keys.EXPERT_ACTION][0], executed)
    assert not torch.equal(executed[iv], proposed[iv])  # and the proposal is kept beside it
    assert torch.equal(InterventionReport()(ep.clone())[keys.PROPOSED_ACTION], ep[keys.PROPOSED_ACTION])  # applied twice: no change


# --- partial chunks: one test per rule -----------------------------------------------------------------
def test_a_takeover_starting_mid_chunk_keeps_its_windows_and_drops_the_cut_chunk():
    ep = one_episode((2, 10))  # the policy's chunks start at 0, 4, 8: the person takes over inside the first
    assert chunk_starts(correction_chunks(ep, H)) == [2, 3, 4, 5, 6]  # every H-window of the 8 operator steps
    assert chunk_starts(correction_chunks(ep, H, stride=4)) == [2, 6]  # from the takeover's first step, not the policy's boundary
    assert autonomous_starts(ep)[0] == 10  # the policy's chunk at 0, cut at 2, is no autonomous chunk; it replans at the hand-back


def test_a_takeover_ending_mid_chunk_keeps_whole_windows_and_the_policy_replans_at_the_hand_back():
    ep = one_episode((4, 10))  # 6 operator steps
    assert chunk_starts(correction_chunks(ep, H)) == [4, 5, 6]
    assert chunk_starts(correction_chunks(ep, H, stride=4)) == [4]  # steps 8, 9: (6 - 4) % 4 = 2 left over, in no chunk
    start = ep[keys.CHUNK_START].reshape(-1)
    assert bool(start[10]) and not start[11:14].any() and bool(start[14])  # a new chunk at the hand-back, then every H
    assert autonomous_starts(ep)[:2] == [0, 10]  # the chunk played out before the takeover counts


def test_a_takeover_shorter_than_a_chunk_gives_no_correction_chunk():
    ep = one_episode((5, 7))  # 2 operator steps, H = 4
    assert intervened_steps(ep) == [5, 6]
    assert correction_chunks(ep, H).batch_size[0] == 0  # inversion needs a whole chunk of H actions
    assert autonomous_starts(ep)[:2] == [0, 7]  # the chunk it cut (from 4) is dropped too


def test_autonomous_and_operator_steps_alternate_inside_one_episode():
    ep = one_episode((3, 9), (12, 20), (24, 26), execute_steps=2)
    assert intervened_steps(ep) == [*range(3, 9), *range(12, 20), 24, 25]
    corr = correction_chunks(ep, H)
    assert chunk_starts(corr) == [3, 4, 5, 12, 13, 14, 15, 16]  # each takeover cut on its own; the 2-step one gives none
    iv = ep[keys.INTERVENED].reshape(-1)
    assert all(iv[s : s + H].all() for s in chunk_starts(corr))  # no correction chunk spans a policy step
    start = ep[keys.CHUNK_START].reshape(-1)
    assert all(bool(start[t]) for t in (9, 20, 26))  # the policy replans at every hand-back
    auto = autonomous_starts(ep)
    assert auto and all(not iv[t : t + 2].any() for t in auto)  # no autonomous chunk holds an operator step


# --- bad reports: one line each, raised in the step -------------------------------------------------------
def reader_call(info, dim=2):
    return InterventionInfoReader(dim)(info, TensorDict({}, []))


def test_the_info_reader_reads_gym_hils_keys_and_refuses_malformed_ones():
    out = reader_call({"is_intervention": True, "teleop_action": np.array([0.5, -0.5], dtype=np.float32)})
    assert out["is_intervention"].tolist() == [True] and out["teleop_action"].tolist() == [0.5, -0.5]
    quiet = reader_call({"teleop_action": "not read without the flag"})  # a reset's info: no report at all
    assert quiet["is_intervention"].tolist() == [False] and quiet["teleop_action"].tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="info\\['is_intervention'\\] is True but info has no 'teleop_action'"):
        reader_call({"is_intervention": True})
    with pytest.raises(ValueError, match="has 3 values, expected 2"):
        reader_call({"is_intervention": np.array([True]), "teleop_action": [0.1, 0.2, 0.3]})
    with pytest.raises(ValueError, match="is 'yes', expected a bool"):
        reader_call({"is_intervention": "yes", "teleop_action": [0.1, 0.2]})
    reader = InterventionInfoReader(2, flag_key="human", action_key="action_intervention")  # LeRobot's name
    assert reader({"human": True, "action_intervention": [1.0, 0.0]}, TensorDict({}, []))["action_intervention"].tolist() == [1.0, 0.0]


@pytest.mark.parametrize(
    "action, message",
    [
        ([float("nan"), 0.0], "expected finite"),
        ([float("inf"), 0.0], "expected finite"),
        ([1.5, 0.0], r"within the env's action spec \[-1, 1\]"),
        ([0.1, 0.2, 0.3], "expected float actions of 2 values per env"),
    ],
)
def test_a_bad_reported_action_is_one_line_raised_in_the_step(action, message):
    env = TransformedEnv(TeleopPointEnv(still=True, spans=(), bad={1: (2, action)}), StepCounter())
    env.append_transform(InterventionReport())
    with pytest.raises(ValueError, match=message) as err:
        env.rollout(10)
    assert "\n" not in str(err.value)


def test_a_flag_without_an_action_and_an_env_without_a_report_are_refused():
    env = TransformedEnv(TeleopPointEnv(still=True, spans=((1, 3),)), StepCounter())
    env.append_transform(InterventionReport())
    td = env.rollout(4)
    assert td["next", "is_intervention"].reshape(-1).tolist() == [False, True, True, False]
    nxt = td[1]["next"].exclude("teleop_action")
    with pytest.raises(ValueError, match="'is_intervention' True but no 'teleop_action'"):
        check_report(nxt)
    with pytest.raises(ValueError, match="reported no 'is_intervention'"):
        check_report(nxt.exclude("is_intervention"))
    with pytest.raises(ValueError, match="operator 'env' needs env to report \\['is_intervention', 'teleop_action'\\]"):
        EnvOperator().check_env(PointEnv())
    with pytest.raises(ValueError, match="operator='env' is the env's own person"):
        ExperimentConfig(operator="env", operator_model={"noise": 0.1})


def test_a_scripted_experts_bad_action_is_refused_before_the_step():
    class Wrong(GoalOperator):
        def act(self, obs):
            return torch.zeros(obs.shape[0], 3)

    env = TransformedEnv(PointEnv(), StepCounter())
    env.append_transform(ScriptedTakeover(Wrong(), SpansGate((0, 2)), takeover_steps=None))
    with pytest.raises(ValueError, match=r"Wrong.act returned \[1, 3\], expected a tensor of shape \[B, A\] = \[1, 2\]"):
        env.rollout(3)

    class TooFar(GoalOperator):
        def act(self, obs):
            return torch.full((obs.shape[0], 2), 1.5)

    env = TransformedEnv(PointEnv(), StepCounter())
    env.append_transform(ScriptedTakeover(TooFar(), SpansGate((0, 2)), takeover_steps=None))
    with pytest.raises(ValueError, match=r"TooFar.act returned \[1.5, 1.5\] for env 0, expected finite and within the env's action spec \[-1, 1\]"):
        env.rollout(3)


# --- sessions whose operator is the env ------------------------------------------------------------------
def env_config(tmp_path, **overrides):
    return point_config(tmp_path, operator="env", eval_in_background=False, **overrides)


@pytest.mark.slow
def test_a_session_with_operator_env_learns_from_a_gym_envs_reported_interventions(tmp_path):
    cfg = env_config(tmp_path)
    metrics = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2), env_fn=point_gym_env).run()
    t = metrics["totals"]
    assert t["updates"] == 9 and t["intervened_steps"] > 0 and t["kept"] > 0  # learning steps ran on the person's corrections
    weights = safe_torch_load(tmp_path / "run" / "noise_policy.pt")["state_dict"]
    assert [v for k, v in weights.items() if k.startswith("mlp.") and k.endswith("weight")][-1].abs().sum() > 0
    raw = session_corrections(tmp_path / "run")  # the raw corrections under buffers/, as for any operator
    assert raw.batch_size[0] == t["corrections"] - t["rejected"] > 0
    session = Session.open(tmp_path / "run", env_fn=point_gym_env, base=LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2))
    assert session.reinvert()["kept"] == t["kept"]  # re-inverted later from what was recorded
    session.close()


@pytest.mark.slow
def test_a_bad_report_mid_session_writes_nothing_of_its_episode(tmp_path):
    env_fn = lambda: TeleopPointEnv(spans=((2, 10),), bad={2: (4, [float("nan"), 0.0])})  # noqa: E731  (the train env's 2nd episode)
    with pytest.raises(ValueError, match="expected finite"):
        Session.create(env_config(tmp_path), base=LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2), env_fn=env_fn).run()
    state = safe_torch_load(tmp_path / "run" / "session.pt")
    assert state["episode"] == 1
    lines = (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(ln)["episode"] for ln in lines] == [1]
    assert session_corrections(tmp_path / "run").batch_size[0] == json.loads(lines[0])["totals"]["corrections"]


def point_task(*, max_episode_steps=30, **_):
    return PointEnv(horizon=max_episode_steps)


@pytest.mark.slow
def test_operator_env_scripted_drives_the_train_env_only(tmp_path):
    """``operator="env_scripted"`` on a registered env: its scripted expert takes over in the training episodes
    (through the env's report: the config names no policy-side operator) and never in the evaluations."""
    from fdtorchrl.envs.tasks import ENVS

    ENVS.register("point-v0", point_task, expert=GoalOperator)
    try:
        cfg = dataclasses.replace(env_config(tmp_path), task="point-v0", operator="env_scripted", gate="random", random_takeover=(2, 6))
        session = Session.create(cfg, base=LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2))
        assert isinstance(session.behaviour, EnvInterventionPolicy)
        eval_env = session.env_fn()  # what the evaluations build: no scripted person in it
        assert "is_intervention" not in eval_env.observation_spec.keys()
        eval_env.close()
        metrics = session.run()
    finally:
        ENVS.unregister("point-v0")
    t = metrics["totals"]
    assert t["intervened_episodes"] == 3 and t["updates"] == 9 and t["kept"] > 0


@pytest.mark.slow
def test_the_how_to_recipe_runs_as_written(tmp_path, monkeypatch):
    block = doc_block("how-to/env-interventions.md", "env-recipe")
    monkeypatch.chdir(tmp_path)
    scope: dict = {"__name__": "__main__"}  # as a script runs it
    exec(compile(block, "docs/how-to/env-interventions.md", "exec"), scope)  # noqa: S102  (our own docs)
    t = scope["metrics"]["totals"]
    assert scope["metrics"]["settings"]["operator"] == "env"
    assert t["intervened_steps"] > 0 and t["corrections"] > 0 and t["updates"] == 10  # the env's person corrected; 2 x 5 steps


def test_the_command_line_chooses_the_env_as_operator():
    from fdtorchrl.cli import apply_overrides

    assert apply_overrides(ExperimentConfig(), ["--operator", "env"]).operator == "env"
    assert apply_overrides(ExperimentConfig(), ["--operator", "env_scripted", "--gate", "random"]).operator == "env_scripted"


def still_point_task(*, max_episode_steps=30, **_):
    return PointEnv(horizon=max_episode_steps, still=True)


@pytest.mark.slow
def test_a_killed_env_scripted_session_resumes_to_the_same_corrections(tmp_path):
    """The scripted person's gate draws are checkpointed with the session (the operator's generators): a session
    killed after its 3rd episode's data resumes to the takeover steps of one never killed (the env held still,
    so the initial states are the same whatever its own generator does)."""
    from fdtorchrl.envs.tasks import ENVS
    from tiny import crash_on_update

    def cfg(name):
        settings = env_config(tmp_path, episodes=4, eval_every=2, run_dir=str(tmp_path / name))
        return dataclasses.replace(settings, task="still-point-v0", operator="env_scripted", gate="random", random_takeover=(2, 12))

    base = lambda: LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2)  # noqa: E731
    ENVS.register("still-point-v0", still_point_task, expert=GoalOperator)
    try:
        whole = Session.create(cfg("whole"), base=base()).run()
        killed = Session.create(cfg("killed"), base=base())
        crash_on_update(killed, 3)
        with pytest.raises(KeyboardInterrupt):
            killed.run()
        resumed = Session.open(tmp_path / "killed", base=base()).run()
    finally:
        ENVS.unregister("still-point-v0")
    assert resumed["totals"] == whole["totals"]
    a, b = session_corrections(tmp_path / "whole"), session_corrections(tmp_path / "killed")
    assert torch.equal(a[keys.STEP], b[keys.STEP]) and torch.equal(a[keys.EPISODE], b[keys.EPISODE])
    firsts = [int(a[keys.STEP][a[keys.EPISODE] == e].min()) for e in a[keys.EPISODE].unique()]
    assert len(set(firsts)) > 1  # the takeover step was drawn anew in each episode


def test_gym_hils_own_intervention_wrapper_is_read_as_its_report():
    """gym-hil's ``InputsControlWrapper.step`` (its keyboard and gamepad wrapper) with a stand-in controller
    instead of a device: what it reports is read by ``read_interventions`` and mapped onto the library's keys."""
    pytest.importorskip("gym_hil")
    import gymnasium as gym
    from gym_hil.wrappers.hil_wrappers import InputsControlWrapper
    from torchrl.envs import GymWrapper

    from fdtorchrl.operators.env_reported import read_interventions

    class Cube(gym.Env):
        observation_space = gym.spaces.Box(-10.0, 10.0, (3,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

        def reset(self, *, seed=None, options=None):
            self.x = np.zeros(3, np.float32)
            return self.x.copy(), {}

        def step(self, action):
            self.x += 0.1 * np.asarray(action, np.float32)
            return self.x.copy(), 0.0, False, False, {}

    class Controller:  # the person: holds the button on steps 2-4, pushing +x
        t = 0

        def update(self):
            self.t += 1

        def should_intervene(self):
            return 3 <= self.t <= 5

        def get_deltas(self):
            return 1.0, 0.0, 0.0

        def get_episode_end_status(self):
            return None

        def reset(self):
            self.t = 0

    hil = InputsControlWrapper.__new__(InputsControlWrapper)  # its __init__ starts a real keyboard listener
    gym.Wrapper.__init__(hil, Cube())
    hil.controller, hil.auto_reset, hil.use_gripper = Controller(), False, False
    env = TransformedEnv(read_interventions(GymWrapper(hil)), StepCounter())
    env.append_transform(InterventionReport())
    policy = lambda td: td.set(keys.ACTION, torch.full((3,), -0.5))  # noqa: E731  the policy pushes -x
    ep = InterventionReport()(env.rollout(7, policy))
    assert ep[keys.INTERVENED].reshape(-1).tolist() == [False, False, True, True, True, False, False]
    assert ep[keys.ACTION][2:5].tolist() == [[1.0, 0.0, 0.0]] * 3 and ep[keys.ACTION][5].tolist() == [-0.5] * 3
    assert ep[keys.PROPOSED_ACTION].tolist() == [[-0.5] * 3] * 7


@pytest.mark.slow
def test_on_metaworld_env_scripted_runs_the_scripted_operators_session(tmp_path):
    """The same session twice on MetaWorld: the scripted expert as the policy-side operator (``operator="scripted"``)
    and as a person inside the env (``operator="env_scripted"``), same gate draws and seeds: the same corrections,
    the same learning, the same evaluations."""
    pytest.importorskip("metaworld")
    from tiny import tiny_config

    runs = {}
    for operator in ("scripted", "env_scripted"):
        cfg = tiny_config(tmp_path, operator=operator, run_dir=str(tmp_path / operator), eval_in_background=False, logger="")
        runs[operator] = Session.create(cfg).run()
    policy_side, env_side = runs["scripted"], runs["env_scripted"]
    assert env_side["totals"] == policy_side["totals"] and env_side["totals"]["kept"] > 0 and env_side["totals"]["updates"] > 0
    assert [e["success_rate"] for e in env_side["evaluations"]] == [e["success_rate"] for e in policy_side["evaluations"]]
    a, b = session_corrections(tmp_path / "scripted"), session_corrections(tmp_path / "env_scripted")
    for k in (keys.OBS, keys.EXPERT_CHUNK, keys.PROPOSED_ACTION, keys.EPISODE, keys.STEP):
        assert torch.equal(a[k], b[k]), k


@pytest.mark.slow
def test_a_scripted_person_inside_the_env_draws_apart_in_each_process_worker(monkeypatch):
    """The env-side gate is built from a copy in each worker: worker 0 continues the caller's draws, worker 1 its own seed's."""
    import os
    from functools import partial
    from pathlib import Path

    here = Path(__file__).parent
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(here), str(here.parent), os.environ.get("PYTHONPATH", "")]))  # the workers import these modules
    gate = RandomStepGate(low=0, high=35, generator=torch.Generator().manual_seed(3))
    op = EnvOperator.scripted(GoalOperator(), gate, takeover_steps=2)
    executor = ChunkExecutor(SteeredPolicy(BASE, StandardNormalNoise(BASE.noise_shape, generator=torch.Generator().manual_seed(5))), execute_steps=H)
    fns = [
        DeploymentEnv(partial(PointEnv, horizon=40, still=True), BASE, seed=1000 * i, transforms=op.env_transforms, transforms_seed=None if i == 0 else 1000 * i)
        for i in range(2)
    ]
    collector = make_collector(fns, EnvInterventionPolicy(executor, op), backend="process", frames_per_batch=8, worker_seed=0, postproc=op.report())
    try:
        stream = episodes(collector)
        takeovers = [intervened_steps(next(stream))[0] for _ in range(4)]  # each episode's takeover step: the gate's draw
    finally:
        collector.shutdown()
    caller = torch.randint(0, 35, (1,), generator=torch.Generator().manual_seed(3)).item()
    assert caller in takeovers  # worker 0: the caller's own first draw
    assert len(set(takeovers)) == len(takeovers)  # the workers do not replay each other's takeovers


@pytest.mark.slow
def test_evaluation_episodes_the_env_reports_a_person_in_are_counted_and_an_eval_env_fn_leaves_them_out(tmp_path):
    """The person of ``TeleopPointEnv`` drives steps 3-12 of every episode, evaluations included when they run on its
    env_fn: each evaluation counts those episodes, and the summary says the success rates are not the policy's alone."""
    from fdtorchrl.experiment import format_summary

    base = LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2)
    helped = Session.create(env_config(tmp_path, run_dir=str(tmp_path / "helped")), base=base, env_fn=TeleopPointEnv).run()
    assert [e["intervened_episodes"] for e in helped["evaluations"]] == [3, 3]  # every evaluation episode, base and last
    assert "the env reported a person in control in 6 of 6 evaluation episodes (base 3, last 3)" in format_summary(helped)
    alone = Session.create(env_config(tmp_path, run_dir=str(tmp_path / "alone")), base=base, env_fn=TeleopPointEnv, eval_env_fn=PointEnv).run()
    assert alone["totals"]["intervened_episodes"] == 3  # the person still corrects every training episode
    assert all("intervened_episodes" not in e for e in alone["evaluations"]) and "person in control" not in format_summary(alone)
    with pytest.raises(ValueError, match="the env of eval_env_fn"):  # checked like env_fn, before anything is written
        Session.create(env_config(tmp_path, run_dir=str(tmp_path / "bad")), base=base, env_fn=TeleopPointEnv, eval_env_fn=lambda: TransformedEnv(PointEnv(), StepCounter()).append_transform(RenameTransform([keys.OBS], ["obs"])))
    assert not (tmp_path / "bad").exists()


def test_in_a_worker_the_env_side_person_and_the_policy_draw_from_different_seeds():
    """Worker i > 0 reseeds the policy from ``seed + 1000 i`` (make_collector) and the env's scripted person from its
    own seed beside it: the person's takeover draws are not the bits of the policy's noise draws."""
    import pickle

    from fdtorchrl.randomness import generators, reseed

    op = EnvOperator.scripted(GoalOperator(), RandomStepGate(low=0, high=35, generator=torch.Generator().manual_seed(3)), takeover_steps=2)
    policy = EnvInterventionPolicy(ChunkExecutor(SteeredPolicy(BASE, StandardNormalNoise(BASE.noise_shape, generator=torch.Generator().manual_seed(5))), execute_steps=H), op)
    worker_policy, worker_op = pickle.loads(pickle.dumps(policy)), pickle.loads(pickle.dumps(op))  # worker 1's own copies
    reseed(worker_policy, 1000)  # WorkerPolicy's seed for worker 1 of a cfg.seed 0 session
    transforms = list(worker_op.env_transforms())
    reseed(transforms, 1000 + 500)  # DeploymentEnv(transforms_seed=...) as the session sets it for worker 1
    assert not torch.equal(generators(worker_policy)[0].get_state(), generators(*transforms)[0].get_state())


@pytest.mark.slow
def test_a_session_created_with_an_eval_env_fn_is_not_resumed_without_it(tmp_path):
    base = LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2)
    cfg = point_config(tmp_path, operator="env", eval_in_background=False, episodes=4, eval_every=2)
    session = Session.create(cfg, base=base, env_fn=TeleopPointEnv, eval_env_fn=PointEnv)
    update, calls = session.adapter.update, {"n": 0}

    def crashing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("simulated crash")
        return update(*args, **kwargs)

    session.adapter.update = crashing
    with pytest.raises(KeyboardInterrupt):
        session.run()
    checkpoint = (tmp_path / "run" / "session.pt").read_bytes()
    with pytest.raises(ValueError, match=r"was created with an eval_env_fn .*: pass it again, Session.open\(\.\.\., eval_env_fn=\.\.\.\)$"):
        Session.open(tmp_path / "run", base=base, env_fn=TeleopPointEnv)
    assert (tmp_path / "run" / "session.pt").read_bytes() == checkpoint  # refused: nothing written
    metrics = Session.open(tmp_path / "run", base=base, env_fn=TeleopPointEnv, eval_env_fn=PointEnv).run()
    assert len(metrics["evaluations"]) == 3 and all("intervened_episodes" not in e for e in metrics["evaluations"])


def test_an_eval_env_the_base_cannot_act_in_is_refused_before_anything_is_written(tmp_path):
    from torchrl.data import Bounded

    class WideAction(PointEnv):  # the same task in another action space
        def __init__(self):
            super().__init__()
            self.action_spec = Bounded(-5.0, 5.0, shape=(2,))

    class ThreeActions(PointEnv):
        def __init__(self):
            super().__init__()
            self.action_spec = Bounded(-1.0, 1.0, shape=(3,))

    base = LinearFieldPolicy(rate=-1.0, horizon=H, action_dim=2)
    with pytest.raises(ValueError, match=r"^the env of eval_env_fn's 'action' has 3 dims, but the base's chunks have 2"):
        Session.create(env_config(tmp_path), base=base, env_fn=TeleopPointEnv, eval_env_fn=ThreeActions)
    with pytest.raises(ValueError, match=r"^the env of eval_env_fn has action bounds .*, the training env .*: the evaluations would act in another action space$"):
        Session.create(env_config(tmp_path), base=base, env_fn=TeleopPointEnv, eval_env_fn=WideAction)
    assert not (tmp_path / "run").exists()
