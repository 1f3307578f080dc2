"""Sessions survive crashes: checkpoint every episode, resume, same numbers as a run never killed."""
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from fdtorchrl.io import atomic_json_dump, safe_torch_load
from fdtorchrl.session import CHECKPOINT, Session
from tiny import crash_on_update, tiny_config


def _weights(run_dir: Path) -> dict:
    return safe_torch_load(run_dir / "noise_policy.pt")["state_dict"]


def _same_run(a: dict, b: dict, dir_a: Path, dir_b: Path) -> None:
    assert [e["success_rate"] for e in a["evaluations"]] == [e["success_rate"] for e in b["evaluations"]]
    assert a["totals"] == b["totals"]
    wa, wb = _weights(dir_a), _weights(dir_b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.fixture
def reference(tmp_path):
    cfg = tiny_config(tmp_path, episodes=4, eval_every=2, run_dir=str(tmp_path / "reference"))
    return cfg, Session.create(cfg).run()


@pytest.mark.slow
def test_a_session_that_crashed_mid_episode_resumes_to_the_same_numbers(tmp_path, reference):
    cfg, expected = reference
    cfg = dataclasses.replace(cfg, run_dir=str(tmp_path / "crashed"))
    session = Session.create(cfg)
    crash_on_update(session, 3)  # episode 3's corrections are already written to the on-disk buffers
    with pytest.raises(KeyboardInterrupt):
        session.run()
    assert safe_torch_load(tmp_path / "crashed" / CHECKPOINT)["episode"] == 2
    resumed = Session.open(tmp_path / "crashed").run()
    _same_run(expected, resumed, tmp_path / "reference", tmp_path / "crashed")
    lines = (tmp_path / "crashed" / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(ln)["episode"] for ln in lines] == [1, 2, 3, 4]


@pytest.mark.slow
def test_kill_9_at_random_moments_then_resume(tmp_path, reference):
    cfg, expected = reference
    run_dir = tmp_path / "killed"
    run_dir.mkdir()
    shutil.copy(tmp_path / "reference" / "base.pt", run_dir / "base.pt")  # a resumed session reads its base from its own directory only
    atomic_json_dump(dataclasses.asdict(dataclasses.replace(cfg, run_dir=str(run_dir), base_path="base.pt")), run_dir / "config.json")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "fdtorchrl.session", "resume", str(run_dir)]
    for kill_after in (1, 2, 3):  # kill once the checkpoint reaches this episode, plus a random delay
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            ckpt = run_dir / CHECKPOINT
            if ckpt.exists() and safe_torch_load(ckpt)["episode"] >= kill_after:
                break
            time.sleep(0.05)
        time.sleep(float(torch.rand(()) * 0.3))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        state = safe_torch_load(run_dir / CHECKPOINT)  # every checkpoint left behind loads
        assert state["episode"] >= kill_after
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    resumed = json.loads((run_dir / "metrics.json").read_text())
    _same_run(expected, resumed, tmp_path / "reference", run_dir)
    logged = [json.loads(ln)["episode"] for ln in (run_dir / "episodes.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3, 4]  # one line per episode, none from a killed process left over


@pytest.mark.slow
def test_resume_refuses_a_checkpoint_of_another_base(tmp_path, reference, metaworld_base):
    with pytest.raises(ValueError, match="was written for base [0-9a-f]{16}.*but this session's base is [0-9a-f]{16}"):
        Session.open(tmp_path / "reference", base=metaworld_base)  # another base policy than the run's base.pt


@pytest.mark.slow
def test_a_truncated_checkpoint_is_named_and_a_new_session_never_overwrites_one(tmp_path, reference):
    cfg, _ = reference
    with pytest.raises(FileExistsError, match="already holds a session"):
        Session.create(cfg)
    ckpt = tmp_path / "reference" / CHECKPOINT
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    with pytest.raises(ValueError, match="could not be loaded \\(corrupt, truncated"):
        Session.open(tmp_path / "reference")


@pytest.mark.parametrize("name", ["flowdagger", "frozen", "sft", "lora_dagger", "residual_dagger", "dsrl"])
def test_every_algorithm_state_round_trips_through_a_checkpoint(tmp_path, name, metaworld_base):
    from fdtorchrl.algorithms import build, make_config

    base = metaworld_base
    a = build(name, base, obs_dim=39, config=make_config(name), storage_dir=tmp_path / "a")
    for obj in a.stateful().values():  # move every generator and weight away from a fresh build's
        if isinstance(obj, torch.Generator):
            torch.randn(3, generator=obj)
        elif isinstance(obj, torch.nn.Module):
            with torch.no_grad():
                for p in obj.parameters():
                    p.add_(0.5)
    for c in a.counters:
        head, _, leaf = c.rpartition(".")
        owner = a if not head else getattr(a, head)
        setattr(owner, leaf, 3)
    torch.save(a.state_dict(), tmp_path / "state.pt")
    b = build(name, base, obs_dim=39, config=make_config(name), storage_dir=tmp_path / "a")
    b.load_state_dict(safe_torch_load(tmp_path / "state.pt"))
    for key, obj in a.stateful().items():
        other = b.stateful()[key]
        if isinstance(obj, torch.Generator):
            assert torch.equal(obj.get_state(), other.get_state()), key
        elif isinstance(obj, torch.nn.Module):
            sa, sb = obj.state_dict(), other.state_dict()
            assert all(torch.equal(sa[k], sb[k]) for k in sa), key
    assert all(_attr(b, c) == 3 for c in a.counters)


def _attr(obj, path):
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _snapshot(run_dir: Path) -> dict:
    return {p.relative_to(run_dir): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file() and p.name != "session.lock"}


@pytest.mark.slow
def test_one_process_at_a_time_and_a_missing_checkpoint_is_refused_not_restarted(tmp_path, reference):
    from fdtorchrl.io import RunDirError

    run_dir = tmp_path / "reference"
    first = Session.open(run_dir)  # holds the lock until closed
    try:
        with pytest.raises(RunDirError, match=f"in use by process {os.getpid()}"):
            Session.open(run_dir)
    finally:
        first.close()
    (run_dir / CHECKPOINT).unlink()
    before = _snapshot(run_dir)
    with pytest.raises(RunDirError, match="session.pt: missing, beside episodes.jsonl, buffers, steps: refusing to start over"):
        Session.open(run_dir)
    assert _snapshot(run_dir) == before  # a refused resume changes no byte
    restarted = Session.open(run_dir, restart=True)
    assert restarted.episode == 0 and not (run_dir / "episodes.jsonl").exists()
    restarted.close()
