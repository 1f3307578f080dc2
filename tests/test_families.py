"""The base-policy contract, once, for every generative family; DDIM inversion against closed forms."""
import pytest
import torch

from fdtorchrl.inversion.newton import newton
from fdtorchrl.inversion.per_step import anderson, euler_reverse, fixed_point
from fdtorchrl.policies.base import NonInvertibleSamplerError
from fdtorchrl.policies.diffusion import DDIMPolicy, cosine_alpha_bar
from fdtorchrl.inversion.solvers import get_inverter
from fdtorchrl.policies import get_family, load_policy
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.policies.world_action import WorldActionModel

FAMILIES = {"flow_matching": FlowMatchingPolicy, "ddim": DDIMPolicy, "wam": WorldActionModel}
CFG = FlowMatchingConfig(obs_dim=6, action_dim=3, horizon=4, num_steps=10, cond_dim=8, hidden=32, depth=2)
SIZES = dict(obs_dim=6, action_dim=3, horizon=4, num_steps=10, hidden=32, depth=2)


@pytest.fixture(params=list(FAMILIES))
def policy(request):
    torch.manual_seed(0)
    return FAMILIES[request.param].build(**SIZES).double().freeze()


def _own_chunks(policy, n=16):
    obs = torch.randn(n, CFG.obs_dim, dtype=torch.float64)
    noise = torch.randn(n, *policy.noise_shape, dtype=torch.float64)
    return obs, noise, policy.sample(obs, noise)


def test_every_family_is_registered_and_loads_by_name(policy, tmp_path):
    assert get_family(policy.family) is type(policy)
    policy.float().save(tmp_path / "p.pt")
    assert type(load_policy(tmp_path / "p.pt")) is type(policy)


def test_contract_shapes_determinism_and_checkpoint(policy, tmp_path):
    obs, noise, chunks = _own_chunks(policy)
    assert chunks.shape == (16, *policy.action_shape) and torch.isfinite(chunks).all()
    assert torch.equal(chunks, policy.sample(obs, noise))
    policy.check_deterministic(CFG.obs_dim)
    scale, gain = policy.step_coefficients()
    assert scale.shape == gain.shape == (policy.num_steps,) and (scale > 0).all()
    policy.float().save(tmp_path / "p.pt")
    again = type(policy).load(tmp_path / "p.pt").double()
    policy.double()
    assert again.family == policy.family and again.fingerprint() == policy.fingerprint()
    assert torch.equal(again.sample(obs, noise), chunks)


# each family's own inverter, run to a tight tolerance, and the error it reaches in float64
OWN_INVERTER = {
    "fixed_point": (dict(num_iters=30), 1e-16),
    "newton_typical": (dict(tol=1e-13, num_iters=30), 1e-16),  # DDIM's: typical noise, so no typical-target replacement
    "joint": (dict(terminal_iters=3000, terminal_lr=0.02, terminal_tol=1e-10, num_iters=30), 1e-12),  # Adam's terminal solve is not exact
}


def test_the_family_inverter_recovers_the_noise_of_its_own_samples(policy):
    obs, noise, _ = _own_chunks(policy)
    cond = policy.encode(obs)
    final = policy.sample_from_cond(cond, noise)  # the sampler's final state (the chunk, for an action head)
    kwargs, tol = OWN_INVERTER[policy.default_inverter]
    inverted = get_inverter(policy.default_inverter)(policy, cond, final, **kwargs)
    lag = euler_reverse(policy, cond, final)
    err, err_lag = (inverted.noise - noise).pow(2).mean(), (lag.noise - noise).pow(2).mean()
    assert err < tol
    assert err_lag > 5 * err  # the one-step-lag inverse is far less exact
    assert (inverted.contraction.nan_to_num(0) < 1).all()


class GaussianDDIM(DDIMPolicy):
    """The exact epsilon of data ``N(mu(cond), s^2 I)``: each DDIM step is affine and inverts in closed form."""

    s = 0.3

    def encode(self, obs):
        return obs[..., :3]

    def velocity(self, x, t, cond):
        ab = cosine_alpha_bar(torch.as_tensor(t, dtype=x.dtype), alpha_min=self.alpha_min)
        m = (1 - ab).sqrt() / (ab * self.s**2 + 1 - ab)
        return m * (x - ab.sqrt() * cond[..., None, :])

    def exact_inverse(self, cond, chunks):
        grid, (scale, gain) = self.time_grid(), self.step_coefficients()
        x = chunks
        for k in reversed(range(self.num_steps)):
            ab = cosine_alpha_bar(grid[k], alpha_min=self.alpha_min)
            m = (1 - ab).sqrt() / (ab * self.s**2 + 1 - ab)
            x = (x + gain[k] * m * ab.sqrt() * cond[..., None, :]) / (scale[k] + gain[k] * m)
        return x


@pytest.mark.parametrize("solver", [fixed_point, anderson, newton])
def test_ddim_inversion_matches_the_closed_form_inverse(solver):
    policy = GaussianDDIM(CFG).double()
    obs = torch.randn(8, CFG.obs_dim, dtype=torch.float64)
    chunks = torch.randn(8, *policy.noise_shape, dtype=torch.float64)  # any chunk: the affine map is onto
    cond = policy.encode(obs)
    exact = policy.exact_inverse(cond, chunks)
    torch.testing.assert_close(policy.sample(obs, exact), chunks, rtol=0, atol=1e-10)
    # the first step contracts slowly (alpha_bar 5e-3 -> 0.024: ~0.6 per Picard iteration)
    kwargs = {"num_iters": 500} if solver is fixed_point else {"tol": 1e-13, "num_iters": 60}
    result = solver(policy, cond, chunks, **kwargs)
    torch.testing.assert_close(result.noise, exact, rtol=0, atol=1e-9)
    assert (result.contraction.nan_to_num(0) < 1).all()
    if solver is newton:  # each step is affine: one update, and a Jacobian to confirm it
        assert (result.jacobian_evals == 2 * policy.num_steps).all()


def test_ddim_with_fresh_noise_per_step_refuses_inversion():
    policy = DDIMPolicy(CFG, eta=1.0).double()
    obs = torch.randn(2, CFG.obs_dim, dtype=torch.float64)
    noise = torch.randn(2, *policy.noise_shape, dtype=torch.float64)
    assert not torch.equal(policy.sample(obs, noise), policy.sample(obs, noise))
    with pytest.raises(NonInvertibleSamplerError, match="fresh noise"):
        fixed_point(policy, policy.encode(obs), policy.sample(obs, noise))
    with pytest.raises(NonInvertibleSamplerError, match="not deterministic given its noise"):
        policy.check_deterministic(CFG.obs_dim)


# --- LeRobot bases (the [lerobot] extra, Python >= 3.12): the same contract on tiny random instances ---------
LEROBOT = ["pi0", "pi05", "smolvla", "diffusion"]
_LEROBOT_CACHE: dict = {}


def _require_lerobot() -> None:
    """Skip without the [lerobot] extra, except where CI's LeRobot environment asks for them (FDTORCHRL_REQUIRE_LEROBOT=1)."""
    import os

    if os.environ.get("FDTORCHRL_REQUIRE_LEROBOT") == "1":
        import lerobot  # noqa: F401  (an ImportError fails the test)
    else:
        pytest.importorskip("lerobot", reason="LeRobot adapters need the [lerobot] extra (Python >= 3.12)")


def _lerobot_base(name: str, *, stats: bool = False):
    """The adapter of a tiny random LeRobot policy (built once per session); ``stats``: with LeRobot's processors."""
    _require_lerobot()
    from fdtorchrl.policies import lerobot_tiny as tiny
    from fdtorchrl.policies.lerobot import LeRobotDiffusionPolicy, LeRobotFlowPolicy

    if name not in _LEROBOT_CACHE:
        _LEROBOT_CACHE[name] = getattr(tiny, f"tiny_{name}")()
    policy = _LEROBOT_CACHE[name]
    kwargs = {}
    if stats:
        kwargs["preprocessor"], kwargs["postprocessor"] = tiny.tiny_processors(policy)
    if name == "diffusion":
        return LeRobotDiffusionPolicy(policy, **kwargs).freeze()
    return LeRobotFlowPolicy(policy, language_tokens=torch.arange(3, 9), **kwargs).freeze()


@pytest.fixture(params=LEROBOT)
def lerobot_base(request):
    return _lerobot_base(request.param)


def _lerobot_chunks(base, n=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, base.obs_dim, generator=gen)
    return obs, torch.randn(n, *base.noise_shape, generator=gen)


def test_lerobot_contract_shapes_and_determinism(lerobot_base):
    base = lerobot_base
    obs, noise = _lerobot_chunks(base)
    chunks = base.sample(obs, noise)
    assert chunks.shape == (4, *base.action_shape) and torch.isfinite(chunks).all()
    assert torch.equal(chunks, base.sample(obs, noise))
    base.check_deterministic(base.obs_dim)
    scale, gain = base.step_coefficients()
    assert scale.shape == gain.shape == (base.num_steps,) and (scale > 0).all()
    assert base.family.startswith("lerobot_") and base.fingerprint() == base.fingerprint()
    with pytest.raises(ValueError, match=r"noise has shape \(4, 3\)"):
        base.sample(obs, torch.zeros(4, 3))
    with pytest.raises(ValueError, match=f"expected \\[B, {base.obs_dim}\\]"):
        base.sample(obs[:, :-1], noise)


@pytest.mark.parametrize("name", LEROBOT)
def test_lerobot_sample_equals_lerobots_own_sampling_with_the_same_noise(name):
    base = _lerobot_base(name, stats=True)  # normalisation inside the adapter: raw in, raw out
    obs, noise = _lerobot_chunks(base, seed=1)
    obs = obs * 3 - 1.5
    ours, theirs = base.sample(obs, noise), base.reference_sample(obs, noise)
    assert ours.abs().max() > 1.0  # unnormalised (the stats' ranges exceed [-1, 1])
    # float32 rounding grows with the actions' scale: 1e-5 of the largest action (the diffusion policy's max diff
    # is 1.1e-5 on one torch thread and under 1e-5 on two: the summation order moves it)
    assert (ours - theirs).abs().max() <= 1e-5 * max(1.0, float(theirs.abs().max()))


def test_lerobot_fixed_point_recovers_the_noise_of_its_own_chunks(lerobot_base):
    base = lerobot_base
    obs, noise = _lerobot_chunks(base, seed=2)
    cond = base.encode(obs)
    final = base.sample_from_cond(cond, noise)
    inverted = fixed_point(base, cond, final, num_iters=5)
    lag = euler_reverse(base, cond, final)
    err, err_lag = (inverted.noise - noise).pow(2).mean(), (lag.noise - noise).pow(2).mean()
    assert err < 1e-8 and err_lag > 100 * err
    assert torch.allclose(base.decode(base.sample_from_cond(cond, inverted.noise), cond), base.decode(final, cond), atol=1e-5)


def test_lerobot_prefix_runs_once_per_encode_and_every_velocity_call_reuses_it(lerobot_base):
    from unittest import mock

    base = lerobot_base
    model = base.policy.diffusion if base.family == "lerobot_diffusion" else base.policy.model
    prefix = "_prepare_global_conditioning" if base.family == "lerobot_diffusion" else "embed_prefix"
    obs, noise = _lerobot_chunks(base, seed=3)
    with mock.patch.object(model, prefix, wraps=getattr(model, prefix)) as prefix_calls, mock.patch.object(base, "velocity", wraps=base.velocity) as vel:
        before = base.prefix_passes
        cond = base.encode(obs)
        final = base.sample_from_cond(cond, noise)
        fixed_point(base, cond, final, num_iters=5)
        assert prefix_calls.call_count == 1 and base.prefix_passes == before + 1  # LeRobot's own prefix, once
        assert vel.call_count == base.num_steps * (1 + 5)  # sampling and 5 Picard iterations per step


def test_lerobot_padded_action_dims_and_executed_window_are_sliced(lerobot_base):
    base = lerobot_base
    obs, noise = _lerobot_chunks(base, seed=4)
    cond = base.encode(obs)
    final = base.sample_from_cond(cond, noise)
    chunk = base.decode(final, cond)
    live = torch.zeros(base.noise_shape, dtype=torch.bool)
    if base.family == "lerobot_diffusion":
        lo, hi = base.window
        assert base.action_shape == (hi - lo, base.noise_shape[1]) and hi - lo < base.noise_shape[0]
        live[lo:hi] = True
    else:
        assert base.noise_shape[1] == base.policy.config.max_action_dim > base.action_shape[1]
        live = base.noise_mask()
        assert live.sum() == base.action_shape[0] * base.action_shape[1]
    moved = torch.where(live, final, final + 5.0)  # everything that never reaches the env
    assert torch.equal(base.decode(moved, cond), chunk)
    target = base.inversion_target(cond, chunk + 0.1)
    assert torch.allclose(base.decode(target, cond), chunk + 0.1, atol=1e-6)
    # the dims that never reach the env are steered at the base's own values: the reference sample's
    own = base.sample_from_cond(cond, base.reference_noise(cond))
    assert torch.equal(target[:, ~live], own[:, ~live])


@pytest.mark.parametrize("name", ["smolvla", "diffusion"])
def test_lerobot_inversion_target_round_trips_through_the_normalisation(name):
    base = _lerobot_base(name, stats=True)
    obs, _ = _lerobot_chunks(base, seed=5)
    cond = base.encode(obs)
    expert = torch.rand(4, *base.action_shape) * 2 - 1
    target = base.inversion_target(cond, expert)
    assert torch.allclose(base.decode(target, cond), expert, atol=1e-5)
    w = fixed_point(base, cond, target, num_iters=5).noise
    assert torch.isfinite(w).all() and w.shape == (4, *base.noise_shape)


def test_lerobot_diffusion_refuses_ddpm_and_clipping_and_turns_clipping_off_when_asked():
    _require_lerobot()
    from fdtorchrl.policies.lerobot import LeRobotDiffusionPolicy
    from fdtorchrl.policies.lerobot_tiny import tiny_diffusion

    with pytest.raises(ValueError, match="noise_scheduler_type='DDPM' draws fresh noise at every step"):
        LeRobotDiffusionPolicy(tiny_diffusion(noise_scheduler_type="DDPM"))
    clipping = tiny_diffusion(clip_sample=True, clip_sample_range=0.5)
    with pytest.raises(ValueError, match="clip_sample=True clamps the predicted clean chunk"):
        LeRobotDiffusionPolicy(clipping)
    with pytest.raises(ValueError, match="clip_sample must be 'refuse' or 'off', got 'maybe'"):
        LeRobotDiffusionPolicy(clipping, clip_sample="maybe")
    base = LeRobotDiffusionPolicy(clipping, clip_sample="off").freeze()
    assert base.clipping_removed
    obs, noise = _lerobot_chunks(base, seed=6)
    gap = (base.sample(obs, noise) - base.reference_sample(obs, noise)).abs().max()
    assert gap > 1e-3  # LeRobot's own sampler clips, the adapter's does not: they differ
    cond = base.encode(obs)
    final = base.sample_from_cond(cond, noise)
    assert (fixed_point(base, cond, final, num_iters=5).noise - noise).pow(2).mean() < 1e-8  # and the adapter's inverts


def test_lerobot_from_pretrained_loads_a_saved_checkpoint_directory(tmp_path):
    # the diffusion policy: the VLAs' checkpoints rebuild their backbones from hub configs (the tiny ones are patched)
    from fdtorchrl.policies.lerobot import from_pretrained

    base = _lerobot_base("diffusion", stats=True)
    base.policy.save_pretrained(tmp_path)
    base.preprocessor.save_pretrained(tmp_path)
    base.postprocessor.save_pretrained(tmp_path)
    again = from_pretrained(tmp_path).freeze()
    assert type(again) is type(base) and again.fingerprint() == base.fingerprint()
    obs, noise = _lerobot_chunks(base, seed=7)
    assert torch.allclose(again.sample(obs, noise), base.sample(obs, noise), atol=1e-6)
    with pytest.raises(FileNotFoundError, match="not a LeRobot checkpoint directory"):
        from_pretrained(tmp_path / "missing")


def test_a_saved_tiny_smolvla_on_a_48px_camera_reloads_offline_through_from_pretrained(tmp_path):
    # a SmolVLA checkpoint rebuilds its VLM from the hub's config: offline_smolvla gives it the tiny one it was built on
    _require_lerobot()
    from fdtorchrl.policies import lerobot_tiny as tiny
    from fdtorchrl.policies.lerobot import LeRobotFlowPolicy, from_pretrained

    with pytest.raises(ValueError, match="resolution 48 is not a multiple of patch 14"):
        tiny.tiny_vlm_config(resolution=48, patch=14)
    policy = tiny.tiny_smolvla(cameras=("corner",), image=(3, 48, 48), state=4, action=4, resolution=48, patch=8)
    pre, post = tiny.tiny_processors(policy)
    tokens = torch.arange(3, 9)
    base = LeRobotFlowPolicy(policy, preprocessor=pre, postprocessor=post, language_tokens=tokens).freeze()
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path)
    with tiny.offline_smolvla(tiny.tiny_vlm_config(resolution=48, patch=8)):
        again = from_pretrained(tmp_path, language_tokens=tokens).freeze()
    assert again.fingerprint() == base.fingerprint()
    obs = tiny.tiny_observation(base, 3, seed=1).exclude("task")  # the instruction is the fixed tokens
    assert obs["state"].shape == (3, 4) and obs["images", "corner"].shape == (3, 3, 48, 48)
    noise = torch.randn(3, *base.noise_shape, generator=torch.Generator().manual_seed(1))
    chunks = again.sample(obs, noise)
    assert torch.allclose(chunks, base.sample(obs, noise), atol=1e-6) and torch.allclose(chunks, again.reference_sample(obs, noise), atol=1e-5)
    # the camera at its full 48x48 in 8x8 patches: 36 image tokens, then the 6 instruction tokens and the state token
    assert again.encode(obs)["prefix_pad_masks"].shape == (3, 36 + 6 + 1)


def test_a_session_adapts_a_tiny_lerobot_diffusion_base_and_its_optimiser_steps_ran(tmp_path):
    _require_lerobot()
    from fdtorchrl.policies.lerobot import LeRobotDiffusionPolicy
    from fdtorchrl.policies.lerobot_tiny import tiny_diffusion
    from fdtorchrl.session import Session
    from tiny import tiny_config

    base = LeRobotDiffusionPolicy(tiny_diffusion(n_obs_steps=1))  # MetaWorld's 39-d observation: 4 state + 35 env-state
    cfg = tiny_config(tmp_path, task="reach-v3")
    m = Session.create(cfg, base=base).run()
    assert m["totals"]["updates"] == 12  # 3 episodes x 4 optimiser steps
    assert m["totals"]["kept"] > 0 and m["totals"]["intervened_steps"] > 0


# --- LeRobot bases on the observation dict: two cameras, one instruction per sample ----------------
_LEROBOT_IMAGES: dict = {}


def _lerobot_image_base(name: str):
    """The adapter of a tiny ``name`` with two 32 x 32 cameras and LeRobot's own processors (built once per session)."""
    _require_lerobot()
    from fdtorchrl.policies.lerobot_tiny import tiny_image_base

    if name not in _LEROBOT_IMAGES:
        _LEROBOT_IMAGES[name] = tiny_image_base(name)
    return _LEROBOT_IMAGES[name]


@pytest.mark.parametrize("name", LEROBOT)
def test_lerobot_images_and_per_sample_tasks_sample_as_lerobot_does_and_invert(name):
    from torchrl.data import Bounded

    from fdtorchrl.policies.lerobot_tiny import CAMERAS, tiny_observation

    base = _lerobot_image_base(name)
    spec = base.observation_spec
    for cam in CAMERAS:
        assert isinstance(spec["images", cam], Bounded) and spec["images", cam].dtype == torch.uint8
    assert ("task" in spec.keys()) is (name != "diffusion")
    obs = tiny_observation(base, 3, seed=1)
    noise = torch.randn(3, *base.noise_shape, generator=torch.Generator().manual_seed(1))
    ours = base.sample(obs, noise)
    assert (ours - base.reference_sample(obs, noise)).abs().max() <= 1e-5  # LeRobot's own predict_action_chunk, same noise
    cond = base.encode(obs)
    final = base.sample_from_cond(cond, noise)
    fp, lag = fixed_point(base, cond, final), euler_reverse(base, cond, final)
    assert 100 * (fp.noise - noise).pow(2).mean() < (lag.noise - noise).pow(2).mean() and fp.converged.all()
    assert base.features(cond).shape == (3, base.feature_dim)


@pytest.mark.parametrize("name", ["pi0", "smolvla"])
def test_lerobot_each_samples_task_conditions_its_own_row(name):
    from tensordict import NonTensorStack

    from fdtorchrl.policies.lerobot_tiny import tiny_observation

    base = _lerobot_image_base(name)
    obs = tiny_observation(base, 3, seed=2)
    noise = torch.randn(3, *base.noise_shape, generator=torch.Generator().manual_seed(2))
    before = base.sample(obs, noise)
    tasks = obs["task"].tolist()
    obs["task"] = NonTensorStack(tasks[0], "wipe the table clean now", tasks[2])
    after = base.sample(obs, noise)
    moved = (after - before).abs().amax((1, 2))
    assert moved[1] > 1e-3 and moved[[0, 2]].max() <= 1e-5


def test_lerobot_pi05_reads_the_state_through_its_prompt_and_warns_when_fixed_tokens_leave_it_out():
    from fdtorchrl.policies.lerobot import LeRobotFlowPolicy
    from fdtorchrl.policies.lerobot_tiny import tiny_observation

    base = _lerobot_image_base("pi05")
    obs = tiny_observation(base, 3, seed=3)
    noise = torch.randn(3, *base.noise_shape, generator=torch.Generator().manual_seed(3))
    moved = obs.clone()
    moved["state"] = -moved["state"]
    assert (base.sample(moved, noise) - base.sample(obs, noise)).abs().max() > 1e-3  # the prompt carries the state
    with pytest.warns(UserWarning, match="pi05 reads the state only from its prompt"):
        LeRobotFlowPolicy(base.policy, language_tokens=torch.arange(3, 9))


def test_lerobot_default_fixed_point_converges_on_coarse_grids():
    # the check: 5 iterations stop at a noise MSE of 1e-9 for pi05 with 4 steps; the default tolerance goes on
    _require_lerobot()
    from fdtorchrl.policies.lerobot import LeRobotFlowPolicy
    from fdtorchrl.policies.lerobot_tiny import tiny_pi05

    policy = tiny_pi05()
    policy.config.num_inference_steps = 4
    base = LeRobotFlowPolicy(policy, language_tokens=torch.arange(3, 9)).freeze()
    obs, noise = _lerobot_chunks(base, seed=8)
    cond = base.encode(obs)
    final = base.sample_from_cond(cond, noise)
    five, default = fixed_point(base, cond, final, num_iters=5), fixed_point(base, cond, final)
    assert (five.nfe == 5 * 4).all()  # num_iters alone: a fixed M
    assert (default.noise - noise).pow(2).mean() < 1e-12 < (five.noise - noise).pow(2).mean()
    assert default.converged.all() and (default.nfe > five.nfe).any() and (default.nfe <= 50 * 4).all()


# bad input: each refused with one line naming the key and what was expected
def _bad_obs(base, change):
    from fdtorchrl.policies.lerobot_tiny import tiny_observation

    obs = tiny_observation(base, 3, seed=4)
    change(obs)
    return obs


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda o: o.del_(("images", "wrist")), r"observation\[\('images', 'wrist'\)\] is missing"),
        (lambda o: o.set(("images", "top"), o["images", "top"].permute(0, 2, 3, 1).contiguous(), inplace=False), r"\[32, 32, 3\] \(HWC\), expected CHW \[3, 32, 32\]"),
        (lambda o: o.set(("images", "top"), o["images", "top"].float(), inplace=False), r"'top'\)\] has dtype torch.float32, expected uint8"),
        (lambda o: o.set(("images", "top"), o["images", "top"][..., :16, :16].contiguous(), inplace=False), r"has shape \[3, 16, 16\] per sample, expected \[3, 32, 32\]"),
        (lambda o: o["state"].__setitem__((1, 2), float("nan")), r"observation\['state'\] holds a NaN or inf"),
        (lambda o: o.del_("task"), r"observation\['task'\] is missing, expected one instruction \(str\) per sample"),
    ],
)
def test_lerobot_bad_observation_dict_is_refused_naming_the_key(change, message):
    base = _lerobot_image_base("pi0")
    with pytest.raises(ValueError, match=message):
        base.encode(_bad_obs(base, change))


def test_lerobot_flat_observation_with_inf_is_refused():
    base = _lerobot_base("diffusion")
    obs, noise = _lerobot_chunks(base)
    obs[0, 3] = float("inf")
    with pytest.raises(ValueError, match="observation holds a NaN or inf"):
        base.sample(obs, noise)


def test_lerobot_numpy_observation_is_refused():
    base = _lerobot_base("diffusion")
    obs, noise = _lerobot_chunks(base)
    with pytest.raises(ValueError, match=r"observation is a numpy.ndarray, expected a torch TensorDict .* or a tensor \[B, "):
        base.sample(obs.numpy(), noise)


def test_lerobot_batched_language_tokens_are_refused():
    base = _lerobot_base("pi0")
    with pytest.raises(ValueError, match=r"language_tokens has shape \[3, 10\] .* expected integer token ids \[L\] of one instruction"):
        type(base)(base.policy, language_tokens=torch.arange(30).reshape(3, 10))


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda n: n.long(), r"noise has dtype torch.int64, expected torch.float32"),
        (lambda n: n.half(), r"noise has dtype torch.float16, expected torch.float32"),
        (lambda n: n.index_put((torch.tensor([0]),), torch.tensor(float("nan"))), r"noise holds a NaN or inf"),
    ],
)
def test_lerobot_noise_of_the_wrong_dtype_or_not_finite_is_refused(make, message):
    base = _lerobot_base("smolvla")
    obs, noise = _lerobot_chunks(base)
    with pytest.raises(ValueError, match=message):
        base.sample(obs, make(noise))


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda c: c[..., :1], r"chunks have shape \(4, \d+, 1\), expected \(4, \d+, 4\) .*nothing is broadcast"),  # last dim 1
        (lambda c: torch.cat([c, c[..., :1]], -1), r"chunks have shape \(4, \d+, 5\), expected \(4, \d+, 4\)"),  # one action dim too many
        (lambda c: c[:3], r"chunks have shape \(3, \d+, 4\), expected \(4, \d+, 4\) \(the conditioning's batch"),  # batch mismatch
        (lambda c: c.index_put((torch.tensor([1]),), torch.tensor(float("inf"))), r"chunks holds a NaN or inf"),
    ],
)
@pytest.mark.parametrize("name", ["pi0", "diffusion"])
def test_lerobot_chunks_to_invert_must_match_the_conditioning_exactly(name, make, message):
    base = _lerobot_base(name)
    obs, noise = _lerobot_chunks(base)
    cond = base.encode(obs)
    chunks = base.sample(obs, noise)
    with pytest.raises(ValueError, match=message):
        base.inversion_target(cond, make(chunks))


def test_lerobot_diffusion_adapter_refuses_an_act_policy():
    _require_lerobot()
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    from fdtorchrl.policies.lerobot import LeRobotDiffusionPolicy
    from fdtorchrl.policies.lerobot_tiny import _features

    inputs, outputs = _features(state=4, action=4, image=None, env_state=6)
    act = ACTPolicy(ACTConfig(input_features=inputs, output_features=outputs, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
                              n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, chunk_size=4, n_action_steps=4, device="cpu"))
    with pytest.raises(ValueError, match="LeRobotDiffusionPolicy adapts LeRobot's 'diffusion' policy, got a 'act' policy"):
        LeRobotDiffusionPolicy(act)


def test_lerobot_from_pretrained_follows_the_device_and_keeps_the_preprocessors_device_step(tmp_path):
    base = _lerobot_base("diffusion", stats=True)
    from lerobot.processor import DeviceProcessorStep

    from fdtorchrl.policies.lerobot import from_pretrained

    base.policy.save_pretrained(tmp_path)
    base.preprocessor.save_pretrained(tmp_path)
    base.postprocessor.save_pretrained(tmp_path)
    again = from_pretrained(tmp_path, device="cpu")
    steps = [s for s in again.preprocessor.steps if isinstance(s, DeviceProcessorStep)]
    assert len(steps) == 1 and steps[0].device == "cpu" and again.device == torch.device("cpu")
    with pytest.raises(Exception, match="meta|device"):
        from_pretrained(tmp_path, device="not-a-device")
