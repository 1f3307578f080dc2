"""The per-step stream a session records under ``steps/`` (fdtorchrl.data.steps): what a LeRobotDataset export reads."""
import dataclasses
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.data.steps import FRAMES, IMAGE_ROW, IMAGES, STEPS, StepRecorder, check_steps, fresh
from fdtorchrl.io import CHECKPOINT, RunDirError, safe_torch_load
from fdtorchrl.session import Session
from tiny import crash_on_update, tiny_config


def rollout(t: int, seed: int, *, render_every: int = 3, cameras=("front",)) -> TensorDict:
    """A camera env's one-episode rollout ``[1, T]``: images change only where rendered (the env repeats the last frame)."""
    g = torch.Generator().manual_seed(seed)
    images = {}
    for cam in cameras:
        drawn = torch.randint(0, 256, (t, 3, 8, 6), generator=g, dtype=torch.uint8)
        render = torch.arange(t) % render_every == render_every - 1  # the policy asks for the next observation here
        held = torch.cat([torch.ones(1, dtype=torch.bool), render[:-1]])
        idx = torch.cumsum(held.long(), 0) - 1
        images[cam] = drawn[held][idx]
    done = torch.zeros(t, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict(
        {
            keys.OBS: {keys.STATE: torch.randn(t, 4, generator=g), keys.IMAGES: images},
            keys.ACTION: torch.rand(t, 4, generator=g) * 2 - 1,
            keys.INTERVENED: torch.rand(t, 1, generator=g) < 0.3,
            keys.RENDER: (torch.arange(t) % render_every == render_every - 1).view(t, 1),
            keys.NEXT: {keys.REWARD: torch.randn(t, 1, generator=g), keys.SUCCESS: torch.rand(t, 1, generator=g) < 0.1, keys.DONE: done},
        },
        [t],
    )
    return td.unsqueeze(0)


def frames_of(rec: StepRecorder) -> TensorDict:
    return rec.rows()[0]


def test_images_round_trip_bit_for_bit_and_are_stored_only_where_rendered(tmp_path):
    rec = StepRecorder(tmp_path / STEPS, capacity=8)  # small: both buffers grow on the way
    eps = [rollout(10, 1), rollout(7, 2)]
    for i, ep in enumerate(eps, 1):
        rec.record(ep, episode=i)
    state = rec.state_dict()
    rows = check_steps(tmp_path / STEPS, state)  # read back from the files, tensors-only
    frames, images = rows[FRAMES], rows[IMAGES]
    both = torch.cat([e.reshape(-1) for e in eps])
    assert frames.batch_size[0] == 17 and images.batch_size[0] == sum(int(fresh(e.reshape(-1)).sum()) for e in eps) == 4 + 3
    assert torch.equal(frames.get(keys.ACTION), both.get(keys.ACTION)) and torch.equal(frames.get(keys.INTERVENED), both.get(keys.INTERVENED))
    assert torch.equal(frames.get((keys.OBS, keys.STATE)), both.get((keys.OBS, keys.STATE)))
    assert frames.get(keys.EPISODE).tolist() == [1] * 10 + [2] * 7 and frames.get(keys.STEP).tolist() == list(range(10)) + list(range(7))
    got = images.get((keys.IMAGES, "front"))[frames.get(IMAGE_ROW)]  # each frame's image: the last one rendered at or before it
    assert got.dtype == torch.uint8 and torch.equal(got, both.get((keys.OBS, keys.IMAGES, "front")))


def test_a_resumed_recorder_overwrites_the_partial_episode_a_kill_left(tmp_path):
    rec = StepRecorder(tmp_path / STEPS, capacity=8)
    rec.record(rollout(6, 1), episode=1)
    checkpoint = rec.state_dict()
    rec.record(rollout(9, 99), episode=2)  # written, then killed before the next checkpoint
    resumed = StepRecorder(tmp_path / STEPS, capacity=8)
    resumed.load_state_dict(checkpoint)
    assert len(resumed) == 6
    replay = rollout(5, 2)
    resumed.record(replay, episode=2)
    rows = check_steps(tmp_path / STEPS, resumed.state_dict())[FRAMES]
    assert rows.batch_size[0] == 11 and rows.get(keys.EPISODE).tolist() == [1] * 6 + [2] * 5
    assert torch.equal(rows.get(keys.ACTION)[6:], replay.reshape(-1).get(keys.ACTION))


@pytest.mark.parametrize("buffer,file", [(FRAMES, "action.memmap"), (IMAGES, "images/front.memmap")])
def test_a_tampered_step_file_is_refused(tmp_path, buffer, file):
    rec = StepRecorder(tmp_path / STEPS)
    rec.record(rollout(6, 1), episode=1)
    state = rec.state_dict()
    check_steps(tmp_path / STEPS, state)
    path = tmp_path / STEPS / buffer / file
    data = bytearray(path.read_bytes())
    data[3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(RunDirError, match="SHA-256"):
        check_steps(tmp_path / STEPS, state)
    with pytest.raises(RunDirError, match="no valid state"):
        check_steps(tmp_path / STEPS, {FRAMES: state[FRAMES]})


def test_a_state_env_records_its_vector_and_no_images(tmp_path):
    rec = StepRecorder(None)
    td = rollout(5, 3)
    td.set(keys.OBS, torch.randn(1, 5, 39))
    rec.record(td, episode=1)
    frames = frames_of(rec)
    assert frames.get(keys.OBS).shape == (5, 39) and frames.get(IMAGE_ROW).tolist() == [-1] * 5 and len(rec.images) == 0


@pytest.mark.slow
def test_a_session_records_every_step_and_a_resume_replays_the_killed_episode(tmp_path):
    cfg = tiny_config(tmp_path, episodes=3, eval_every=3, eval_in_background=False)
    reference = dataclasses.replace(cfg, run_dir=str(tmp_path / "reference"))
    ref = Session.create(reference)
    ref.run()
    session = Session.create(dataclasses.replace(cfg, run_dir=str(tmp_path / "crashed")))
    crash_on_update(session, 2)  # episode 2's steps are already written under steps/
    with pytest.raises(KeyboardInterrupt):
        session.run()
    Session.open(tmp_path / "crashed").run()
    got, want = (check_steps(Path(d) / STEPS, safe_torch_load(Path(d) / CHECKPOINT)["steps"])[FRAMES] for d in (tmp_path / "crashed", tmp_path / "reference"))
    assert got.batch_size[0] == 3 * cfg.max_episode_steps and got.get(keys.EPISODE).unique().tolist() == [1, 2, 3]
    assert all(torch.equal(got.get(k), want.get(k)) for k in (keys.OBS, keys.ACTION, keys.INTERVENED, keys.SUCCESS))
    intervened = sum(json.loads(ln)["totals"]["intervened_steps"] for ln in (tmp_path / "reference" / "episodes.jsonl").read_text().splitlines()[-1:])
    assert int(want.get(keys.INTERVENED).sum()) == intervened
    path = tmp_path / "crashed" / STEPS / FRAMES / "intervened.memmap"
    path.write_bytes(bytes(b ^ 1 for b in path.read_bytes()))
    with pytest.raises(RunDirError, match="SHA-256"):
        Session.open(tmp_path / "crashed")



def test_a_camera_envs_rollout_is_rebuilt_from_its_rendered_images_alone(tmp_path):
    pytest.importorskip("metaworld")
    from fdtorchrl.envs import make_env
    from tiny import render_every

    env = make_env("reach-v3", cameras=("corner",), image_size=16, max_episode_steps=20, seed=0)
    td = env.rollout(20, render_every(env, 4))
    env.close()
    rec = StepRecorder(tmp_path / STEPS)
    rec.record(td, episode=1)
    rows = check_steps(tmp_path / STEPS, rec.state_dict())
    shown = td.get((keys.OBS, keys.IMAGES, "corner"))  # what the policy was handed at each step
    assert rows[IMAGES].batch_size[0] == 1 + int(td.get(keys.RENDER)[:-1].sum()) < 20  # the reset's image and each rendered one
    assert torch.equal(rows[IMAGES].get((keys.IMAGES, "corner"))[rows[FRAMES].get(IMAGE_ROW)], shown)
