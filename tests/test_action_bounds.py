"""Action bounds come from the env's action spec: a 7-d arm action, asymmetric ([-0.05, 0.05] x 6, [0, 255]), end to end."""
import json
from pathlib import Path

import pytest
import torch
from conftest import LinearFieldPolicy
from hypothesis import HealthCheck, given, settings
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import TransformedEnv
from tiny import ZeroExecutor
from user_env import ARM_HIGH, ARM_LOW, ArmGoalOperator, ArmPointEnv

from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.data.validation import screen_chunks
from fdtorchrl.envs.noise_space import NoiseToChunk
from fdtorchrl.experiment import ExperimentConfig, load_config_json
from fdtorchrl.operators.base import Operator
from fdtorchrl.operators.gating import RandomStepGate
from fdtorchrl.operators.imperfect import apply_operator_model
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.operators.replay import ReplayOperator
from fdtorchrl.operators.scripted import LiftExpert
from fdtorchrl.operators.teleop import DeviceEvent, KeyboardDevice, QueueDevice, TeleopOperator, keymap
from fdtorchrl.session import Session
from fdtorchrl.testing import check_rejected, malformed_corrections, stored_bytes

ARM = ActionBounds(torch.tensor(ARM_LOW), torch.tensor(ARM_HIGH))  # as the env's float32 spec holds them
F32 = torch.tensor(ARM_HIGH)  # float32: its 0.05 is 0.05000000074505806
AT_BOUNDS = [0.05, -0.05, 0.05, -0.05, 0.0, 0.0, 255.0]


# --- the type ---------------------------------------------------------------------------------
def test_bounds_are_read_from_a_torchrl_spec_per_dim():
    b = ActionBounds.of_env(ArmPointEnv())
    assert b == ARM and b.dim == 7 and b.bounded
    assert str(b) == "[-0.05, 0.05] in dims 0-5, [0, 255] in dim 6"
    assert str(ActionBounds.box(-1.0, 1.0, 4)) == "[-1, 1] in each of its 4 dims"
    unbounded = ActionBounds.from_spec(Unbounded(shape=(3,)))
    assert not unbounded.bounded and str(unbounded) == "any finite value in each of its 3 dims"
    assert unbounded.contains(torch.tensor([[1e30, -1e30, 0.0], [float("inf"), 0.0, 0.0]])).tolist() == [True, False]
    batched = Bounded(torch.tensor([[0.0, -2.0]] * 3), torch.tensor([[1.0, 2.0]] * 3), shape=(3, 2))
    assert ActionBounds.from_spec(Composite(action=batched, shape=(3,))) == ActionBounds([0.0, -2.0], [1.0, 2.0])


@pytest.mark.parametrize(
    "spec, error, match",
    [
        (Categorical(3, shape=(1,)), TypeError, r"'action' spec must be Bounded or Unbounded \(a continuous action\), got Categorical"),
        (Bounded(torch.tensor([[0.0], [1.0]]), torch.tensor([[2.0], [2.0]]), shape=(2, 1)), ValueError, "bounds its batched envs differently"),
        (Composite(other=Unbounded(shape=(2,))), ValueError, "has no 'action' entry"),
    ],
)
def test_a_spec_that_is_no_box_is_refused_in_one_line(spec, error, match):
    with pytest.raises(error, match=match) as err:
        ActionBounds.from_spec(spec)
    assert "\n" not in str(err.value)


def test_bounds_that_are_no_box_are_refused_naming_the_dim():
    with pytest.raises(ValueError, match=r"low <= high in every dim, got \[2, 1\] in dim 1"):
        ActionBounds([0.0, 2.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"low <= high in every dim, got \[nan, 1\] in dim 0"):
        ActionBounds([float("nan")], [1.0])
    with pytest.raises(ValueError, match="two vectors of one size"):
        ActionBounds([0.0, 0.0], [1.0])


def test_an_action_at_a_bound_is_inside_and_one_past_it_is_not():
    at = torch.tensor([AT_BOUNDS])
    assert ARM.contains(at).item() and ARM.contains(at.double()).item()  # float32's 0.05, and float64's: both at the bound
    for d, value in [(6, 255.01), (6, -1e-3), (0, 0.0501), (5, -0.051)]:
        past = at.clone()
        past[0, d] = value
        assert not ARM.contains(past).item()
        assert ARM.problem(past[0]) == f"dim {d} = {value:.6g} is outside [{ARM_LOW[d]:.6g}, {ARM_HIGH[d]:.6g}]"
    assert ARM.problem(torch.tensor([0.0] * 6 + [float("nan")])) == "dim 6 is nan"
    assert ARM.clamp(torch.tensor([1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 300.0])).tolist() == [F32[0].item(), -F32[0].item(), 0, 0, 0, 0, 255.0]
    assert ARM.rest.tolist() == [0.0] * 7 and ActionBounds([0.1], [0.5]).rest.tolist() == [0.1]  # no motion: 0 where the range holds it
    with pytest.raises(ValueError, match=r"an action of shape \[2, 4\] does not fit bounds of 7 dims"):
        ARM.contains(torch.zeros(2, 4))


# --- operators and the intervention wrapper --------------------------------------------------
class Fixed(Operator):
    def __init__(self, action):
        self.action = torch.as_tensor(action, dtype=torch.float32)

    def act(self, obs):
        return self.action.expand(obs.shape[0], -1).clone()


def _step(policy, n=2):
    return policy(TensorDict({keys.OBS: torch.zeros(n, 7), keys.STEP_COUNT: torch.zeros(n, 1, dtype=torch.long)}, [n]))


def test_the_intervention_wrapper_keeps_an_action_at_the_bounds_and_refuses_one_past_them():
    td = _step(InterventionPolicy(ZeroExecutor(action_dim=7), Fixed(AT_BOUNDS), RandomStepGate(low=0, high=1), takeover_steps=2, bounds=ARM))
    assert td.get(keys.INTERVENED).all() and td.get(keys.ACTION)[0].tolist() == torch.tensor(AT_BOUNDS).tolist()


@pytest.mark.parametrize(
    "action, match",
    [
        ([0.0] * 6 + [255.5], r"returned \[0.0, .*255.5\] for env 0 \(dim 6 = 255.5 is outside \[0, 255\]\), expected finite actions in \[-0.05, 0.05\] in dims 0-5, \[0, 255\] in dim 6$"),
        ([0.0] * 6 + [-0.5], r"\(dim 6 = -0.5 is outside \[0, 255\]\)"),
        ([0.0, 0.06] + [0.0] * 5, r"\(dim 1 = 0.06 is outside \[-0.05, 0.05\]\)"),
        ([0.0] * 3 + [float("nan")] + [0.0] * 3, r"\(dim 3 is nan\), expected finite actions in"),
        ([0.0] * 4, r"returned \[2, 4\], expected a tensor of shape \[B, A\] = \[2, 7\]"),
    ],
)
def test_an_operator_action_outside_the_env_bounds_is_refused_naming_it(action, match):
    policy = InterventionPolicy(ZeroExecutor(action_dim=7), Fixed(action), RandomStepGate(low=0, high=1), takeover_steps=2, bounds=ARM)
    with pytest.raises(ValueError, match=match) as err:
        _step(policy)
    assert "\n" not in str(err.value)


def test_imperfect_models_and_a_replay_clamp_to_and_rest_within_the_bounds():
    op, _, _ = apply_operator_model({"noise": 1000.0, "seed": 0}, Fixed(AT_BOUNDS), RandomStepGate(low=0, high=1), 2, seed=0)
    op.set_bounds(ARM)  # as the session does
    out = op.act(torch.zeros(64, 7))
    assert ARM.contains(out).all() and (out[:, 6] == 255.0).any() and (out[:, 6] == 0.0).any()  # clamped to both ends of the gripper
    replay = ReplayOperator(TensorDict({keys.EPISODE: torch.zeros(0, dtype=torch.long), keys.STEP: torch.zeros(0, dtype=torch.long), keys.EXPERT_CHUNK: torch.zeros(0, 4, 7)}, [0]))
    replay.set_bounds(ActionBounds([0.1] * 7, [0.5] * 7))
    replay.reset(torch.ones(1, dtype=torch.bool))
    assert torch.equal(replay.act(torch.zeros(1, 7)), torch.full((1, 7), 0.1))  # nothing recorded: the action of least motion, inside the bounds
    with pytest.raises(ValueError, match=r"LiftExpert commands \(dx, dy, dz, gripper\), 4 dims; the env's action has 7"):
        LiftExpert().set_bounds(ARM)


# --- the keyboard and the console's mapping ---------------------------------------------------
def test_a_key_moves_its_dim_a_fraction_of_that_dims_range():
    mapping, rest = keymap(ARM, 0.5)
    assert rest == [0.0] * 7 and {d for d, _ in mapping.values()} == set(range(7))
    assert mapping["w"] == [0, pytest.approx(0.025)] and mapping["s"] == [0, pytest.approx(-0.025)]
    assert mapping["o"] == [6, 127.5] and mapping["l"] == [6, 0.0]  # the gripper: half way to closed; open is rest
    full, _ = keymap(ARM, 1.0)
    for key, (d, value) in full.items():  # at full speed each key reaches its dim's bound, and no further (in the env's float32)
        command = torch.zeros(7)
        command[d] = value
        assert ARM.contains(command).item() and command[d].abs().item() in (0.0, F32[d].item()), key
    box, defaults = keymap(ActionBounds.box(-1.0, 1.0, 4), 0.5)  # MetaWorld's and robosuite's: as before
    assert box["w"] == [0, 0.5] and box["f"] == [2, -0.5] and box["g"] == [3, 1.0] and defaults == [0.0, 0.0, 0.0, -1.0]
    shifted, rest = keymap(ActionBounds([0.1, -2.0, -1.0], [0.5, 2.0, float("inf")]), 1.0)
    assert rest == [0.1, 0.0, 0.0] and shifted["w"] == [0, 0.5] and shifted["s"] == [0, 0.1] and shifted["r"] == [2, 1.0]  # open side: speed itself


def test_the_keyboard_through_a_teleop_operator_on_a_7d_arm():
    kb = KeyboardDevice(speed=1.0)
    op = TeleopOperator(kb)
    op.set_bounds(ARM)  # what the session does: the device gets the mapping, the operator the size and the check
    kb.on_key("t", True)
    kb.on_key("d", True)
    kb.on_key("o", True)
    obs, td = torch.zeros(1, 7), TensorDict({}, [1])
    a = op.act(obs)
    assert op(td).item() and a[0, 1].item() == -F32[1].item() and a[0, 6].item() == 255.0 and ARM.contains(a).item()
    assert op.num_dropped == 0 and op.num_events == 3


def test_a_teleop_command_at_the_bounds_is_taken_one_past_them_dropped_and_counted(caplog):
    device, now = QueueDevice(), [0.0]
    op = TeleopOperator(device, bounds=ActionBounds(torch.tensor(ARM_LOW[:6] + [10.0]), torch.tensor(ARM_HIGH)), on_deadman="pause", clock=lambda: now[0])
    obs = torch.zeros(1, 7)
    assert torch.equal(op.act(obs), torch.tensor([[0.0] * 6 + [10.0]]))  # before any command: rest, 0 where the range holds it, else its nearest bound
    op.set_bounds(ARM)
    device.push(DeviceEvent(action=AT_BOUNDS, takeover=True))
    assert op.act(obs)[0].tolist() == torch.tensor(AT_BOUNDS).tolist() and op.num_events == 1
    for bad in ([0.0] * 6 + [256.0], [0.0] * 6 + [-1.0], [0.1] + [0.0] * 6, [0.0] * 4):
        device.push(DeviceEvent(action=bad, takeover=True))
    with caplog.at_level("WARNING", logger="fdtorchrl.operators.teleop"):
        assert op.act(obs)[0].tolist() == torch.tensor(AT_BOUNDS).tolist()  # the last good command stays in force
    assert op.num_dropped == 4
    now[0] = 5.0  # no input for longer than the deadman: pause, at rest
    assert op.act(obs).tolist() == [[0.0] * 7] and op.num_deadman == 1
    assert "dim 6 = 256 is outside [0, 255]" in caplog.text and "command of 4 values" in caplog.text
    with pytest.raises(ValueError, match=r"built for 4-dim commands, but the env's action has 7 dims \(\[-0.05, 0.05\] in dims 0-5, \[0, 255\] in dim 6\)"):
        TeleopOperator(QueueDevice(), action_dim=4).set_bounds(ARM)


def test_the_console_maps_its_page_onto_a_7d_arm():
    pytest.importorskip("websockets")
    from fdtorchrl.console.app import Console, page_bounds
    from fdtorchrl.console.config import ConsoleConfig

    console = Console(ConsoleConfig(port=0, speed=0.5), bounds=ARM)  # not started: nothing is served
    hello = json.loads(json.dumps(console._hello(), allow_nan=False))  # what the page receives: JSON without inf
    assert hello["action_dim"] == 7 and hello["keymap"]["o"] == [6, 127.5] and hello["defaults"] == [0.0] * 7
    assert hello["bounds"]["high"][6] == 255.0 and hello["bounds"]["reach"][1][6] == 255.0
    assert page_bounds(ActionBounds([0.0], [float("inf")]))["high"] == [None]
    console._on_message({"type": "device", "action": AT_BOUNDS, "takeover": True, "seq": 1})
    console._on_message({"type": "device", "action": [0.0] * 6 + [300.0], "seq": 2})
    assert console.operator.act(torch.zeros(1, 7))[0].tolist() == torch.tensor(AT_BOUNDS).tolist()
    assert console.operator.num_dropped == 1


# --- corrections screened against the bounds; the noise-to-chunk clamp ----------------------
def _arm_flowdagger(tmp_path):
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=7)
    cfg = make_config("flowdagger", max_recon_error=None, max_noise_sq_norm=None, hidden=16)
    return build("flowdagger", base, obs_dim=7, config=cfg, storage_dir=tmp_path / "buffers", bounds=ARM)


def test_a_correction_at_the_bounds_is_kept_and_one_past_them_dropped_and_counted(tmp_path):
    fd = _arm_flowdagger(tmp_path)
    chunks = torch.tensor(AT_BOUNDS).expand(3, 4, 7).clone()
    chunks[1, 2, 6] = 255.5
    chunks[2, 0, 0] = -0.06
    out = fd.observe_corrections(TensorDict({keys.OBS: torch.randn(3, 7), keys.EXPERT_CHUNK: chunks}, [3]))
    assert out["rejected"] == 2 and out["kept"] == 1 and len(fd.corrections) == 1
    assert fd.corrections[:][keys.EXPERT_CHUNK][0].equal(chunks[0])
    narrowed = screen_chunks(TensorDict({keys.OBS: torch.zeros(1, 7), keys.EXPERT_CHUNK: chunks[:1]}, [1]), (4, 7), bounds=ARM.narrowed(1.0))
    assert narrowed[1] == 1  # FlowDAgger's optional action_bound screens within the env's bounds: 255 is past 1
    with pytest.raises(ValueError, match=r"the action bounds have 4 dims \(\[-1, 1\] in each of its 4 dims\), but the chunks' actions have 7"):
        screen_chunks(TensorDict({keys.OBS: torch.zeros(1, 7), keys.EXPERT_CHUNK: chunks[:1]}, [1]), (4, 7), bounds=ActionBounds.box(-1, 1, 4))


def test_malformed_corrections_within_asymmetric_bounds_are_refused_and_change_no_stored_byte(tmp_path):
    fd = _arm_flowdagger(tmp_path)
    fd.observe_corrections(TensorDict({keys.OBS: torch.randn(4, 7), keys.EXPERT_CHUNK: torch.tensor(AT_BOUNDS).expand(4, 4, 7).clone()}, [4]))
    before, counts = stored_bytes(fd), {"raised": 0, "dropped": 0}

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(case=malformed_corrections(7, (4, 7), bounds=ARM))
    def feed(case):
        counts[check_rejected(fd, *case)] += 1

    feed()
    assert counts["raised"] > 0 and counts["dropped"] > 0 and stored_bytes(fd) == before


def test_noise_to_chunk_clamps_to_the_bounds_of_the_spec_it_replaces():
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=7)
    transform = NoiseToChunk(base, execute_steps=2, bound=1.5)
    env = TransformedEnv(ArmPointEnv(), transform)
    assert env.full_action_spec[keys.ACTION].shape == (28,)  # the noise, in [-1.5, 1.5]
    obs = torch.tensor([0.9, -0.9, 0.5, 0.5, 0.0, 0.0, 0.0])
    noise = torch.linspace(-1.5, 1.5, 28)
    out = transform.inv(TensorDict({keys.OBS: obs, keys.ACTION: noise}, []))
    chunk = base.sample(obs[None], noise.reshape(1, 4, 7))[0, :2]
    assert out.get(keys.ACTION).shape == (2, 7) and torch.equal(out.get(keys.ACTION), ARM.clamp(chunk))
    assert (chunk.abs() > 0.05).any() and (chunk[:, 6] < 0).any()  # the clamp did something, on both kinds of dim
    with pytest.raises(RuntimeError, match="append it to an env, or pass action_bounds="):
        NoiseToChunk(base, execute_steps=2).inv(TensorDict({keys.OBS: obs, keys.ACTION: noise}, []))


# --- the session: bounds read once from the env, handed to every part --------------------------
def arm_config(tmp_path, **overrides) -> ExperimentConfig:
    settings = dict(
        task="arm", episodes=2, eval_every=2, eval_episodes=1, max_episode_steps=20, gate="random", random_takeover=(1, 4), takeover_steps=10,
        updates_per_episode=2, batch_size=8, algo={"hidden": 16, "successful_only": False, "max_noise_sq_norm": None, "max_recon_error": None},
        run_dir=str(tmp_path / "run"), progress=False, logger="", eval_in_background=False,
    )
    return ExperimentConfig(**{**settings, **overrides})


def test_the_session_refuses_an_operator_of_another_action_size_before_writing(tmp_path):
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=7)
    with pytest.raises(ValueError, match=r"TeleopOperator was built for 4-dim commands, but the env's action has 7 dims") as err:
        Session.create(arm_config(tmp_path), base=base, env_fn=ArmPointEnv, operator=TeleopOperator(QueueDevice(), action_dim=4))
    assert "\n" not in str(err.value) and not (tmp_path / "run").exists()


def test_an_old_config_with_action_bound_still_loads(tmp_path):
    import dataclasses

    d = dataclasses.asdict(ExperimentConfig(algo={"action_bound": 1.0}))
    (tmp_path / "config.json").write_text(json.dumps(d))
    loaded = load_config_json(tmp_path / "config.json")
    assert loaded["algo"] == {"action_bound": 1.0, "steer_gate": "always"}  # a file without steer_gate predates its "auto" default
    assert ExperimentConfig(**{**loaded, "random_takeover": tuple(loaded["random_takeover"])}).algo_config().action_bound == 1.0


def _files(run_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file() and p.name != "session.lock"}


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["flowdagger", "residual_dagger"])
def test_a_session_on_a_7d_asymmetric_arm_keeps_corrections_at_the_bounds(tmp_path, algorithm):
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=7)
    overrides = {} if algorithm == "flowdagger" else {"algorithm": algorithm, "algo": {"hidden": 16}}
    session = Session.create(arm_config(tmp_path, **overrides), base=base, env_fn=ArmPointEnv, operator=ArmGoalOperator())
    assert session.bounds == ARM and session.adapter.bounds == ARM and session.behaviour.bounds == ARM
    metrics = session.run()
    t = metrics["totals"]
    assert t["intervened_steps"] > 0 and t["updates"] == 4 and t["rejected"] == 0
    # the base given is what metrics.json names, not the default one settings["base"] describes
    assert metrics["base_origin"] == "given" and metrics["base"] == {"class": "LinearFieldPolicy", "family": base.family, "fingerprint": base.fingerprint(), "noise_shape": [4, 7]}
    if algorithm == "flowdagger":
        assert t["kept"] == t["corrections"] > 0
        chunks = session.adapter.corrections[:][keys.EXPERT_CHUNK]
        assert ARM.contains(chunks).all()
        assert (chunks[..., :2].abs() == F32[0]).any() and (chunks[..., 6] == 255.0).any() and (chunks[..., 6] == 0.0).any()  # at both kinds of bound


class PastTheGripper(ArmGoalOperator):
    """Closes the gripper a little past its bound on the third step."""

    def __init__(self):
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        out = super().act(obs)
        if self.calls == 3:
            out[:, 6] = 255.5
        return out


@pytest.mark.slow
def test_an_operator_action_past_the_bounds_stops_the_session_and_changes_no_byte(tmp_path):
    base = LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=7)
    session = Session.create(arm_config(tmp_path), base=base, env_fn=ArmPointEnv, operator=PastTheGripper())
    before = _files(tmp_path / "run")
    with pytest.raises(ValueError, match=r"PastTheGripper.act returned .*255.5\] for env 0 \(dim 6 = 255.5 is outside \[0, 255\]\)"):
        session.run()
    assert _files(tmp_path / "run") == before


# --- the disagreement gate measures its gap in each dim's half range ------------------------------
def _gap(proposed, expert):
    n = len(proposed)
    return TensorDict({keys.STEP_COUNT: torch.zeros(n, 1, dtype=torch.long), keys.PROPOSED_ACTION: torch.tensor(proposed), keys.EXPERT_ACTION: torch.tensor(expert)}, [n])


def test_the_disagreement_gate_reads_its_threshold_in_each_dims_half_range():
    from fdtorchrl.operators.gating import DisagreementGate

    rest = [0.0] * 6 + [127.5]
    arm_off = [0.04, 0, 0, 0, 0, 0, 127.5]  # 0.04 m off in x: 80% of that dim's half range (0.05)
    grip_off = [0.0] * 6 + [137.5]  # 10 off in the gripper: 8% of its half range (127.5)
    td = _gap([rest, rest], [arm_off, grip_off])
    raw = DisagreementGate(threshold=0.5)  # before set_bounds: the actions' own units
    assert raw(td).tolist() == [False, True]
    gate = DisagreementGate(threshold=0.5)
    gate.set_bounds(ARM)
    assert gate(td).tolist() == [True, False]
    with pytest.raises(ValueError, match="actions of 2 dims, expected 7"):
        gate(_gap([[0.0, 0.0]], [[0.0, 0.0]]))
    policy = InterventionPolicy(ZeroExecutor(action_dim=7), ArmGoalOperator(), DisagreementGate(threshold=0.5), takeover_steps=2, bounds=ARM)
    assert torch.equal(policy.gate.scale, ARM.half_range())  # the wrapper gives its gate the env's bounds


def test_on_a_unit_box_the_disagreement_gate_is_the_plain_l2_gap_bit_for_bit():
    from fdtorchrl.operators.gating import DisagreementGate

    g = torch.Generator().manual_seed(0)
    proposed, expert = torch.rand(256, 4, generator=g) * 2 - 1, torch.rand(256, 4, generator=g) * 2 - 1
    td = TensorDict({keys.STEP_COUNT: torch.zeros(256, 1, dtype=torch.long), keys.PROPOSED_ACTION: proposed, keys.EXPERT_ACTION: expert}, [256])
    plain, boxed = DisagreementGate(threshold=1.0), DisagreementGate(threshold=1.0)
    boxed.set_bounds(ActionBounds.box(-1.0, 1.0, 4))
    assert torch.equal(plain(td), boxed(td)) and 0 < int(plain(td).sum()) < 256
    unbounded = DisagreementGate(threshold=1.0)
    unbounded.set_bounds(ActionBounds.unbounded(4))  # no range to measure in: the actions' own units
    assert torch.equal(plain(td), unbounded(td))


def test_a_session_gives_its_disagreement_gate_the_envs_bounds(tmp_path):
    from fdtorchrl.operators.gating import AnyGate, DisagreementGate

    session = Session.create(arm_config(tmp_path, gate="both"), base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=7), env_fn=ArmPointEnv, operator=ArmGoalOperator())
    gate = session.behaviour.gate
    assert isinstance(gate, AnyGate)
    (disagreement,) = [g for g in gate.gates if isinstance(g, DisagreementGate)]
    assert torch.equal(disagreement.scale, ARM.half_range())
    session.close()


def test_an_env_side_scripted_person_gives_its_disagreement_gate_the_envs_bounds():
    from torchrl.envs import StepCounter

    from fdtorchrl.operators.env_reported import ScriptedTakeover
    from fdtorchrl.operators.gating import DisagreementGate

    gate = DisagreementGate(threshold=0.5)
    env = TransformedEnv(ArmPointEnv(), StepCounter())
    env.append_transform(ScriptedTakeover(ArmGoalOperator(), gate, takeover_steps=2))
    env.rollout(2)
    assert torch.equal(gate.scale, ARM.half_range())
