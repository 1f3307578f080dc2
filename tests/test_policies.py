import pytest
import torch

from fdtorchrl.io import safe_torch_load
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy


def _tiny():
    return FlowMatchingPolicy(FlowMatchingConfig(obs_dim=5, action_dim=2, horizon=3, num_steps=4, cond_dim=16, hidden=32, depth=2))


def test_contract_shapes_and_determinism():
    policy = _tiny().freeze()
    obs, noise = torch.randn(6, 5), torch.randn(6, 3, 2)
    a, b = policy.sample(obs, noise), policy.sample(obs, noise)
    assert a.shape == (6, 3, 2) and torch.equal(a, b)
    assert policy.noise_shape == (3, 2) and policy.num_steps == 4
    assert not any(p.requires_grad for p in policy.parameters())
    with pytest.raises(ValueError, match=r"noise has shape \(6, 2, 2\), expected \(6, 3, 2\)"):
        policy.sample(obs, torch.randn(6, 2, 2))


@pytest.mark.slow
def test_flow_matching_learns_a_conditional_target():
    torch.manual_seed(0)
    policy = _tiny()
    obs = torch.randn(256, 5)
    target = obs[:, :2, None].expand(-1, -1, 3).transpose(1, 2).contiguous()  # the chunk repeats obs[:2]
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(400):
        loss = policy.flow_matching_loss(obs, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        sample = policy.sample(obs[:32], torch.zeros(32, 3, 2))
    assert (sample - target[:32]).pow(2).mean() < 0.05 < target.pow(2).mean()


def test_checkpoint_round_trip_is_exact_and_safe(tmp_path):
    policy = _tiny()
    policy.obs_norm.fit(torch.randn(100, 5) * 3 + 1)
    policy.save(tmp_path / "p.pt")
    loaded = FlowMatchingPolicy.load(tmp_path / "p.pt")
    obs, noise = torch.randn(4, 5), torch.randn(4, 3, 2)
    assert torch.equal(policy.sample(obs, noise), loaded.sample(obs, noise))  # normalisation travels with it
    (tmp_path / "bad.pt").write_bytes((tmp_path / "p.pt").read_bytes()[:100])
    with pytest.raises(ValueError, match="could not be loaded"):
        FlowMatchingPolicy.load(tmp_path / "bad.pt")
    ckpt = safe_torch_load(tmp_path / "p.pt")
    ckpt["family"] = "ddim"
    with pytest.raises(ValueError, match="holds a 'ddim' policy"):
        FlowMatchingPolicy.from_checkpoint(ckpt)


def test_demonstrations_come_through_the_collector_and_equal_a_plain_rollout():
    """Pretraining's demos run through fdtorchrl.collection's TorchRL collector, step for step what ``env.rollout`` gives."""
    from fdtorchrl.bounds import ActionBounds
    from fdtorchrl.envs import make_env
    from fdtorchrl.operators.scripted import scripted_expert
    from fdtorchrl.pretrain import NoisyExpertPolicy, collect_demos

    got = collect_demos(scripted_expert("reach-v3"), make_env("reach-v3", num_envs=2, max_episode_steps=20), max_steps=20, noise_std=0.3, seed=5)
    env = make_env("reach-v3", num_envs=2, max_episode_steps=20)
    env.set_seed(5)
    policy = NoisyExpertPolicy(scripted_expert("reach-v3"), noise_std=0.3, generator=torch.Generator().manual_seed(5), bounds=ActionBounds.of_env(env))  # the env's, as collect_demos reads them
    want = env.rollout(20, policy, break_when_any_done=False)
    assert got.batch_size == want.batch_size == torch.Size([2, 20])
    assert set(got.keys(True, True)) == set(want.keys(True, True))
    for key in want.keys(True, True):
        assert torch.equal(got[key], want[key]), key


def test_flow_matching_velocity_gives_the_same_numbers_for_one_time_and_for_a_time_per_row():
    # the sampler asks for the same few times at every step: their features are kept per value, and must be exactly
    # what a time per row gives (the training loss's path), for any dtype
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=5, action_dim=3, horizon=4))
    for dtype in (torch.float32, torch.float64, torch.float32):  # back to float32: the cache keeps each dtype apart
        policy = policy.to(dtype)
        x, cond = torch.randn(6, 4, 3, dtype=dtype), policy.encode(torch.randn(6, 5, dtype=dtype))
        for t in (0.0, 0.3, torch.tensor(0.7, dtype=torch.float64), torch.tensor(0.7, dtype=dtype)):
            per_row = policy.velocity(x, torch.full((6,), float(t), dtype=dtype), cond)
            once = policy.velocity(x, t, cond)
            assert once.dtype == dtype and torch.equal(once, per_row)


def test_flow_matching_velocity_runs_under_vmap_over_a_scalar_time_and_differentiates_through_it():
    torch.manual_seed(0)
    p = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, hidden=16, cond_dim=8, depth=1)).eval()
    x, cond = torch.randn(5, 4, 2), p.encode(torch.randn(5, 3)).detach()
    v = torch.func.vmap(lambda t: p.velocity(x, t, cond))(torch.tensor([0.1, 0.2]))
    assert torch.allclose(v[1], p.velocity(x, 0.2, cond))
    t = torch.tensor(0.3, requires_grad=True)
    p.velocity(x, t, cond).sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad) and float(t.grad) != 0.0
