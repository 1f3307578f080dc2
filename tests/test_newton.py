"""The per-step Newton inverter and the constrained typical target, on closed-form fields."""
import pytest
import torch

from fdtorchrl.inversion.newton import newton
from fdtorchrl.inversion.reconstruction import refine_reconstruction, sampler_jacobian, typical_target
from fdtorchrl.inversion.solvers import INVERTERS, anderson, fixed_point
from fdtorchrl.policies.base import GenerativePolicy

from conftest import LinearFieldPolicy

DT_L = (0.2, 0.5, 0.9, 1.5, 2.5, 3.0)


class MonotoneField(GenerativePolicy):
    """``v = 0.9 L x + 0.1 L sin(x + t) + s``: ``dv/dx`` in ``[0.8 L, L]``, Lipschitz constant ``L``.

    Each Euler step's derivative ``1 + dt dv/dx`` lies in ``[1 + 0.8 dt L, 1 + dt L]``: every step
    is a bijection that expands, so the noise is the unique, well-conditioned preimage of its
    chunk, while the per-step fixed point's factor ``dt dv/dx`` reaches ``dt L``.
    """

    def __init__(self, dt_l: float, *, horizon: int = 4, action_dim: int = 2, num_steps: int = 4):
        super().__init__()
        lip = dt_l * num_steps
        self.rate, self.amp = 0.9 * lip, 0.1 * lip
        self.noise_shape, self.num_steps = (horizon, action_dim), num_steps

    def encode(self, obs):
        return obs[..., : self.noise_shape[1]]

    def velocity(self, x, t, cond):
        return self.rate * x + self.amp * torch.sin(x + t) + cond[..., None, :]


class DiagonalLinearField(GenerativePolicy):
    """``v = r_j x + s`` with a rate per action dimension: the sampler is ``x_K = alpha_j w + beta(s)``."""

    def __init__(self, rates=(-1.0, -6.0), *, horizon: int = 4, num_steps: int = 10):
        super().__init__()
        self.rates = torch.tensor(rates, dtype=torch.float64)
        self.noise_shape, self.num_steps = (horizon, len(rates)), num_steps

    def encode(self, obs):
        return obs[..., : self.noise_shape[1]]

    def velocity(self, x, t, cond):
        return self.rates.to(x) * x + cond[..., None, :]


class NoRootField(GenerativePolicy):
    """``v = -x / dt + 2 sin(x) + s``: each step is ``x_{k+1} = 0.2 sin(x_k) + 0.1 s``, whose range is bounded."""

    def __init__(self, *, horizon: int = 4, action_dim: int = 2, num_steps: int = 10):
        super().__init__()
        self.noise_shape, self.num_steps = (horizon, action_dim), num_steps

    def encode(self, obs):
        return obs[..., : self.noise_shape[1]]

    def velocity(self, x, t, cond):
        return -self.num_steps * x + 2 * torch.sin(x) + cond[..., None, :]


def _chunks(policy, n=16, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g, dtype=torch.float64)
    noise = scale * torch.randn(n, *policy.noise_shape, generator=g, dtype=torch.float64)
    return obs, noise, policy.sample(obs, noise)


@pytest.mark.parametrize("dt_l", DT_L)
def test_newton_recovers_the_noise_at_every_dt_l_and_fixed_point_only_below_one(dt_l):
    policy = MonotoneField(dt_l)
    obs, noise, actions = _chunks(policy)
    cond = policy.encode(obs)
    nt = newton(policy, cond, actions, tol=1e-13, num_iters=30)
    torch.testing.assert_close(nt.noise, noise, rtol=0, atol=1e-10)
    assert nt.converged.all() and (nt.step_residual <= 1e-13).all()
    assert bool((nt.contraction >= 1).any()) is (dt_l > 1)  # ||dg/dx||_2 at the root, the local dt * L
    fp = fixed_point(policy, cond, actions, num_iters=400, tol=1e-13)
    if dt_l < 1:
        assert fp.converged.all()
        torch.testing.assert_close(fp.noise, noise, rtol=0, atol=1e-9)
    else:  # Picard iterates grow: nothing met the tolerance, and the noise is far off
        assert not fp.converged.any() and not ((fp.noise - noise).abs().amax((1, 2)) < 1e-3).any()
    # Anderson's secant-like mixing also solves these separable steps past dt * L = 1, in more evaluations
    aa = anderson(policy, cond, actions, num_iters=400, tol=1e-13)
    assert aa.converged.all()
    torch.testing.assert_close(aa.noise, noise, rtol=0, atol=1e-9)
    assert nt.mean_nfe < aa.mean_nfe  # each of Newton's evaluations also carries a [d, d] Jacobian
    assert (nt.jacobian_evals > 0).all() and (nt.nfe >= nt.jacobian_evals).all()


def test_newton_solves_an_affine_step_in_one_update_and_counts_what_it_spends():
    policy = LinearFieldPolicy(rate=-25.0)  # dt * L = 2.5
    obs, _, actions = _chunks(policy, n=6)
    result = newton(policy, policy.encode(obs), actions, tol=1e-12)
    torch.testing.assert_close(result.noise, policy.exact_inverse(obs, actions), rtol=0, atol=1e-10)
    # per step: the Jacobian at the start, one update, the Jacobian at the root (which confirms it)
    assert (result.jacobian_evals == 2 * policy.num_steps).all() and (result.nfe == 2 * policy.num_steps).all()
    torch.testing.assert_close(result.contraction, torch.full_like(result.contraction, 2.5))
    assert not result.atypical.any()


def test_a_step_without_a_root_is_flagged_and_refinement_only_lowers_the_error():
    policy = NoRootField()
    obs, _, _ = _chunks(policy, n=8)
    actions = torch.randn(8, *policy.noise_shape, dtype=torch.float64)  # outside the last step's range |x| <= 0.2 + 0.1 |s|
    cond = policy.encode(obs)
    plain = newton(policy, cond, actions, tol=1e-10)
    assert not plain.converged.any()
    assert torch.isfinite(plain.noise).all() and (plain.step_residual[:, -1] > 1e-10).all()
    refined = newton(policy, cond, actions, tol=1e-10, refine_iters=10)
    err = lambda r: (policy.sample(obs, r.noise) - actions).flatten(1).norm(dim=1)  # noqa: E731
    assert (err(refined) <= err(plain)).all() and (err(refined) < err(plain)).any()
    assert not refined.converged.any()  # refinement does not hide the failed per-step solve
    assert (refined.nfe > plain.nfe).all() and (refined.jacobian_evals > plain.jacobian_evals).all()


def test_refinement_reaches_the_exact_noise_of_an_invertible_sampler():
    policy = MonotoneField(0.5)
    obs, noise, actions = _chunks(policy, n=6)
    cond = policy.encode(obs)
    start = noise + 0.05 * torch.randn_like(noise)
    result = refine_reconstruction(policy, cond, actions, start, num_iters=30)
    torch.testing.assert_close(result.noise, noise, rtol=0, atol=1e-8)
    assert result.converged.all()


def test_sampler_jacobian_matches_the_closed_form_of_a_linear_sampler():
    policy = DiagonalLinearField()
    obs, noise, actions = _chunks(policy, n=3)
    x_k, jac = sampler_jacobian(policy, policy.encode(obs), noise)
    torch.testing.assert_close(x_k, actions)
    alpha = (1 + 0.1 * policy.rates) ** policy.num_steps  # per action dimension
    torch.testing.assert_close(jac, torch.diag_embed(alpha.repeat(policy.noise_shape[0])).expand(3, -1, -1))


def test_typical_target_keeps_the_bound_exactly_flags_atypical_chunks_and_leaves_typical_ones():
    policy = MonotoneField(0.5)
    c = 2.0
    obs, noise, actions = _chunks(policy, n=32, scale=1.6)  # ||w||^2/d ~ 2.6: about half the chunks are atypical
    cond = policy.encode(obs)
    plain = newton(policy, cond, actions, tol=1e-12)
    typ = newton(policy, cond, actions, tol=1e-12, max_noise_sq_norm=c)
    exact_sq = noise.flatten(1).pow(2).mean(1)
    assert torch.equal(typ.atypical, exact_sq > c) and 0 < int(typ.atypical.sum()) < 32
    assert (typ.converged & typ.atypical).any()  # "converged but atypical": the fact is recorded
    assert (typ.noise.flatten(1).pow(2).mean(1) <= c).all()  # exactly, in float64
    torch.testing.assert_close(typ.noise[~typ.atypical], plain.noise[~typ.atypical], rtol=0, atol=0)
    assert (typ.nfe[typ.atypical] > plain.nfe[typ.atypical]).all()
    radial = noise * (c / exact_sq).clamp(max=1).sqrt()[:, None, None]
    err = lambda w: (policy.sample(obs, w) - actions).flatten(1).norm(dim=1)  # noqa: E731
    assert (err(typ.noise) <= err(radial) + 1e-9).all()  # the typical rows: both exact, up to rounding
    assert (err(typ.noise) < err(radial))[typ.atypical].all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_typical_target_bound_holds_exactly_in_the_result_dtype(dtype):
    policy = MonotoneField(0.3)
    c = 1.0
    obs, noise, actions = _chunks(policy, n=64, scale=3.0)
    result = typical_target(policy, policy.encode(obs).to(dtype), actions.to(dtype), noise.to(dtype), max_noise_sq_norm=c)
    assert result.noise.dtype == dtype
    assert (result.noise.flatten(1).pow(2).mean(1) <= c).all()


def test_typical_target_is_the_constrained_optimum_of_an_anisotropic_linear_sampler():
    policy = DiagonalLinearField(rates=(-1.0, -6.0))  # the sampler shrinks the second dimension 14x more
    c = 1.0
    obs, noise, actions = _chunks(policy, n=8, scale=3.0)
    cond = policy.encode(obs)
    result = typical_target(policy, cond, actions, noise, max_noise_sq_norm=c, num_iters=5)
    w = result.noise.flatten(1)
    torch.testing.assert_close(w.pow(2).mean(1), torch.full((8,), c, dtype=torch.float64), rtol=1e-9, atol=0)  # the bound is active
    _, jac = sampler_jacobian(policy, cond, result.noise)
    r = (policy.sample(obs, result.noise) - actions).flatten(1)
    grad = (jac.transpose(1, 2) @ r[..., None])[..., 0]
    lam = -(grad * w).sum(1) / w.pow(2).sum(1)  # KKT: grad + lam w = 0 with lam >= 0
    assert (lam > 0).all()
    assert ((grad + lam[:, None] * w).norm(dim=1) <= 1e-8 * grad.norm(dim=1)).all()
    radial = noise * (c / noise.flatten(1).pow(2).mean(1)).sqrt()[:, None, None]
    assert ((policy.sample(obs, result.noise) - actions).flatten(1).norm(dim=1) < 0.99 * (policy.sample(obs, radial) - actions).flatten(1).norm(dim=1)).all()


def test_newton_is_registered_with_its_typical_variant():
    assert INVERTERS["newton"] is newton
    assert INVERTERS["newton_typical"].keywords == {"max_noise_sq_norm": 3.0}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_iters": 0}, "num_iters must be >= 1, got 0"),
        ({"tol": 0.0}, "tol must be > 0, got 0.0"),
        ({"warm_start": 4}, "warm_start is an extrapolation order in 0..3, got 4"),
        ({"max_backtracks": -1}, "max_backtracks must be >= 0, got -1"),
        ({"refine_iters": -2}, "refine_iters must be >= 0, got -2"),
        ({"max_noise_sq_norm": 0.0}, "max_noise_sq_norm must be > 0 or None, got 0.0"),
    ],
)
def test_newton_refuses_bad_settings(kwargs, message):
    policy = LinearFieldPolicy(rate=-1.0)
    obs, _, actions = _chunks(policy, n=2)
    with pytest.raises(ValueError, match=message):
        newton(policy, policy.encode(obs), actions, **kwargs)


def test_the_transform_keeps_typical_targets_whatever_their_reconstruction_error_and_drops_failed_solves():
    from tensordict import TensorDict

    from fdtorchrl import keys
    from fdtorchrl.inversion.transform import ActionInversion

    policy = MonotoneField(0.5)
    obs, noise, actions = _chunks(policy, n=32, scale=2.0)  # ||w||^2/d ~ 4: most chunks need atypical noise
    atypical = noise.flatten(1).pow(2).mean(1) > 3.0
    assert 0 < int(atypical.sum()) < 32
    td = lambda: TensorDict({keys.OBS: obs.float(), keys.EXPERT_CHUNK: actions.float()}, [32])  # noqa: E731
    typical = ActionInversion(policy.float(), inverter="newton_typical", max_recon_error=1e-6, max_noise_sq_norm=3.0)
    kept = typical(td())
    assert kept.batch_size[0] == 32 and typical.num_dropped == 0  # every chunk gets a target
    assert torch.equal(kept.get(keys.INV_ATYPICAL), atypical)
    assert (kept.get(keys.NOISE_SQ_NORM) <= 3.0).all()
    assert (kept.get(keys.RECON_ERROR)[atypical] > 1e-6).all()  # kept by the flag, not by the error filter
    plain = ActionInversion(policy, inverter="newton", max_recon_error=1e-6, max_noise_sq_norm=3.0)
    assert plain(td()).batch_size[0] == 32 - int(atypical.sum()) and not plain(td()).get(keys.INV_ATYPICAL).any()


def test_flowdagger_inverts_with_the_base_family_inverter_unless_told_otherwise():
    from fdtorchrl.algorithms import build, make_config
    from fdtorchrl.policies.diffusion import DDIMPolicy
    from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy

    cfg = FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, hidden=16, cond_dim=8, depth=1)
    for family, expected in ((FlowMatchingPolicy, "fixed_point"), (DDIMPolicy, "newton_typical")):
        assert build("flowdagger", family(cfg).freeze(), obs_dim=3).inversion.inverter_name == expected
    told = build("flowdagger", DDIMPolicy(cfg).freeze(), obs_dim=3, config=make_config("flowdagger", inverter="anderson"))
    assert told.inversion.inverter_name == "anderson"
