"""Recorded corrections, re-inversion, export, the replay operator and teleoperation with a deadman rule."""
import dataclasses
import sys

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.data.corrections import RAW_KEYS, export_corrections, load_corrections, session_corrections
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.operators.teleop import DeviceEvent, KeyboardDevice, QueueDevice, TeleopOperator
from fdtorchrl.session import Session
from tiny import ZeroExecutor, tiny_config


@pytest.fixture
def recorded(tmp_path):
    cfg = tiny_config(tmp_path, episodes=3, run_dir=str(tmp_path / "recorded"))
    metrics = Session.create(cfg).run()
    return cfg, metrics


@pytest.mark.slow
def test_raw_corrections_are_kept_and_exported_and_loaded_back(tmp_path, recorded):
    cfg, metrics = recorded
    raw = session_corrections(tmp_path / "recorded")
    assert raw.batch_size[0] == metrics["totals"]["corrections"] > 0
    assert set(raw.keys()) == set(RAW_KEYS)
    assert sorted(set(raw[keys.EPISODE].tolist())) == [0, 1, 2]  # every episode was taken over
    assert torch.isfinite(raw[keys.PROPOSED_ACTION]).all() and (raw[keys.TIMESTAMP] > 1e9).all()
    out = export_corrections(tmp_path / "recorded", tmp_path / "export")
    loaded, info = load_corrections(out)
    assert info["rows"] == raw.batch_size[0] and info["task"] == cfg.task
    assert all(torch.equal(loaded[k], raw[k]) for k in RAW_KEYS)
    with pytest.raises(FileExistsError):
        export_corrections(tmp_path / "recorded", out)


@pytest.mark.slow
def test_reinvert_recomputes_targets_from_the_raw_corrections(tmp_path, recorded):
    session = Session.open(tmp_path / "recorded")
    before = session.adapter.buffers.interventions[:]
    n = len(session.adapter.buffers.interventions)
    out = session.reinvert()  # same inverter: the same targets
    assert out["kept"] == n
    assert torch.equal(session.adapter.buffers.interventions[:][keys.NOISE_TARGET], before[keys.NOISE_TARGET])
    session.close()
    # another inverter and a strict filter: targets recomputed, drops counted
    session = Session.open(tmp_path / "recorded", algo={"inverter": "euler_reverse", "max_recon_error": 1e-6})
    out = session.reinvert()
    assert out["dropped"] > 0 and out["kept"] + out["dropped"] == session_corrections(tmp_path / "recorded").batch_size[0]
    session.close()  # one process, one open session per run directory at a time
    reopened = Session.open(tmp_path / "recorded")
    assert len(reopened.adapter.buffers.interventions) == out["kept"]  # the checkpoint holds the new targets
    reopened.close()


@pytest.mark.slow
def test_replay_operator_reproduces_the_recorded_session(tmp_path, recorded):
    cfg, metrics = recorded
    replay_cfg = dataclasses.replace(cfg, run_dir=str(tmp_path / "replayed"), operator="replay", replay_from=str(tmp_path / "recorded"))
    replayed = Session.create(replay_cfg).run()
    a, b = session_corrections(tmp_path / "recorded"), session_corrections(tmp_path / "replayed")
    assert a.batch_size == b.batch_size
    for k in (keys.OBS, keys.EXPERT_CHUNK, keys.PROPOSED_ACTION, keys.EPISODE, keys.STEP):
        assert torch.equal(a[k], b[k]), k
    assert replayed["totals"]["intervened_steps"] == metrics["totals"]["intervened_steps"]


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _step(policy, t):
    td = TensorDict({keys.OBS: torch.zeros(1, 39), keys.STEP_COUNT: torch.tensor([[t]])}, [1])
    return policy(td)


@pytest.mark.parametrize("on_deadman", ["hand_back", "pause"])
def test_teleop_takeover_handback_and_deadman_on_synthetic_events(on_deadman):
    device, clock = QueueDevice(), FakeClock()
    op = TeleopOperator(device, action_dim=4, deadman_s=0.5, on_deadman=on_deadman, clock=clock)
    policy = InterventionPolicy(ZeroExecutor(), op, op, takeover_steps=None)
    assert not _step(policy, 0)[keys.INTERVENED].item()  # nobody at the device
    device.push(DeviceEvent(action=[0.5, 0.0, 0.0, 1.0], takeover=True))
    td = _step(policy, 1)
    assert td[keys.INTERVENED].item() and td[keys.ACTION].tolist() == [[0.5, 0.0, 0.0, 1.0]]
    clock.t = 0.3
    device.push(DeviceEvent(action=[float("nan")] * 4))  # a glitch: dropped, the last command stays
    td = _step(policy, 2)
    assert op.num_dropped == 1 and td[keys.ACTION].tolist() == [[0.5, 0.0, 0.0, 1.0]] and td[keys.INTERVENED].item()
    clock.t = 0.9  # 0.9 s since the last good event: deadman
    td = _step(policy, 3)
    assert op.num_deadman == 1
    if on_deadman == "hand_back":
        assert not td[keys.INTERVENED].item()
    else:
        assert td[keys.INTERVENED].item() and td[keys.ACTION].abs().sum() == 0  # holds still
    device.push(DeviceEvent(action=[0.0, 0.2, 0.0, 1.0], takeover=True))
    assert _step(policy, 4)[keys.INTERVENED].item()  # input again: back in control
    device.push(DeviceEvent(takeover=False))
    assert not _step(policy, 5)[keys.INTERVENED].item()  # explicit hand-back


def test_keyboard_device_maps_keys_and_names_a_missing_pynput(monkeypatch):
    kb = KeyboardDevice(speed=0.5, bounds=ActionBounds.box(-1.0, 1.0, 4))
    kb.on_key("t", True)
    kb.on_key("w", True)
    kb.on_key("g", True)
    kb.on_key("w", False)
    events = kb.poll()
    assert events[0].takeover is True
    assert events[1].action == [0.5, 0.0, 0.0, -1.0] and events[2].action == [0.5, 0.0, 0.0, 1.0] and events[3].action == [0.0, 0.0, 0.0, 1.0]
    monkeypatch.setitem(sys.modules, "pynput", None)
    with pytest.raises(ImportError, match="needs the package 'pynput'"):
        KeyboardDevice().start()
