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
