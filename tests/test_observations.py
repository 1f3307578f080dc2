"""Multi-modal observations end to end: a TensorDict of cameras and state through the session, its buffers and files."""
import hashlib
import os
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.data.corrections import export_corrections, load_corrections
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.observations import check_observation
from fdtorchrl.policies.steered import ChunkExecutor
from fdtorchrl.runs import load_run
from fdtorchrl.session import Session
from tiny import camera_base, crash_on_update
from user_env import CameraPointEnv, GoalOperator, PointEnv, PrivilegedGoalOperator


def config(tmp_path, **overrides) -> ExperimentConfig:
    settings = dict(
        task="point", episodes=3, eval_every=3, eval_episodes=2, max_episode_steps=30, gate="random", random_takeover=(2, 6), takeover_steps=8,
        algo={"updates_per_episode": 3, "batch_size": 8, "hidden": 16, "successful_only": False, "max_noise_sq_norm": None, "max_recon_error": 1.0},
        run_dir=str(tmp_path / "run"), progress=False, logger="",
    )
    return ExperimentConfig(**{**settings, **overrides})


def snapshot(directory: Path) -> dict[str, str]:
    """Every file's hash but the lock's (which holds whoever has the session open)."""
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.rglob("*")) if p.is_file() and p.name != "session.lock"}


def two_cameras():
    return CameraPointEnv(cameras=("top", "side"))


@pytest.mark.slow
def test_a_vector_env_and_a_two_camera_env_run_the_same_session(tmp_path):
    from conftest import LinearFieldPolicy

    vector = Session.create(config(tmp_path / "v"), base=LinearFieldPolicy(rate=-1.0, horizon=4, action_dim=2), env_fn=PointEnv, operator=GoalOperator()).run()
    cameras = Session.create(config(tmp_path / "c"), base=camera_base(cameras=("top", "side")), env_fn=two_cameras, operator=PrivilegedGoalOperator()).run()
    for metrics in (vector, cameras):
        assert metrics["totals"]["updates"] == 9 and metrics["totals"]["kept"] > 0  # learning steps ran on inverted corrections
    rows, _ = load_corrections(tmp_path / "c" / "run")
    images = rows.get((keys.OBS, keys.IMAGES, "side"))
    assert images.dtype == torch.uint8 and images.shape[1:] == (3, 8, 8) and int(images.max()) == 255  # bytes, with the goal in them
    assert rows.get((keys.OBS, keys.STATE)).dtype == torch.float32
    assert keys.PRIVILEGED not in rows.get(keys.OBS).keys()  # the teacher's state is not the policy's observation
    from fdtorchrl.data.memmap import read_layout

    stored = {d.name: set(read_layout(d)[1]) for d in (tmp_path / "c" / "run" / "buffers").iterdir()}
    assert {"observation/images/side", "observation/state"} <= stored["corrections"]  # the images are stored once, with the corrections
    assert "base_features" in stored["interventions"] and not any(k.startswith("observation") for k in stored["interventions"] | stored["autonomous"])


def test_images_round_trip_through_the_buffers_an_export_and_a_resume_bit_for_bit(tmp_path):
    cfg = config(tmp_path, episodes=4, eval_every=4)
    session = Session.create(cfg, base=camera_base(), env_fn=CameraPointEnv, operator=PrivilegedGoalOperator())
    crash_on_update(session, 3)  # episode 3's corrections are on disk, its checkpoint is not
    with pytest.raises(KeyboardInterrupt):
        session.run()
    session.close()
    before, _ = load_corrections(cfg.run_dir)  # as of the last checkpoint: episodes 1 and 2
    assert before.batch_size[0] > 0 and before.get((keys.OBS, keys.IMAGES, "top")).dtype == torch.uint8
    resumed = Session.open(cfg.run_dir, base=camera_base(), env_fn=CameraPointEnv, operator=PrivilegedGoalOperator())
    metrics = resumed.run()
    assert metrics["totals"]["updates"] == 12
    after, _ = load_corrections(cfg.run_dir)
    n = before.batch_size[0]
    assert after.batch_size[0] > n and (after[:n] == before).all()  # the checkpointed rows, bit for bit
    export_corrections(cfg.run_dir, tmp_path / "export")
    exported, _ = load_corrections(tmp_path / "export")
    assert (exported == after).all() and exported.get((keys.OBS, keys.IMAGES, "top")).dtype == torch.uint8
    _, noise_policy, steered = load_run(cfg.run_dir, base=camera_base())  # a user's own base: no base.pt
    td = TensorDict({keys.OBS: after[:3].get(keys.OBS)}, [3])
    assert steered(td).get(keys.ACTION_CHUNK).shape == (3, 4, 2)


def _rollout(env, actor, steps):
    executor = ChunkExecutor(actor, execute_steps=4)
    return env.rollout(steps, executor, break_when_any_done=False, auto_reset=True)


def test_the_base_features_encoder_encodes_once_per_decision_and_frames_are_rendered_only_there(tmp_path):
    from fdtorchrl.algorithms import build

    base = camera_base()
    adapter = build("flowdagger", base, obs_dim=None)
    assert adapter.encoder == "base_features"
    adapter.steering.use_policy.fill_(True)  # deploy the (untrained) noise policy: it reads the base's features
    env = DeploymentEnv(CameraPointEnv, base, num_envs=2)()
    base.encodes = 0
    rollout = _rollout(env, adapter.actor, 20)
    steps_with_a_decision = int(rollout.get(keys.CHUNK_START).reshape(2, -1).any(0).sum())
    assert base.encodes == steps_with_a_decision  # one batched encode per decision: the noise policy reads its features, no second pass
    assert keys.BASE_FEATURES in adapter.noise_policy.in_keys


def test_frames_are_rendered_only_at_decision_points():
    from torchrl.envs import StepCounter, TransformedEnv

    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import SteeredPolicy

    base = camera_base()
    actor = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0)))
    env = TransformedEnv(CameraPointEnv(horizon=100, batch_size=(1,)), StepCounter())
    rollout = env.rollout(40, ChunkExecutor(actor, execute_steps=4), break_when_any_done=False)
    decisions = int(rollout.get(keys.CHUNK_START).sum())
    assert decisions == 10  # one chunk every 4 steps
    assert env.base_env.renders == decisions + 1  # the reset's frame and one before each later decision; the last asks for step 40's


BAD = {
    "missing camera": (lambda obs: obs.exclude((keys.IMAGES, "top")), "'images.top'", "missing"),
    "HWC image": (lambda obs: obs.set((keys.IMAGES, "top"), obs.get((keys.IMAGES, "top")).permute(0, 2, 3, 1).contiguous()), "'images.top'", "HWC"),
    "float image in [0, 255]": (lambda obs: obs.set((keys.IMAGES, "top"), obs.get((keys.IMAGES, "top")).float()), "'images.top'", "[0, 255]"),
    "wrong size": (lambda obs: obs.set((keys.IMAGES, "top"), torch.zeros(obs.batch_size[0], 3, 6, 6, dtype=torch.uint8)), "'images.top'", "[3, 8, 8]"),
    "NaN state": (lambda obs: obs.set(keys.STATE, torch.full_like(obs.get(keys.STATE), float("nan"))), "'state'", "NaN"),
}


@pytest.mark.parametrize("defect", sorted(BAD))
def test_a_bad_observation_is_refused_naming_the_key(defect):
    base = camera_base()
    env = CameraPointEnv(batch_size=(2,))
    obs = env.reset().get(keys.OBS)
    damage, key, words = BAD[defect]
    with pytest.raises(ValueError, match=f"{key}.*{words}|{words}.*{key}") as err:
        check_observation(damage(obs.clone()), base.observation_spec)
    assert "\n" not in str(err.value)


class DamagedCameraEnv(CameraPointEnv):
    """Emits a bad observation (one of :data:`BAD`) from step ``at`` of every episode that starts after ``arm_at`` resets of any copy."""

    resets, arm_at = 0, None

    def __init__(self, defect: str, at: int = 1):
        super().__init__()
        self.defect, self.at = defect, at

    def _reset(self, td):
        DamagedCameraEnv.resets += 1
        self.damaged = DamagedCameraEnv.arm_at is not None and DamagedCameraEnv.resets > DamagedCameraEnv.arm_at
        return super()._reset(td)

    def _step(self, td):
        out = super()._step(td)
        if self.damaged and int(out.get("t")) >= self.at:
            obs = BAD[self.defect][0](out.get(keys.OBS).unsqueeze(0)).squeeze(0)
            out = out.exclude(keys.OBS)
            out.set(keys.OBS, obs)
        return out


def test_a_bad_observation_mid_episode_stops_the_session_and_changes_no_file(tmp_path):
    defect = "NaN state"  # (a float image mid-episode is cast back to the spec's uint8 by TorchRL's SerialEnv buffers)
    cfg = config(tmp_path, episodes=3, eval_in_background=False)
    session = Session.create(cfg, base=camera_base(), env_fn=lambda: DamagedCameraEnv(defect), operator=PrivilegedGoalOperator())
    saved, save = [], session.save

    def save_and_snapshot():
        save()
        saved.append(snapshot(Path(cfg.run_dir)))

    session.save = save_and_snapshot
    DamagedCameraEnv.arm_at = DamagedCameraEnv.resets + 1  # the first adaptation episode is clean, the second goes bad
    try:
        with pytest.raises(ValueError, match=BAD[defect][1]):
            session.run()
    finally:
        DamagedCameraEnv.arm_at = None
        session.close()
    assert len(saved) == 1 and any(name.startswith("buffers/") for name in saved[-1])  # episode 1 was stored
    assert snapshot(Path(cfg.run_dir)) == saved[-1]  # the refused episode changed no file


class HWCCameraEnv(CameraPointEnv):
    """Declares CHW images and returns HWC ones."""

    def _obs(self, full, t, mask):
        out = super()._obs(full, t, mask)
        obs = out[keys.OBS]
        out[keys.OBS] = TensorDict({keys.STATE: obs.get(keys.STATE), keys.IMAGES: {"top": obs.get((keys.IMAGES, "top")).movedim(-3, -1).contiguous()}}, obs.batch_size)
        return out


def test_an_env_whose_images_do_not_match_its_specs_is_refused_before_anything_is_written(tmp_path):
    cfg = config(tmp_path)
    with pytest.raises(ValueError, match=r"images\.top.*HWC"):
        Session.create(cfg, base=camera_base(), env_fn=HWCCameraEnv, operator=PrivilegedGoalOperator())
    assert not Path(cfg.run_dir).exists()


@pytest.mark.slow
def test_a_metaworld_camera_session_runs_from_its_config(tmp_path):
    """``--base.family pixel_flow_matching --base.cameras corner``: the pixel env, the pixel base pretrained on its demos, FlowDAgger on the base's features."""
    from fdtorchrl.pretrain import PretrainConfig

    base = PretrainConfig(task="hammer-v3", family="pixel_flow_matching", cameras="corner", image_size=32, num_demos=2, train_steps=10, hidden=32, depth=1, batch_size=16)
    cfg = ExperimentConfig(task="hammer-v3", episodes=2, eval_every=2, eval_episodes=1, max_episode_steps=30, gate="random", random_takeover=(2, 8), takeover_steps=10,
                           base=base, algo={"updates_per_episode": 3, "batch_size": 8, "successful_only": False, "hidden": 16, "max_recon_error": 1.0},
                           run_dir=str(tmp_path / "run"), cache_dir=str(tmp_path / "cache"), progress=False, logger="", eval_in_background=False)
    metrics = Session.create(cfg).run()
    assert metrics["totals"]["updates"] == 6 and metrics["totals"]["kept"] > 0
    rows, _ = load_corrections(cfg.run_dir)
    assert rows.get((keys.OBS, keys.IMAGES, "corner")).shape[1:] == (3, 32, 32) and rows.get((keys.OBS, keys.STATE)).shape[1:] == (4,)


def test_screening_dict_corrections_drops_the_nan_row_and_takes_an_episode_without_any():
    from fdtorchrl.bounds import ActionBounds
    from fdtorchrl.data.validation import screen_chunks

    obs = TensorDict({"state": torch.zeros(3, 4), "images": {"top": torch.full((3, 3, 8, 8), 7, dtype=torch.uint8)}}, [3])
    obs["state"][1, 0] = float("nan")
    td = TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: torch.zeros(3, 4, 2)}, [3])
    kept, dropped = screen_chunks(td, (4, 2), bounds=ActionBounds.box(-1.0, 1.0, 2))
    assert dropped == 1 and kept.batch_size == (2,) and kept[keys.OBS, "images", "top"].dtype == torch.uint8
    assert bool((kept[keys.OBS, "images", "top"] == 7).all())
    kept, dropped = screen_chunks(td[:0], (4, 2), bounds=ActionBounds.box(-1.0, 1.0, 2))  # an episode the operator never corrected
    assert dropped == 0 and kept.batch_size == (0,)


def test_the_own_conv_encoder_normalises_the_state_stored_before_its_first_update():
    """The proprioception beside own_conv's cameras comes in the robot's units: fit once, from both buffers' rows."""
    from fdtorchrl.algorithms import build
    from fdtorchrl.algorithms.flowdagger import FlowDAggerConfig

    base = camera_base()
    adapter = build("flowdagger", base, obs_dim=None, config=FlowDAggerConfig(encoder="own_conv", updates_per_episode=2, batch_size=8, hidden=16))
    g = torch.Generator().manual_seed(0)

    def rows(shift):
        state = shift + 0.05 * torch.randn(40, 2, generator=g)  # hand positions: offsets of 0.5 and 2, spreads of 0.05
        images = TensorDict({"top": torch.randint(0, 256, (40, 3, 8, 8), dtype=torch.uint8, generator=g)}, [40])
        obs = TensorDict({keys.STATE: state, keys.IMAGES: images}, [40])
        return TensorDict({keys.OBS: obs, keys.NOISE_TARGET: torch.randn(40, *base.noise_shape, generator=g)}, [40])

    first = rows(torch.tensor([0.5, 2.0]))
    adapter.buffers.extend_autonomous(first)
    norm = adapter.noise_policy.module.obs_norm
    assert torch.equal(norm.mean, torch.zeros_like(norm.mean))  # nothing fitted before an update
    assert adapter.update()["updates"] == 2
    state = first.get((keys.OBS, keys.STATE))
    assert torch.allclose(norm.mean, state.mean(0)) and torch.allclose(norm.std, state.std(0))
    fitted = norm.state_dict()
    adapter.buffers.extend_autonomous(rows(torch.full((2,), 5.0)))
    adapter.update()
    assert all(torch.equal(v, norm.state_dict()[k]) for k, v in fitted.items())  # fit once: later rows do not move it


def test_the_base_features_encoder_normalises_the_features_stored_before_its_first_update():
    from fdtorchrl.algorithms import build
    from fdtorchrl.algorithms.flowdagger import FlowDAggerConfig

    base = camera_base()
    adapter = build("flowdagger", base, obs_dim=None, config=FlowDAggerConfig(updates_per_episode=2, batch_size=8))
    g = torch.Generator().manual_seed(0)
    features = 0.3 + 0.2 * torch.randn(40, base.feature_dim, generator=g)
    features[:, 0] = 0.5  # an entry that never moves: floored, not divided by ~0
    rows = lambda f: TensorDict({keys.BASE_FEATURES: f, keys.NOISE_TARGET: torch.randn(f.shape[0], *base.noise_shape, generator=g)}, [f.shape[0]])
    adapter.buffers.extend_autonomous(rows(features))
    norm = adapter.noise_policy.module.obs_norm
    assert torch.equal(norm.mean, torch.zeros_like(norm.mean))  # nothing fitted before an update
    assert adapter.update()["updates"] == 2
    spread = features.std(0)
    assert torch.allclose(norm.mean, features.mean(0)) and torch.allclose(norm.std[1:], spread[1:])
    assert float(norm.std[0]) == pytest.approx(0.1 * float(torch.cat([torch.full((1,), 1e-3), spread[1:]]).median()), rel=1e-5)
    fitted = norm.state_dict()
    adapter.buffers.extend_autonomous(rows(5.0 + features))
    adapter.update()
    assert all(torch.equal(v, norm.state_dict()[k]) for k, v in fitted.items())  # fit once: later rows do not move it
