"""Full buffers and export loose ends.

Raw corrections are a person's work: past ``capacity`` they grow instead of overwriting, stay
checksummed, and resume whole; past ``max_capacity`` a batch is refused before anything is
written. Non-finite program-written fields are refused naming the key. An export cleans up the
temporary copy of a killed export, refuses a second writer in one line, and refuses a target
inside the run directory.
"""
import dataclasses
import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.data.buffers import DualReplayBuffer
from fdtorchrl.data import corrections as corrections_module
from fdtorchrl.data.corrections import check_rows, export_corrections, load_corrections
from fdtorchrl.data.storage import BufferFull, check_buffers, prune_buffers
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.io import CHECKPOINT, CONFIG, RunDirError, atomic_json_dump
from old_layout import old_adapter_state, old_buffer_state


def adapter(base, storage_dir, **settings):
    config = make_config("flowdagger", max_recon_error=None, max_noise_sq_norm=None, updates_per_episode=1, batch_size=8, **settings)
    return build("flowdagger", base, obs_dim=39, config=config, storage_dir=storage_dir)


def batch(n: int, start: int = 0, **fields) -> TensorDict:
    g = torch.Generator().manual_seed(start)
    td = {
        keys.OBS: torch.randn(n, 39, generator=g), keys.EXPERT_CHUNK: torch.rand(n, 4, 4, generator=g) * 2 - 1,
        keys.PROPOSED_ACTION: torch.zeros(n, 4, 4), keys.EPISODE: torch.zeros(n, dtype=torch.long), keys.STEP: torch.arange(start, start + n),
        keys.TIMESTAMP: torch.full((n,), 1.7e9, dtype=torch.float64),
    }
    return TensorDict({**td, **fields}, [n])


def save_run(run: Path, a, base) -> None:
    """What ``Session.save`` writes for the adapter ``a`` (whose buffers live under ``run/buffers``), and a config."""
    state = {"format": 1, "adapter": a.state_dict(), "algorithm": "flowdagger", "base_fingerprint": base.fingerprint(), "noise_shape": list(base.noise_shape)}
    torch.save(state, run / CHECKPOINT)
    prune_buffers(run / "buffers", state["adapter"])
    atomic_json_dump(dataclasses.asdict(ExperimentConfig(run_dir=str(run))), run / CONFIG)


def digest(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture
def small_run(metaworld_base, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    a = adapter(metaworld_base, run / "buffers", capacity=16)
    a.observe_corrections(batch(6))
    save_run(run, a, metaworld_base)
    return run


# --- defect 8: a full buffer of raw corrections --------------------------------------------------------------
def test_corrections_past_capacity_grow_and_all_resume_checksummed(metaworld_base, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    a = adapter(metaworld_base, run / "buffers", capacity=1000)
    for i in range(6):
        a.observe_corrections(batch(500, 500 * i))
    save_run(run, a, metaworld_base)
    state = torch.load(run / CHECKPOINT, weights_only=True)
    assert state["adapter"]["objects"]["corrections"]["fdtorchrl"]["sha256"] is not None  # the checksum stays on
    check_buffers(run / "buffers", state["adapter"])
    td, _ = load_corrections(run)
    assert td.batch_size[0] == 3000 and td[keys.STEP].tolist() == list(range(3000))  # none overwritten, in order
    resumed = adapter(metaworld_base, run / "buffers", capacity=1000)
    resumed.load_state_dict(state["adapter"])
    assert len(resumed.corrections) == len(resumed.buffers.interventions) == 3000
    assert resumed.corrections[:][keys.STEP].tolist() == list(range(3000))
    resumed.observe_corrections(batch(10, 3000))  # and it goes on after the last row
    assert resumed.corrections[:][keys.STEP][-11:].tolist() == list(range(2999, 3010))


def test_max_capacity_refuses_a_batch_before_anything_is_written(metaworld_base, tmp_path):
    a = adapter(metaworld_base, tmp_path / "buffers", capacity=8, max_capacity=16)
    a.observe_corrections(batch(12))
    before = digest(tmp_path / "buffers")
    with pytest.raises(BufferFull, match=r"holds 12 rows and may grow to max_capacity=16: 8 more.*none was stored"):
        a.observe_corrections(batch(8, 100))
    assert len(a.corrections) == len(a.buffers.interventions) == 12
    assert a.corrections[:][keys.STEP].tolist() == list(range(12))
    assert digest(tmp_path / "buffers") == before  # 0 bytes changed


@pytest.mark.parametrize("key, value", [(keys.PROPOSED_ACTION, float("inf")), (keys.TIMESTAMP, float("nan"))])
def test_a_non_finite_proposed_action_or_timestamp_is_refused_naming_the_key(metaworld_base, tmp_path, key, value):
    a = adapter(metaworld_base, tmp_path / "buffers", capacity=16)
    b = batch(4)
    b[key][2] = value
    with pytest.raises(ValueError, match=f"'{key}' holds a NaN or inf at row 2"):
        a.observe_corrections(b)
    assert len(a.corrections) == 0 and len(a.buffers.interventions) == 0
    with pytest.raises(ValueError, match=f"'{key}' holds a NaN or inf at row 2"):
        check_rows(b)  # a replayed record is checked the same way


# --- checkpoints of TorchRL's public pieces; the old layout still resumes -------------------------
def test_a_buffer_checkpoint_holds_torchrls_public_state_only(metaworld_base, tmp_path):
    a = adapter(metaworld_base, tmp_path / "buffers", capacity=16)
    a.observe_corrections(batch(6))
    state = a.state_dict()["objects"]
    for s in (state["corrections"], state["buffers"]["interventions"], state["buffers"]["autonomous"]):
        assert set(s) == {"fdtorchrl", "writer", "sampler"}  # no "_storage": TorchRL's private state-dict layout is not written
    assert state["corrections"]["fdtorchrl"]["rows"] == 6 and state["corrections"]["writer"] == a.corrections.writer.state_dict()
    memory = DualReplayBuffer(None, batch_size=4, capacity=8)
    memory.extend_autonomous(TensorDict({keys.OBS: torch.randn(3, 2), keys.NOISE_TARGET: torch.randn(3, 4, 2)}, [3]))
    again = DualReplayBuffer(None, batch_size=4, capacity=8)
    again.load_state_dict(memory.state_dict())
    assert len(again.autonomous) == 3 and (again.autonomous[:] == memory.autonomous[:]).all()
    bad = memory.state_dict()
    bad["autonomous"]["rows"][keys.OBS] = torch.randn(2, 2)  # a row short
    with pytest.raises(RunDirError, match="records 3 rows in memory for this buffer but holds no tensors of 3 rows"):
        DualReplayBuffer(None, batch_size=4, capacity=8).load_state_dict(bad)


@pytest.mark.parametrize("layouts", [True, False], ids=["old-layout", "before-layouts"])
def test_a_checkpoint_of_the_old_layout_resumes_whole(metaworld_base, tmp_path, layouts):
    run = tmp_path / "run"
    run.mkdir()
    capacity = 8 if layouts else 16  # buffers grew (to corrections_x16 here) only from the version that recorded layouts
    a = adapter(metaworld_base, run / "buffers", capacity=capacity)
    for i in range(3):
        a.observe_corrections(batch(5, 5 * i))
    old = old_adapter_state(a, layouts=layouts)
    assert "_storage" in old["objects"]["corrections"]
    check_buffers(run / "buffers", old)
    resumed = adapter(metaworld_base, run / "buffers", capacity=capacity)
    resumed.load_state_dict(old)
    assert len(resumed.corrections) == len(resumed.buffers.interventions) == 15
    assert resumed.corrections[:][keys.STEP].tolist() == list(range(15))
    resumed.observe_corrections(batch(2, 15))  # and it goes on after the last row, the writer's cursor restored
    assert resumed.corrections[:][keys.STEP].tolist() == list(range(17))
    memory = DualReplayBuffer(None, batch_size=4, capacity=8)
    memory.extend_autonomous(TensorDict({keys.OBS: torch.randn(3, 2), keys.NOISE_TARGET: torch.randn(3, 4, 2)}, [3]))
    again = DualReplayBuffer(None, batch_size=4, capacity=8)
    again.load_state_dict({"interventions": old_buffer_state(memory.interventions), "autonomous": old_buffer_state(memory.autonomous)})
    assert len(again.interventions) == 0 and len(again.autonomous) == 3 and (again.autonomous[:] == memory.autonomous[:]).all()


# --- defect 10: export loose ends -----------------------------------------------------------------------------
KILLED_EXPORT = """
import os, signal, sys, json
import fdtorchrl.data.corrections as c
class Killing:
    def dumps(self, *a, **k):
        os.kill(os.getpid(), signal.SIGKILL)  # killed mid-export: the data is written, info.json not
c.json = Killing()
c.export_corrections(sys.argv[1], sys.argv[2])
"""


@pytest.mark.slow
def test_a_killed_exports_temporary_copy_is_cleaned_by_the_next_export(small_run, tmp_path):
    out = tmp_path / "exports" / "corr"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", KILLED_EXPORT, str(small_run), str(out)], env=env, capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-500:]
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".corr.")], "the killed export left no temporary copy"
    user_file = out.parent / ".corr.notes"  # a user's file of a look-alike name is never removed
    user_file.write_text("mine")
    export_corrections(small_run, out)
    assert sorted(p.name for p in out.parent.iterdir()) == [".corr.notes", "corr"]
    assert load_corrections(out)[0].batch_size[0] == 6


def test_a_second_export_into_one_directory_is_refused_in_one_line(small_run, tmp_path, monkeypatch):
    out = tmp_path / "corr"
    real_dumps = corrections_module.json.dumps

    class Racing:  # another export renames its copy into OUT while this one writes
        def dumps(self, *args, **kwargs):
            out.mkdir()
            (out / "info.json").write_text("theirs")
            return real_dumps(*args, **kwargs)

    monkeypatch.setattr(corrections_module, "json", Racing())
    with pytest.raises(FileExistsError, match="exists .*export into a new directory") as err:
        export_corrections(small_run, out)
    assert "\n" not in str(err.value)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".corr")) == []  # no copy left
    assert (out / "info.json").read_text() == "theirs" and sorted(p.name for p in out.iterdir()) == ["info.json"]


def test_an_export_while_another_live_process_writes_out_is_refused(small_run, tmp_path):
    out = tmp_path / "corr"
    writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        copy = tmp_path / f".corr.export-{writer.pid}-abc123"
        (copy / "data").mkdir(parents=True)
        with pytest.raises(FileExistsError, match=f"another export \\(process {writer.pid}\\) is writing"):
            export_corrections(small_run, out)
        assert copy.is_dir() and not out.exists()
    finally:
        writer.kill()
        writer.wait()


@pytest.mark.parametrize("via_link", [False, True], ids=["path", "symlink"])
def test_an_export_into_the_run_directory_is_refused(small_run, tmp_path, via_link):
    before = digest(small_run)
    if via_link:
        (tmp_path / "link").symlink_to(small_run / "buffers")
        out = tmp_path / "link" / "x"
    else:
        out = tmp_path / "elsewhere" / ".." / "run" / "buffers" / "x"
    with pytest.raises(ValueError, match="is inside the run directory"):
        export_corrections(small_run, out)
    assert digest(small_run) == before and not (small_run / "buffers" / "x").exists()


@pytest.mark.slow
def test_a_session_stops_before_an_episode_its_corrections_buffer_could_not_keep(tmp_path):
    """At max_capacity the session stops before the next episode, not after a person's corrections were collected."""
    from tiny import tiny_config

    from fdtorchrl import Session

    Session.create(tiny_config(tmp_path, episodes=1)).run()
    run = tmp_path / "run"
    opened = Session.open(run)
    stored = len(opened.adapter.corrections)
    opened.close()
    config = json_load(run / CONFIG)
    config.update(episodes=2)
    config["algo"].update(capacity=stored, max_capacity=stored + config["max_episode_steps"] - 1)  # one episode could pass it
    atomic_json_dump(config, run / CONFIG)
    before = digest(run / "buffers")
    session = Session.open(run)
    with pytest.raises(BufferFull, match="max_capacity"):
        session.run()
    assert torch.load(run / CHECKPOINT, weights_only=True)["episode"] == 1  # no episode was run, none was half kept
    assert digest(run / "buffers") == before


def json_load(path: Path) -> dict:
    import json

    return json.loads(path.read_text())
