"""The image-conditioned base (fdtorchrl.policies.pixels) and its pretraining settings: tiny sizes, random images."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.operators.base import Operator
from fdtorchrl.policies import get_family, load_policy
from fdtorchrl.policies.pixels import PixelFlowMatchingConfig, PixelFlowMatchingPolicy, shift_images
from fdtorchrl.pretrain import NoisyExpertPolicy, PretrainConfig, demo_chunks, train_flow_matching

SIZES = dict(state_dim=4, action_dim=3, cameras="corner,gripperPOV", image_size=16, horizon=4, num_steps=3, cond_dim=8, hidden=16, depth=1, image_features=8, shift=2)


@pytest.fixture
def policy():
    torch.manual_seed(0)
    return PixelFlowMatchingPolicy(PixelFlowMatchingConfig(**SIZES))


def test_family_is_registered_and_samples_a_chunk_per_observation(policy):
    assert get_family("pixel_flow_matching") is PixelFlowMatchingPolicy
    obs = policy.random_observation(5, torch.Generator().manual_seed(1))
    assert policy.observation_spec.is_in(obs[0])
    with torch.no_grad():
        chunk = policy.sample(obs, torch.randn(5, *policy.noise_shape))
        cond = policy.encode(obs)
    assert chunk.shape == (5, 4, 3) and torch.isfinite(chunk).all()
    assert policy.features(cond).shape == (5, policy.feature_dim) == (5, 8)
    policy.check_deterministic(39)


def test_images_and_state_both_move_the_conditioning(policy):
    obs = policy.random_observation(2, torch.Generator().manual_seed(1))
    other = obs.clone()
    other.set((keys.IMAGES, "gripperPOV"), 255 - obs.get((keys.IMAGES, "gripperPOV")))
    moved = obs.clone()
    moved.set(keys.STATE, obs.get(keys.STATE) + 1)
    with torch.no_grad():
        base = policy.encode(obs)
        assert not torch.allclose(base, policy.encode(other))
        assert not torch.allclose(base, policy.encode(moved))


def test_sample_encodes_once(policy, monkeypatch):
    calls = []
    encode = policy.encode
    monkeypatch.setattr(policy, "encode", lambda obs: calls.append(obs.batch_size) or encode(obs))
    with torch.no_grad():
        policy.sample(policy.random_observation(3), torch.randn(3, *policy.noise_shape))
    assert calls == [torch.Size([3])]


def _bad(obs: TensorDict, what: str) -> TensorDict:
    obs = obs.clone()
    img = obs.get((keys.IMAGES, "corner"))
    if what == "missing":
        del obs[(keys.IMAGES, "corner")]
    elif what == "hwc":
        obs = TensorDict({keys.STATE: obs.get(keys.STATE), keys.IMAGES: {"corner": img.permute(0, 2, 3, 1), "gripperPOV": img.permute(0, 2, 3, 1)}}, batch_size=[2])
    elif what == "float":
        obs.set((keys.IMAGES, "corner"), img.float())
    elif what == "size":
        obs = TensorDict({keys.STATE: obs.get(keys.STATE), keys.IMAGES: {"corner": img[..., :12, :12], "gripperPOV": img}}, batch_size=[2])
    elif what == "nan":
        obs.get(keys.STATE)[1, 2] = float("nan")
    return obs


@pytest.mark.parametrize("what, message", [
    ("missing", r"\('observation', 'images', 'corner'\) is missing \(cameras given: \['gripperPOV'\]\); expected uint8 \[\*B, 3, 16, 16\]"),
    ("hwc", r"\('observation', 'images', 'corner'\) has shape \[2, 16, 16, 3\], which is HWC; expected CHW \[\*B, 3, 16, 16\]"),
    ("float", r"\('observation', 'images', 'corner'\) is torch.float32; expected uint8 in 0..255"),
    ("size", r"\('observation', 'images', 'corner'\) has shape \[2, 3, 12, 12\]; expected uint8 \[2, 3, 16, 16\]"),
    ("nan", r"\('observation', 'state'\) holds NaN or infinite values"),
])
def test_bad_observations_get_one_line_naming_the_key(policy, what, message):
    obs = _bad(policy.random_observation(2), what)
    with pytest.raises(ValueError, match=message) as err:
        policy.sample(obs, torch.zeros(2, *policy.noise_shape))
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="observation is a Tensor; pixel_flow_matching reads a TensorDict"):
        policy.encode(torch.zeros(2, 4))


def test_checkpoint_round_trip_is_bit_identical(policy, tmp_path):
    policy.state_norm.fit(torch.randn(50, 4) * 3 + 1)
    path = tmp_path / "base.pt"
    policy.save(path)
    assert torch.load(path, weights_only=True)["family"] == "pixel_flow_matching"
    loaded = load_policy(path)
    assert isinstance(loaded, PixelFlowMatchingPolicy) and loaded.config == policy.config
    assert PixelFlowMatchingPolicy.load(path).fingerprint() == policy.fingerprint()
    obs, noise = policy.random_observation(4), torch.randn(4, *policy.noise_shape)
    with torch.no_grad():
        assert torch.equal(loaded.sample(obs, noise), policy.sample(obs, noise))


def test_shift_images_translates_each_image_within_the_shift():
    h = w = 10
    images = torch.arange(h * w, dtype=torch.uint8).view(1, 1, h, w).expand(6, 3, h, w).contiguous()
    out = shift_images(images, 2, torch.Generator().manual_seed(0))
    assert out.shape == images.shape and out.dtype == torch.uint8
    idx = torch.arange(h)
    shifts = set()
    for n in range(6):
        found = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
                 if torch.equal(out[n], images[n][:, (idx + dy).clamp(0, h - 1)][:, :, (idx + dx).clamp(0, w - 1)])]
        assert found, f"image {n} is not a shift of its input"
        shifts.add(found[0])
    assert len(shifts) > 1  # each image gets its own shift
    assert shift_images(images, 0) is images


@pytest.mark.slow
def test_a_few_training_steps_reduce_the_loss_on_a_fixed_dataset(policy):
    gen = torch.Generator().manual_seed(2)
    obs = policy.random_observation(16, gen)
    chunks = torch.linspace(-0.8, 0.8, 12).view(1, 4, 3).expand(16, 4, 3).clone()  # one target: the loss can fall far
    data = TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: chunks}, batch_size=[16])

    def loss():
        torch.manual_seed(3)
        with torch.no_grad():
            return policy.demo_loss(data).item()

    policy.eval()
    before = loss()
    torch.manual_seed(0)
    losses = train_flow_matching(policy, data, steps=100, batch_size=16, lr=3e-3, seed=0, progress=False)
    assert len(losses) == 100 and loss() < 0.85 * before


def test_a_state_configs_digest_is_unchanged():
    # the digests PretrainConfig gave before the pixel fields existed: cached state bases keep their names
    assert PretrainConfig().digest() == "1794a05cc0"
    assert PretrainConfig(task="hammer-v3").digest() == "5cb6e8e19e"
    assert PretrainConfig(tasks="mt17").digest() == "9f2494e292"
    pixel = PretrainConfig(task="hammer-v3", cameras="corner", family="pixel_flow_matching")
    assert pixel.digest() != PretrainConfig(task="hammer-v3").digest()
    assert len({pixel.digest(), PretrainConfig(task="hammer-v3", cameras="corner", family="pixel_flow_matching", image_size=48).digest(),
                PretrainConfig(task="hammer-v3", cameras="corner", family="pixel_flow_matching", demo_stride=2).digest()}) == 3
    assert pixel.stride == 4
    assert PretrainConfig(task="hammer-v3", cameras="corner") == pixel  # cameras alone pick the pixel family
    with pytest.raises(ValueError, match="a pixel base needs both cameras and family 'pixel_flow_matching'"):
        PretrainConfig(cameras="corner", family="ddim")
    with pytest.raises(ValueError, match="a pixel base needs both"):
        PretrainConfig(family="pixel_flow_matching")


class Recorder(Operator):
    def __init__(self):
        self.seen = []

    def act(self, obs):
        self.seen.append(obs)
        return torch.zeros(obs.shape[0], 2)


def test_noisy_expert_reads_the_privileged_state_and_asks_to_render_at_chunk_starts():
    op = Recorder()
    policy = NoisyExpertPolicy(op, noise_std=0.0, render_every=4)
    td = TensorDict({
        keys.OBS: {keys.STATE: torch.zeros(5, 4), keys.IMAGES: {"corner": torch.zeros(5, 3, 8, 8, dtype=torch.uint8)}},
        keys.PRIVILEGED: torch.arange(5.0)[:, None].expand(5, 39), keys.STEP_COUNT: torch.tensor([[1], [2], [3], [7], [11]]),
    }, batch_size=[5])
    policy(td)
    assert torch.equal(op.seen[0], td.get(keys.PRIVILEGED))
    assert td.get(keys.RENDER).flatten().tolist() == [False, False, True, True, True]
    vector = TensorDict({keys.OBS: torch.ones(2, 39)}, batch_size=[2])
    NoisyExpertPolicy(op, noise_std=0.0)(vector)
    assert torch.equal(op.seen[1], vector.get(keys.OBS)) and keys.RENDER not in vector.keys()


def test_demo_chunks_of_a_camera_rollout_start_only_where_it_rendered():
    b, t = 2, 11
    step = torch.arange(t, dtype=torch.float32).expand(b, t)
    obs = TensorDict({keys.STATE: step[..., None].expand(b, t, 4).clone(),
                      keys.IMAGES: {"corner": torch.zeros(b, t, 3, 8, 8, dtype=torch.uint8)}}, batch_size=[b, t])
    success = torch.zeros(b, t, 1, dtype=torch.bool)
    success[0, -1] = True  # env 1 never succeeds: no chunks from it
    rollout = TensorDict({
        keys.OBS: obs, keys.ACTION: step[..., None].expand(b, t, 2).clone(),
        keys.NEXT: {keys.DONE: success.clone(), keys.SUCCESS: success, keys.OBS: obs.clone()},
    }, batch_size=[b, t])
    data = demo_chunks(rollout, 4, stride=4)
    assert data.get((keys.OBS, keys.STATE))[:, 0].tolist() == [0.0, 4.0]  # starts 0 and 4; 8 has no full chunk
    assert data.get(keys.EXPERT_CHUNK)[1, :, 0].tolist() == [4.0, 5.0, 6.0, 7.0]
    assert keys.FUTURE_OBS not in data.keys()


def test_a_tiny_pixel_base_pretrains_on_the_camera_env_and_is_cached(tmp_path, monkeypatch):
    pytest.importorskip("metaworld")
    from fdtorchrl.envs import cameras
    from fdtorchrl.pretrain import cache_path, load_or_pretrain

    renders = []
    close = cameras.RenderCameras.close
    monkeypatch.setattr(cameras.RenderCameras, "close", lambda self: renders.append(self.renders.copy()) or close(self))
    cfg = PretrainConfig(task="drawer-close-v3", num_demos=2, max_episode_steps=150, train_steps=3, batch_size=8, hidden=16, depth=1,
                         cameras="corner", image_size=16, family="pixel_flow_matching")
    base = load_or_pretrain(cfg, cache_dir=tmp_path, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == [cache_path(cfg, tmp_path).name] == [f"base-pixel_flow_matching-drawer-close-v3-{cfg.digest()}.pt"]
    assert isinstance(base, PixelFlowMatchingPolicy) and base.config.state_dim == 4 and base.cameras == ("corner",)
    assert (base.state_norm.std != 1).all()  # fit on the demos' proprioception
    # one render at the reset, then one per chunk of 4 steps: never every step
    steps = 150
    assert renders and (renders[0] <= 1 + steps // 4 + 1).all() and (renders[0] >= 2).all()
    again = load_or_pretrain(cfg, cache_dir=tmp_path, progress=False)
    assert again.fingerprint() == base.fingerprint()
