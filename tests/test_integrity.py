"""Run directories and exports that cannot run code or be silently damaged.

One test per case of the issue: a planted pickle (1), a deleted (2) or truncated (3) buffer
file, float64 corrections (6), wrongly shaped optional fields (7), a damaged ``config.json``
(9), teleoperation events of the wrong type (10), and tensors that require grad; then the
run lock the session holds.
"""
import dataclasses
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl.testing import plant_pickle
from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.data.corrections import RAW_KEYS, export_corrections, load_corrections, session_corrections
from fdtorchrl.data.memmap import read_layout
from fdtorchrl.data.storage import check_buffers
from fdtorchrl.experiment import ExperimentConfig, load_config_json
from fdtorchrl.io import CHECKPOINT, RunDirError, RunLock, safe_torch_load
from fdtorchrl.operators.replay import ReplayOperator
from fdtorchrl.operators.teleop import DeviceEvent, QueueDevice, TeleopOperator
from fdtorchrl.session import Session
from fdtorchrl.testing import stored_bytes
from old_layout import old_buffer_state
from tiny import tiny_config

CORRECTIONS = Path("buffers") / "corrections"


# --- a recorded session, copied for every test that damages it -----------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("recorded")
    cfg = tiny_config(root, episodes=2, run_dir=str(root / "run"), logger="")
    cfg = dataclasses.replace(cfg, algo={**cfg.algo, "capacity": 256})  # small files to copy
    metrics = Session.create(cfg).run()
    assert metrics["totals"]["corrections"] > 0
    return root / "run"


@pytest.fixture
def run_dir(recorded, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(recorded, d)
    config = json.loads((d / "config.json").read_text())
    (d / "config.json").write_text(json.dumps({**config, "run_dir": str(d)}))
    return d


def snapshot(d: Path) -> dict[str, tuple[str, int]]:
    """Every file under ``d``: its SHA-256 and modification time."""
    return {str(p.relative_to(d)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) for p in sorted(d.rglob("*")) if p.is_file()}


def same_bytes(a: dict, b: dict) -> bool:
    return {k: v[0] for k, v in a.items()} == {k: v[0] for k, v in b.items()}


def _one_line(err: pytest.ExceptionInfo, path: Path) -> str:
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg, msg
    return msg


# --- case 1: nothing is ever unpickled ---------------------------------------------
READERS = {
    "resume": lambda d, out: Session.open(d),
    "export": lambda d, out: export_corrections(d, out),
    "load_corrections": lambda d, out: load_corrections(d),
    "replay_from": lambda d, out: ReplayOperator.from_path(d),
}


@pytest.mark.parametrize("listed", [True, False], ids=["non-tensor-entry", "stray-file"])
@pytest.mark.parametrize("reader", sorted(READERS))
def test_a_pickle_planted_in_a_run_directory_is_refused_and_never_runs(run_dir, tmp_path, reader, listed):
    marker = tmp_path / "code-ran"
    plant_pickle(run_dir / CORRECTIONS, marker, listed=listed)
    before = snapshot(run_dir)
    with pytest.raises(RunDirError) as err:
        READERS[reader](run_dir, tmp_path / "export")
    _one_line(err, run_dir / CORRECTIONS)
    assert not marker.exists(), "loading the run directory ran the planted pickle"
    assert snapshot(run_dir) == before and not (tmp_path / "export").exists()


@pytest.mark.parametrize("reader", ["load_corrections", "replay_from"])
def test_a_pickle_planted_in_an_export_is_refused_and_never_runs(run_dir, tmp_path, reader):
    out = export_corrections(run_dir, tmp_path / "export")
    marker = tmp_path / "code-ran"
    plant_pickle(out / "data", marker, listed=True)
    with pytest.raises(RunDirError, match="non-tensor entries are never loaded") as err:
        READERS[reader](out, None)
    _one_line(err, out / "data")
    assert not marker.exists()


def test_an_export_is_tensors_only_and_reads_without_fdtorchrl(run_dir, tmp_path):
    before = snapshot(run_dir)
    out = export_corrections(run_dir, tmp_path / "export")
    assert snapshot(run_dir) == before  # export reads only: no byte, no modification time changed
    raw = session_corrections(run_dir)
    plain = TensorDict.load_memmap(out / "data", allow_pickle=False)  # the README's promise, with pickling refused
    assert set(plain.keys()) == set(RAW_KEYS) and all(torch.equal(plain[k], raw[k]) for k in RAW_KEYS)
    loaded, info = load_corrections(out)
    assert all(torch.equal(loaded[k], raw[k]) for k in RAW_KEYS) and len(info["sha256"]) == 64


# --- cases 2 and 3: missing, truncated or changed buffer files ---------------------------
def test_a_deleted_buffer_file_refuses_resume_and_export_and_changes_nothing(run_dir, tmp_path):
    victim = run_dir / CORRECTIONS / f"{keys.EXPERT_CHUNK}.memmap"
    victim.unlink()
    before = snapshot(run_dir)
    with pytest.raises(RunDirError, match="missing") as err:
        Session.open(run_dir)
    _one_line(err, victim)
    with pytest.raises(RunDirError, match="missing"):
        export_corrections(run_dir, tmp_path / "export")
    assert snapshot(run_dir) == before and not (tmp_path / "export").exists()


def test_a_key_removed_from_meta_and_disk_is_refused_against_the_checkpoint(run_dir):
    buf = run_dir / CORRECTIONS
    meta = json.loads((buf / "meta.json").read_text())
    del meta[keys.EXPERT_CHUNK]
    (buf / "meta.json").write_text(json.dumps(meta))
    (buf / f"{keys.EXPERT_CHUNK}.memmap").unlink()
    read_layout(buf)  # consistent on its own ...
    state = safe_torch_load(run_dir / CHECKPOINT)
    with pytest.raises(RunDirError, match=f"missing \\['{keys.EXPERT_CHUNK}'\\]"):
        check_buffers(run_dir / "buffers", state["adapter"])  # ... but not what the checkpoint recorded
    with pytest.raises(RunDirError, match=f"missing \\['{keys.EXPERT_CHUNK}'\\]"):
        Session.open(run_dir)


def test_a_truncated_buffer_file_refuses_export_and_resume_and_is_not_grown_back(run_dir, tmp_path):
    victim = run_dir / CORRECTIONS / f"{keys.EXPERT_CHUNK}.memmap"
    os.truncate(victim, 64)
    before = snapshot(run_dir)
    with pytest.raises(RunDirError, match="has 64 bytes, expected") as err:
        export_corrections(run_dir, tmp_path / "export")
    _one_line(err, victim)
    with pytest.raises(RunDirError, match="has 64 bytes"):
        Session.open(run_dir)
    assert victim.stat().st_size == 64 and snapshot(run_dir) == before and not (tmp_path / "export").exists()


def test_a_changed_row_fails_the_checkpoint_checksum(run_dir, tmp_path):
    victim = run_dir / CORRECTIONS / f"{keys.OBS}.memmap"
    data = bytearray(victim.read_bytes())
    data[5] ^= 0xFF  # same size, one byte of the first row flipped
    victim.write_bytes(bytes(data))
    before = snapshot(run_dir)
    with pytest.raises(RunDirError, match="do not match the checkpoint's SHA-256"):
        export_corrections(run_dir, tmp_path / "export")
    with pytest.raises(RunDirError, match="do not match the checkpoint's SHA-256"):
        Session.open(run_dir)
    assert same_bytes(snapshot(run_dir), before)


def test_a_changed_export_fails_its_checksum(run_dir, tmp_path):
    out = export_corrections(run_dir, tmp_path / "export")
    victim = out / "data" / f"{keys.EXPERT_CHUNK}.memmap"
    data = bytearray(victim.read_bytes())
    data[0] ^= 0x01
    victim.write_bytes(bytes(data))
    with pytest.raises(RunDirError, match="do not match the SHA-256 in info.json"):
        load_corrections(out)


def _transitions(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    nxt = TensorDict({keys.OBS: torch.randn(n, 3, generator=g), keys.DONE: torch.rand(n, 1, generator=g) > 0.5}, [n])
    return TensorDict({keys.OBS: torch.randn(n, 3, generator=g), keys.ACTION: torch.randn(n, 2, generator=g), keys.NEXT: nxt}, [n])


@pytest.mark.parametrize("capacity", [8, 5], ids=["not-wrapped", "wrapped"])
def test_a_nested_buffer_round_trips_and_a_missing_nested_file_is_refused(tmp_path, capacity):
    from torchrl.data import TensorDictReplayBuffer

    from fdtorchrl.data.storage import buffer_state, load_buffer_state, make_storage

    def buffer():
        return TensorDictReplayBuffer(storage=make_storage(capacity, tmp_path / "transitions"), batch_size=2)

    rb = buffer()
    rb.extend(_transitions(5, 0))
    state, expected = buffer_state(rb), rb[:].clone()
    old, oldest = old_buffer_state(rb), old_buffer_state(rb, layouts=False)  # checkpoints of the old layout, and from before layouts were recorded
    assert (state["fdtorchrl"]["sha256"] is None) == (capacity == 5)  # a full buffer's rows are rewritten in place: no checksum
    if capacity > 5:
        rb.extend(_transitions(2, 1))  # written after the checkpoint, as by a killed process
    for s in (state, old, oldest):
        again = buffer()
        load_buffer_state(again, s)
        assert len(again) == 5 and (again[:] == expected).all()
    (tmp_path / "transitions" / keys.NEXT / f"{keys.OBS}.memmap").unlink()
    with pytest.raises(RunDirError, match="next/observation.memmap: missing"):
        load_buffer_state(buffer(), state)


# --- cases 6 and 7, and the detach: a correction batch is validated whole -----------------
@pytest.fixture
def adapter(tmp_path, metaworld_base):
    return build("flowdagger", metaworld_base, obs_dim=39, config=make_config("flowdagger", max_recon_error=None, max_noise_sq_norm=None), storage_dir=tmp_path / "buffers")


def corrections_batch(n: int = 4, dtype=torch.float32, seed: int = 0, **fields) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = {
        keys.OBS: torch.randn(n, 39, generator=g).to(dtype),
        keys.EXPERT_CHUNK: (torch.rand(n, 4, 4, generator=g) * 2 - 1).to(dtype),
        keys.PROPOSED_ACTION: torch.zeros(n, 4, 4),
        keys.EPISODE: torch.zeros(n, dtype=torch.long),
        keys.STEP: torch.arange(n),
        keys.TIMESTAMP: torch.full((n,), 1.7e9, dtype=torch.float64),
    }
    return TensorDict({**td, **fields}, [n])


def test_float64_corrections_are_converted_and_a_value_float32_cannot_hold_is_dropped(adapter, tmp_path):
    as32 = corrections_batch()
    as64 = corrections_batch(dtype=torch.float64)
    as64[keys.OBS][0, 0] = 1e300  # finite in float64, inf in float32
    out = adapter.observe_corrections(as64)
    assert out == {"corrections": 4, "rejected": 1, "kept": 3, "dropped": 0, "off_support": 0}
    stored = adapter.corrections[:]
    assert stored[keys.OBS].dtype == torch.float32 and torch.isfinite(stored[keys.OBS]).all()
    assert torch.equal(stored[keys.EXPERT_CHUNK], as32[keys.EXPERT_CHUNK][1:])
    targets = adapter.buffers.interventions[:][keys.NOISE_TARGET]
    reference = build("flowdagger", adapter.base, obs_dim=39, config=adapter.config, storage_dir=tmp_path / "reference")
    reference.observe_corrections(as32[1:])
    assert torch.equal(targets, reference.buffers.interventions[:][keys.NOISE_TARGET]) and (targets.flatten(1).abs().sum(1) > 0).all()


@pytest.mark.parametrize(
    "field, value, match",
    [
        (keys.PROPOSED_ACTION, torch.zeros(4, 5, 4), "'proposed_action' has shape \\[4, 5, 4\\], expected \\[4, 4, 4\\]"),
        (keys.EPISODE, torch.zeros(4, 2, dtype=torch.long), "'episode' has shape \\[4, 2\\], expected \\[4\\]"),
        (keys.STEP, torch.zeros(4), "'step' has dtype torch.float32"),
        (keys.TIMESTAMP, torch.zeros(4, 1, dtype=torch.float64), "'timestamp' has shape \\[4, 1\\], expected \\[4\\]"),
    ],
)
def test_a_wrongly_shaped_field_raises_before_any_buffer_grows(adapter, field, value, match):
    assert adapter.observe_corrections(corrections_batch(seed=1))["kept"] == 4  # the buffers are initialised
    before = stored_bytes(adapter)
    with pytest.raises(ValueError, match=match):
        adapter.observe_corrections(corrections_batch(**{field: value}))
    assert len(adapter.corrections) == 4 and len(adapter.buffers.interventions) == 4 and stored_bytes(adapter) == before


def test_corrections_that_require_grad_are_stored_detached(adapter):
    batch = corrections_batch()
    batch[keys.EXPERT_CHUNK].requires_grad_(True)
    batch[keys.OBS].requires_grad_(True)
    adapter.observe_corrections(batch)
    for buffer in (adapter.corrections, adapter.buffers.interventions):
        stored = buffer[:]
        assert not any(v.requires_grad for v in stored.values(include_nested=True, leaves_only=True))
    assert torch.equal(adapter.corrections[:][keys.EXPERT_CHUNK], batch[keys.EXPERT_CHUNK].detach())


# --- case 9: a damaged config.json is named ---------------------------------------------
def _config() -> dict:
    return json.loads(json.dumps(dataclasses.asdict(ExperimentConfig())))


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda p: p.write_bytes(b"\xff\xfe\x00\x01garbage"), "not UTF-8 text"),
        (lambda p: p.write_bytes(json.dumps(_config()).encode()[:60]), "not valid JSON"),
        (lambda p: p.write_text(json.dumps({k: v for k, v in _config().items() if k != "seed"})), "missing key\\(s\\) \\['seed'\\]"),
        (lambda p: p.write_text(json.dumps({**_config(), "sede": 3})), "unexpected key\\(s\\) \\['sede'\\]"),
        (lambda p: p.write_text(json.dumps({**_config(), "random_takeover": 5})), "key 'random_takeover' is 5 \\(number\\)"),
        (lambda p: p.write_text(json.dumps({**_config(), "episodes": "50"})), "key 'episodes' is '50' \\(string\\), expected int"),
        (lambda p: p.write_text(json.dumps({**_config(), "base": {**_config()["base"], "hidden": 1.5}})), "key 'base.hidden' is 1.5"),
        (lambda p: p.write_text(json.dumps({**_config(), "base": {**_config()["base"], "extra": 1}})), "\\['base.extra'\\]"),
        (lambda p: p.write_text(json.dumps({**_config(), "algo": {"lr": "fast"}})), "key 'algo.lr' is 'fast' \\(string\\), expected float"),
        (lambda p: p.write_text(json.dumps({**_config(), "algo": {"lrr": 0.1}})), "\\['algo.lrr'\\]; FlowDAggerConfig has no such field"),
        (lambda p: p.write_text("[1, 2]"), "should be a JSON object"),
        (lambda p: None, "missing"),
    ],
    ids=["garbage", "truncated", "missing-key", "extra-key", "mistyped-tuple", "mistyped-int", "nested-mistyped", "nested-extra", "algo-mistyped", "algo-extra", "not-an-object", "no-file"],
)
def test_a_damaged_config_json_raises_one_line_naming_the_file(tmp_path, damage, match):
    path = tmp_path / "config.json"
    damage(path)
    with pytest.raises(RunDirError, match=match) as err:
        load_config_json(path)
    _one_line(err, path)


@pytest.mark.parametrize("algorithm", ["flowdagger", "frozen", "sft", "lora_dagger", "residual_dagger", "dsrl"])
def test_a_written_config_json_loads_back(tmp_path, algorithm):
    algo = dataclasses.asdict(make_config(algorithm))  # every field of the algorithm's config, of its type
    cfg = dataclasses.replace(ExperimentConfig(), algorithm=algorithm, base_seed=3, takeover_steps=None, algo=algo, run_dir="runs/x")
    path = tmp_path / "config.json"
    path.write_text(json.dumps(dataclasses.asdict(cfg), default=str))
    assert load_config_json(path) == json.loads(path.read_text())


def test_export_names_a_damaged_config_json(run_dir, tmp_path):
    (run_dir / "config.json").write_bytes(b"\x00\x9c")
    with pytest.raises(RunDirError, match="config.json: not UTF-8 text"):
        export_corrections(run_dir, tmp_path / "export")


# --- case 10: teleoperation events of the wrong type ----------------------------------------
@pytest.mark.parametrize(
    "event",
    [
        DeviceEvent(action=(x for x in [0.1, 0.0, 0.0, 0.0]), takeover=True),
        DeviceEvent(action=[0.1, 0.0, 0.0, 0.0], takeover="yes"),
        DeviceEvent(action="0.1,0,0,0", takeover=True),
        DeviceEvent(action=[0.1, None, 0.0, 0.0], takeover=True),
        DeviceEvent(action=[[0.1, 0.0, 0.0, 0.0]], takeover=True),
        DeviceEvent(action={"x": 0.1}, takeover=True),
        "w",
        None,
    ],
    ids=["generator", "takeover-str", "str-action", "none-in-action", "nested", "dict", "not-an-event", "none"],
)
def test_a_wrongly_typed_teleop_event_is_dropped_and_counted(event):
    device = QueueDevice()
    op = TeleopOperator(device, action_dim=4)
    obs, td = torch.zeros(1, 39), TensorDict({}, [1])
    device.push(event)
    assert op.act(obs).tolist() == [[0.0] * 4] and not op(td).item()  # nothing taken over, no command
    assert op.num_dropped == 1 and op.num_events == 0
    device.push(DeviceEvent(action=torch.tensor([0.5, 0.0, 0.0, 1.0]), takeover=True))  # a good one still works
    assert op.act(obs).tolist() == [[0.5, 0.0, 0.0, 1.0]] and op(td).item() and op.num_events == 1


# --- the run lock ------------------------------------------------------------------------------
def test_a_run_lock_refuses_a_second_holder_naming_its_pid(tmp_path):
    with RunLock(tmp_path) as lock:
        assert (tmp_path / RunLock.FILE).read_text().strip() == str(os.getpid())
        with pytest.raises(RunDirError, match=f"in use by process {os.getpid()}") as err:
            RunLock(tmp_path).acquire()
        _one_line(err, tmp_path / RunLock.FILE)
        assert lock.held
    assert (tmp_path / RunLock.FILE).read_text() == ""  # released: emptied, never deleted
    with RunLock(tmp_path):
        pass


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    holder = (
        "import sys, time; from fdtorchrl.io import RunLock; RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(60)"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", holder, str(tmp_path)], env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(RunDirError, match=f"in use by process {proc.pid}"):
            RunLock(tmp_path).acquire()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert (tmp_path / RunLock.FILE).read_text().strip() == str(proc.pid)  # the killed holder's pid is still written ...
    with RunLock(tmp_path):  # ... but the kernel dropped its lock
        assert (tmp_path / RunLock.FILE).read_text().strip() == str(os.getpid())


def test_run_dir_errors_survive_pickling():
    err = RunDirError(Path("runs/x/config.json"), "not valid JSON")
    again = pickle.loads(pickle.dumps(err))
    assert str(again) == str(err) == "runs/x/config.json: not valid JSON" and isinstance(again, ValueError)


# --- found by benchmarks/integrity.py ------------------------------------------------------------
def test_an_export_without_its_checksum_is_refused(run_dir, tmp_path):
    out = export_corrections(run_dir, tmp_path / "export")
    info = json.loads((out / "info.json").read_text())
    del info["sha256"]
    (out / "info.json").write_text(json.dumps(info))
    with pytest.raises(RunDirError, match="key 'sha256' is None, expected a str") as err:
        load_corrections(out)
    _one_line(err, out / "info.json")


def test_observe_corrections_of_a_dict_raises_a_type_error(adapter):
    with pytest.raises(TypeError, match="corrections should be a TensorDict of correction chunks, got dict"):
        adapter.observe_corrections({keys.OBS: torch.zeros(4, 39)})


@pytest.mark.slow
def test_resume_of_a_config_naming_an_unknown_algorithm_is_one_line(run_dir):
    config = json.loads((run_dir / "config.json").read_text())
    (run_dir / "config.json").write_text(json.dumps({**config, "algorithm": "nope"}))
    root = Path(__file__).parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, str(root / "recipes" / "session.py"), "resume", str(run_dir)], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("error:") and "unknown algorithm 'nope'" in done.stderr


def test_a_deleted_episode_log_is_warned_about_and_a_garbled_line_dropped(run_dir, caplog):
    (run_dir / "episodes.jsonl").unlink()
    with caplog.at_level("WARNING", logger="fdtorchrl.session"):
        Session.open(run_dir).close()
    assert "episodes.jsonl is missing: the log of episodes 1-2 is lost" in caplog.text
    (run_dir / "episodes.jsonl").write_bytes(b'{"episode": 1}\n\x00\xffnot json\n')
    Session.open(run_dir).close()
    assert (run_dir / "episodes.jsonl").read_text() == '{"episode": 1}\n'


def test_a_planted_replay_source_is_refused_before_a_run_directory_is_made(run_dir, tmp_path):
    marker = tmp_path / "code-ran"
    plant_pickle(run_dir / CORRECTIONS, marker, listed=True)
    cfg = tiny_config(tmp_path, operator="replay", replay_from=str(run_dir), run_dir=str(tmp_path / "new"))
    with pytest.raises(RunDirError, match="non-tensor entries are never loaded"):
        Session.create(cfg)
    assert not (tmp_path / "new").exists() and not marker.exists()
