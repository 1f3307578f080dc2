"""Every inverter against closed-form flows whose exact noise is known."""
import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.inversion.solvers import INVERTERS, anderson, euler_reverse, fixed_point, newton, optimize, trajectory_fixed_point
from fdtorchrl.inversion.transform import ActionInversion
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy

from conftest import LinearFieldPolicy, SineFieldPolicy


def _chunks(policy, n=16, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g, dtype=dtype)
    noise = torch.randn(n, *policy.noise_shape, generator=g, dtype=dtype)
    return obs, noise, policy.sample(obs, noise)


def _recon_mse(policy, obs, noise, actions):
    return (policy.sample(obs, noise) - actions).pow(2).mean().item()


@pytest.mark.parametrize("solver", [fixed_point, anderson, newton])
@pytest.mark.parametrize("policy", [LinearFieldPolicy(rate=-4.0), SineFieldPolicy(amp=4.0)], ids=["linear", "sine"])
def test_per_step_solvers_recover_exact_noise_when_contracting(solver, policy):  # dt * L = 0.4
    obs, noise, actions = _chunks(policy)
    result = solver(policy, policy.encode(obs), actions, num_iters=200, tol=1e-14)
    # float64; the backward recursion amplifies each step's 1e-14 by up to 1 / (1 - dt L) per step
    torch.testing.assert_close(result.noise, noise, rtol=0, atol=1e-10)
    assert result.converged.all() and (result.step_residual <= 1e-14).all()
    assert (result.contraction.nan_to_num(0) < 1).all()


def test_anderson_needs_fewer_evaluations_than_fixed_point_at_the_same_tolerance():
    policy = SineFieldPolicy(amp=5.0)  # dt * L = 0.5: plain fixed point converges slowly
    obs, noise, actions = _chunks(policy)
    cond = policy.encode(obs)
    fp = fixed_point(policy, cond, actions, num_iters=200, tol=1e-12)
    aa = anderson(policy, cond, actions, num_iters=200, tol=1e-12)
    assert fp.converged.all() and aa.converged.all()
    assert aa.mean_nfe < 0.6 * fp.mean_nfe
    assert (aa.noise - noise).abs().max() < 1e-9


@pytest.mark.parametrize("solver", [fixed_point, anderson, newton])
def test_contraction_diagnostic_flags_non_contracting_step(solver):
    good, bad = LinearFieldPolicy(rate=-2.0), LinearFieldPolicy(rate=-25.0)  # dt * L = 0.2 vs 2.5
    for policy, flagged in ((good, False), (bad, True)):
        obs, _, actions = _chunks(policy, n=4)
        result = solver(policy, policy.encode(obs), actions, num_iters=8)
        assert bool((result.contraction >= 1).any(1).all()) is flagged
        assert bool((result.contraction >= 1).any()) is flagged
        if not flagged:
            torch.testing.assert_close(result.contraction, torch.full_like(result.contraction, 0.2), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("solver", [fixed_point, anderson, newton])
def test_tolerance_stops_early_on_an_easy_field(solver):
    policy = LinearFieldPolicy(rate=-0.1)  # dt * L = 0.01
    obs, noise, actions = _chunks(policy)
    result = solver(policy, policy.encode(obs), actions, num_iters=50, tol=1e-10)
    assert result.converged.all()
    assert (result.nfe <= 6 * policy.num_steps).all()  # 50 were allowed per step
    assert (result.step_residual <= 1e-10).all()
    assert (result.noise - noise).abs().max() < 1e-10


@pytest.mark.parametrize("solver, num_iters", [(fixed_point, 4), (anderson, 4), (newton, 1)])
def test_a_missed_tolerance_is_always_flagged(solver, num_iters):
    policy = SineFieldPolicy(amp=9.0)  # dt * L = 0.9: too slow for 4 iterations per step (1 Newton update)
    obs, _, actions = _chunks(policy, n=32)
    tol = 1e-8
    result = solver(policy, policy.encode(obs), actions, num_iters=num_iters, tol=tol)
    met = (result.step_residual <= tol).all(1)
    assert torch.equal(result.converged, met)
    assert not result.converged.all()


@pytest.mark.parametrize("solver", [fixed_point, anderson, newton])
def test_tolerance_stopping_gives_each_chunk_the_result_it_gets_alone(solver):
    policy = SineFieldPolicy(amp=5.0)
    obs, _, actions = _chunks(policy, n=8)
    batched = solver(policy, policy.encode(obs), actions, num_iters=30, tol=1e-9)
    for i in (0, 5):
        alone = solver(policy, policy.encode(obs[i : i + 1]), actions[i : i + 1], num_iters=30, tol=1e-9)
        torch.testing.assert_close(alone.noise[0], batched.noise[i], rtol=0, atol=1e-12)
        assert alone.nfe[0] == batched.nfe[i]


def test_newton_inverts_exactly_where_fixed_point_diverges():
    policy = LinearFieldPolicy(rate=-25.0)  # dt * L = 2.5, the field flagged above
    obs, _, actions = _chunks(policy)
    cond = policy.encode(obs)
    exact = policy.exact_inverse(obs, actions)
    fp = fixed_point(policy, cond, actions, num_iters=10)
    nt = newton(policy, cond, actions, tol=1e-12)
    assert (fp.contraction >= 1).all() and (fp.noise - exact).abs().max() > 1.0
    torch.testing.assert_close(nt.noise, exact, rtol=0, atol=1e-10)
    assert nt.converged.all() and (nt.contraction >= 1).all()  # converged, and still flagged non-contracting


def test_trajectory_fixed_point_corrects_the_euler_reverse_pass():
    policy = SineFieldPolicy(amp=2.0)
    obs, noise, actions = _chunks(policy)
    cond = policy.encode(obs)
    er = euler_reverse(policy, cond, actions)
    traj = trajectory_fixed_point(policy, cond, actions, num_iters=5)
    assert (traj.nfe == policy.num_steps * 11).all()
    assert _recon_mse(policy, obs, traj.noise, actions) < _recon_mse(policy, obs, er.noise, actions) / 10


def test_optimize_improves_its_start_and_leaves_the_base_untouched():
    torch.manual_seed(0)
    policy = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, hidden=32, cond_dim=16, depth=2))
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    obs, _, actions = _chunks(policy, dtype=torch.float32)
    cond = policy.encode(obs).detach()
    er = euler_reverse(policy, cond, actions)
    opt = optimize(policy, cond, actions, num_iters=100, lr=1e-2)
    assert _recon_mse(policy, obs, opt.noise, actions) < _recon_mse(policy, obs, er.noise, actions)
    assert all(p.grad is None for p in policy.parameters())
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


def test_prior_weight_pulls_targets_toward_typical_noise():
    policy = SineFieldPolicy(amp=2.0)
    obs, noise, _ = _chunks(policy, dtype=torch.float32)
    actions = policy.sample(obs, 3.0 * noise)  # reachable only from atypical noise (||w||^2/d ~ 9)
    cond = policy.encode(obs)
    plain = optimize(policy, cond, actions, init="fixed_point", num_iters=50, lr=2e-2)
    prior = optimize(policy, cond, actions, init="fixed_point", num_iters=50, lr=2e-2, prior_weight=1e-1)
    sq = lambda r: r.noise.pow(2).mean().item()  # noqa: E731
    assert sq(prior) < 0.9 * sq(plain)
    assert _recon_mse(policy, obs, plain.noise, actions) < _recon_mse(policy, obs, prior.noise, actions)


class _CountingEncode(SineFieldPolicy):
    def __init__(self):
        super().__init__(amp=0.5)
        self.encoded_rows = 0

    def encode(self, obs):
        self.encoded_rows += obs.shape[0]
        return super().encode(obs)


@pytest.mark.parametrize("name", sorted(INVERTERS))
def test_every_registered_inverter_runs_in_the_transform_and_encodes_once(name):
    policy = _CountingEncode()
    obs, noise, actions = _chunks(policy, n=6, dtype=torch.float32)
    policy.encoded_rows = 0
    t = ActionInversion(policy, inverter=name, max_recon_error=None)
    out = t(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: actions}, [6]))
    assert policy.encoded_rows == 6  # once per chunk, reused by the reconstruction check
    for key in (keys.NOISE_TARGET, keys.RECON_ERROR, keys.INV_RESIDUAL, keys.INV_CONTRACTION, keys.INV_CONVERGED, keys.INV_NFE, keys.NOISE_SQ_NORM):
        assert out.get(key).shape[0] == 6, key
    assert (out.get(keys.INV_NFE) > 0).all()
    assert out.get(keys.RECON_ERROR).max() < 1e-2  # every inverter gets reasonably close on this easy field


def test_transform_rejects_arguments_the_inverter_does_not_take():
    with pytest.raises(TypeError, match="'euler_reverse' does not take \\['num_iters'\\]"):
        ActionInversion(SineFieldPolicy(), inverter="euler_reverse", num_iters=5)


def test_warm_start_saves_evaluations_and_bad_orders_are_refused():
    policy = SineFieldPolicy(amp=3.0)
    obs, noise, actions = _chunks(policy)
    cond = policy.encode(obs)
    cold = fixed_point(policy, cond, actions, num_iters=100, tol=1e-10)
    warm = fixed_point(policy, cond, actions, num_iters=100, tol=1e-10, warm_start=1)
    assert warm.mean_nfe < cold.mean_nfe
    torch.testing.assert_close(warm.noise, cold.noise, rtol=0, atol=1e-8)
    with pytest.raises(ValueError, match="warm_start is an extrapolation order in 0..3, got 5"):
        anderson(policy, cond, actions, warm_start=5)


def test_projection_scales_atypical_targets_onto_the_sphere_and_keeps_typical_ones():
    policy = LinearFieldPolicy(rate=-1.0)
    obs, noise, _ = _chunks(policy, n=6, dtype=torch.float32)
    noise[:3] *= 4.0  # ||w||^2 / d ~ 16
    actions = policy.sample(obs, noise)
    t = ActionInversion(policy, max_recon_error=None, project_noise_sq_norm=3.0, num_iters=30)
    out = t(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: actions}, [6]))
    sq = out.get(keys.NOISE_SQ_NORM)
    original = noise.flatten(1).pow(2).mean(1)
    torch.testing.assert_close(sq, original.clamp(max=3.0), rtol=1e-4, atol=1e-5)
    projected = original > 3.0
    assert projected[:3].all()
    w = out.get(keys.NOISE_TARGET)
    cos = torch.nn.functional.cosine_similarity(w.flatten(1), noise.flatten(1))
    torch.testing.assert_close(cos, torch.ones(6), rtol=0, atol=1e-4)  # the direction is kept
    assert (out.get(keys.RECON_ERROR)[projected] > 1e-3).all()  # and the error is the projected target's
    with pytest.raises(ValueError, match="project_noise_sq_norm must be > 0"):
        ActionInversion(policy, project_noise_sq_norm=0.0)


def test_safeguarded_fixed_point_keeps_the_lowest_residual_update_where_a_step_diverges():
    from conftest import LinearFieldPolicy

    from fdtorchrl.inversion.per_step import fixed_point as fp

    diverging = LinearFieldPolicy(rate=-15.0)  # dt * |rate| = 1.5: every step's map expands
    obs = torch.randn(8, 4)
    actions = torch.randn(8, *diverging.noise_shape)
    cond = diverging.encode(obs)
    plain = fp(diverging, cond, actions, num_iters=10)
    guarded = fp(diverging, cond, actions, num_iters=10, safeguard=True)
    exact = diverging.exact_inverse(obs, actions)
    assert (plain.contraction >= 1).all() and (guarded.contraction >= 1).all()  # still flagged
    assert (guarded.noise - exact).abs().max() < 1e-2 * (plain.noise - exact).abs().max()
    assert (guarded.step_residual <= plain.step_residual).all()
    contracting = LinearFieldPolicy(rate=-1.5)  # where the map contracts, the result is the unguarded one
    torch.testing.assert_close(fp(contracting, cond, actions, safeguard=True).noise, fp(contracting, cond, actions).noise, rtol=0, atol=0)
