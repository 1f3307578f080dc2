import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.inversion.solvers import euler_reverse, fixed_point, get_inverter
from fdtorchrl.inversion.transform import ActionInversion
from fdtorchrl.policies.base import NonInvertibleSamplerError

from conftest import LinearFieldPolicy, SineFieldPolicy


def _chunks(policy, n=16, dtype=torch.float64):
    obs = torch.randn(n, 3, dtype=dtype)
    noise = torch.randn(n, *policy.noise_shape, dtype=dtype)
    return obs, noise, policy.sample(obs, noise)


def test_fixed_point_matches_closed_form_inverse():
    policy = LinearFieldPolicy(rate=-1.5)
    obs, noise, actions = _chunks(policy)
    result = fixed_point(policy, policy.encode(obs), actions, num_iters=40)
    exact = policy.exact_inverse(obs, actions)
    torch.testing.assert_close(exact, noise, rtol=0, atol=1e-12)  # the closed form itself is right
    torch.testing.assert_close(result.noise, noise, rtol=0, atol=1e-12)
    assert (result.nfe == 10 * 40).all() and result.converged.all()


def test_fixed_point_error_shrinks_geometrically_with_iterations():
    policy = LinearFieldPolicy(rate=-3.0)  # dt * L = 0.3
    obs, noise, actions = _chunks(policy)
    errors = [(fixed_point(policy, policy.encode(obs), actions, num_iters=m).noise - noise).abs().max().item() for m in (2, 4, 8)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3


def test_fixed_point_beats_euler_reverse_on_nonlinear_field():
    policy = SineFieldPolicy(amp=2.0)
    obs, noise, actions = _chunks(policy, dtype=torch.float32)
    cond = policy.encode(obs)
    fp = policy.sample_from_cond(cond, fixed_point(policy, cond, actions, num_iters=5).noise)
    er = policy.sample_from_cond(cond, euler_reverse(policy, cond, actions).noise)
    mse_fp = (fp - actions).pow(2).mean()
    mse_er = (er - actions).pow(2).mean()
    assert mse_fp < mse_er / 100


def test_contraction_diagnostic_flags_large_lipschitz_step():
    good, bad = LinearFieldPolicy(rate=-2.0), LinearFieldPolicy(rate=-25.0)  # dt*L = 0.2 vs 2.5
    obs = torch.randn(4, 3)
    for policy, expect_flag in ((good, False), (bad, True)):
        actions = torch.randn(4, *policy.noise_shape)
        result = fixed_point(policy, policy.encode(obs), actions, num_iters=5)
        assert bool((result.contraction >= 1).any()) is expect_flag
        if not expect_flag:
            torch.testing.assert_close(result.contraction, torch.full_like(result.contraction, 0.2), rtol=1e-3, atol=1e-3)


def test_nondeterministic_sampler_refuses_inversion():
    policy = LinearFieldPolicy(rate=-1.0)
    policy.deterministic = False
    with pytest.raises(NonInvertibleSamplerError, match="fresh noise"):
        fixed_point(policy, torch.zeros(1, 2), torch.zeros(1, *policy.noise_shape))


def test_unknown_inverter_lists_known_ones():
    with pytest.raises(KeyError, match="euler_reverse.*fixed_point"):
        get_inverter("bisection")  # "newton" is registered


def test_transform_writes_targets_and_drops_bad_reconstructions():
    policy = LinearFieldPolicy(rate=-25.0)  # non-contracting: inversion cannot reconstruct
    obs, _, actions = _chunks(LinearFieldPolicy(rate=-1.0), n=6, dtype=torch.float32)
    t = ActionInversion(policy, max_recon_error=1e-4, num_iters=5)
    out = t(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: actions}, [6]))
    assert out.batch_size[0] == 0 and t.num_dropped == 6 and t.num_kept == 0

    good = LinearFieldPolicy(rate=-1.0)
    t = ActionInversion(good, max_recon_error=1e-4, num_iters=20)
    obs, noise, actions = _chunks(good, n=6, dtype=torch.float32)
    out = t(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: actions}, [6]))
    assert t.num_kept == 6 and t.num_dropped == 0
    torch.testing.assert_close(out[keys.NOISE_TARGET], noise, rtol=0, atol=1e-4)
    assert (out[keys.RECON_ERROR] < 1e-8).all()
    torch.testing.assert_close(out[keys.NOISE_SQ_NORM], noise.flatten(1).pow(2).mean(1))


def test_kept_targets_outside_the_typical_set_are_counted_and_the_summary_warns():
    from fdtorchrl.experiment import format_summary
    from fdtorchrl.inversion.common import TYPICAL_SQ_NORM

    policy = LinearFieldPolicy(rate=-1.0)
    t = ActionInversion(policy, max_recon_error=1e-4, num_iters=20)
    obs = torch.randn(8, 3)
    noise = torch.randn(8, *policy.noise_shape, generator=torch.Generator().manual_seed(0))
    noise[:3] *= 4.0  # ||w||^2 / d about 16: chunks the base makes only from atypical noise
    out = t(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: policy.sample(obs, noise)}, [8]))
    off = out[keys.NOISE_SQ_NORM] > TYPICAL_SQ_NORM
    assert t.num_kept == 8 and off[:3].all() and not off[3:].any() and t.num_off_support == 3
    metrics = {"base_sr": 0.2, "adapted_sr": 0.3, "gain": 0.1, "wall_time_s": 1.0, "run_dir": "runs/x", "reported": ["kept", "dropped", "off_support"]}
    quiet = format_summary(metrics | {"totals": {"kept": 8, "dropped": 0, "off_support": 3}})
    loud = format_summary(metrics | {"totals": {"kept": 8, "dropped": 0, "off_support": 5}})
    assert "typical set" in quiet and "note" not in quiet  # the row, and no warning while most targets are typical
    assert "5 of 8 corrections invert to noise outside" in loud and "--algo.project_noise_sq_norm 3" in loud
    projected = ActionInversion(policy, max_recon_error=None, num_iters=20, project_noise_sq_norm=TYPICAL_SQ_NORM)
    out = projected(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: policy.sample(obs, noise)}, [8]))
    assert torch.allclose(out[keys.NOISE_SQ_NORM][:3], torch.full((3,), TYPICAL_SQ_NORM)) and projected.num_off_support == 0  # on the bound is typical


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda a: a.index_fill(0, torch.tensor([2]), float("nan")), r"NaN or inf at rows \[2\]"),
        (lambda a: a[:, :3], r"shape \(4, 3, 2\), expected \[N, H, A\] = \[4, 4, 2\]"),
        (lambda a: a.to(torch.int64), "floating dtype"),
    ],
)
def test_transform_rejects_bad_expert_chunks(bad, match):
    policy = LinearFieldPolicy(rate=-1.0)
    obs, _, actions = _chunks(policy, n=4, dtype=torch.float32)
    with pytest.raises(ValueError, match=match):
        ActionInversion(policy)(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: bad(actions)}, [4]))
