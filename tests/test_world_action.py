"""The world-action model: EDM steps against a closed form, joint inversion, the PCA head, a FlowDAgger run."""
import json

import pytest
import torch

from fdtorchrl import keys
from fdtorchrl.session import run
from fdtorchrl.inversion.joint import action_slice_optimize, joint_inversion
from fdtorchrl.inversion.per_step import fixed_point
from fdtorchrl.io import safe_torch_load
from fdtorchrl.modules.noise_policy import PCANoisePolicyNet
from fdtorchrl.policies.world_action import WorldActionConfig, WorldActionModel
from fdtorchrl.pretrain import PretrainConfig
from tiny import tiny_config

# sigma_data = 0.5 (EDM's default) with data of std 1.5: the terminal denoise at sigma_min = 4 is strong
CFG = WorldActionConfig(obs_dim=6, action_dim=3, horizon=4, num_steps=8, channels=8, sigma_data=0.5, cond_dim=8, hidden=32, depth=2)


class GaussianWAM(WorldActionModel):
    """The exact denoiser of latents ``N(mu(cond), s^2 I)``: every step is affine and inverts in closed form."""

    s = 1.5

    def encode(self, obs):
        return obs[..., :1, None].expand(*obs.shape[:-1], *self.noise_shape)  # mu: the first obs entry, everywhere

    def _affine(self, t):
        sigma = self.sigma(torch.as_tensor(t, dtype=torch.float64))
        c_skip, c_out, c_in = self.preconditioning(sigma)
        rho = self.s**2 / (self.s**2 + sigma**2)
        return (rho - c_skip) / (c_in * c_out), (1 - rho) / c_out  # F(y) = a y + b mu

    def velocity(self, x, t, cond):
        a, b = self._affine(t)
        return a * x + b * cond

    def exact_inverse(self, cond, target):
        grid, (scale, gain) = self.time_grid(), self.step_coefficients()
        y = target
        for k in reversed(range(self.num_steps)):
            a, b = self._affine(grid[k])
            y = (y - gain[k] * b * cond) / (scale[k] + gain[k] * a)
        return y


def test_edm_steps_match_the_closed_form_and_joint_inversion_undoes_the_terminal_denoise():
    policy = GaussianWAM(CFG).double()
    obs = torch.randn(6, CFG.obs_dim, dtype=torch.float64)
    cond = policy.encode(obs)
    target = torch.randn(6, *policy.noise_shape, dtype=torch.float64)  # any latent: every step is onto
    exact = policy.exact_inverse(cond, target)
    torch.testing.assert_close(policy.sample_from_cond(cond, exact), target, rtol=0, atol=1e-10)
    # the terminal denoise's inverse map does not contract: per-step FP alone cannot undo it ...
    plain = fixed_point(policy, cond, target, num_iters=30)
    assert (plain.contraction[:, -1] >= 1).all()
    assert (plain.noise - exact).abs().max() > 1e-2
    # ... the joint inversion (Adam at sigma_min, FP before it) recovers the exact noise
    joint = joint_inversion(policy, cond, target, terminal_iters=3000, terminal_lr=0.05, terminal_tol=1e-9, num_iters=60)
    assert joint.converged.all()
    assert (joint.contraction[:, :-1].nan_to_num(0) < 1).all()
    torch.testing.assert_close(joint.noise, exact, rtol=0, atol=1e-6)


def test_joint_target_moves_only_the_action_slice_and_keeps_the_base_world_prediction():
    torch.manual_seed(0)
    policy = WorldActionModel(CFG).double().freeze()
    obs = torch.randn(5, CFG.obs_dim, dtype=torch.float64)
    cond = policy.encode(obs)
    chunks = torch.rand(5, *policy.action_shape, dtype=torch.float64) * 2 - 1
    y_base = policy.sample_from_cond(cond, policy.reference_noise(cond))
    target = policy.inversion_target(cond, chunks)
    torch.testing.assert_close(policy.decode(target, cond), chunks, rtol=0, atol=1e-12)
    mask = policy.action_mask()
    assert torch.equal(target[:, ~mask], y_base[:, ~mask])  # future state and value frames untouched
    base_world, target_world = policy.unpack(policy.clean_latent(y_base)), policy.unpack(policy.clean_latent(target))
    torch.testing.assert_close(target_world[keys.FUTURE_OBS], base_world[keys.FUTURE_OBS])
    torch.testing.assert_close(target_world[keys.VALUE], base_world[keys.VALUE])


def test_pack_and_unpack_round_trip_and_shapes():
    policy = WorldActionModel(CFG)
    policy.obs_norm.fit(torch.randn(50, CFG.obs_dim) * 3 + 1)
    chunks, future, value = torch.rand(7, 4, 3) * 2 - 1, torch.randn(7, 6) * 3 + 1, torch.rand(7)
    x0 = policy.pack(chunks, future, value)
    assert x0.shape == (7, *policy.noise_shape) and policy.noise_shape == (2 + 1 + 1, 8)
    out = policy.unpack(x0)
    torch.testing.assert_close(out[keys.ACTION_CHUNK], chunks)
    torch.testing.assert_close(out[keys.FUTURE_OBS], future, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out[keys.VALUE], value)


def test_action_only_variant_runs_through_the_chained_sampler_and_keeps_other_frames():
    torch.manual_seed(0)
    policy = WorldActionModel(CFG).double().freeze()
    obs = torch.randn(4, CFG.obs_dim, dtype=torch.float64)
    cond = policy.encode(obs)
    chunks = policy.sample(obs, torch.randn(4, *policy.noise_shape, dtype=torch.float64))
    start = (policy.sample(obs, policy.reference_noise(cond)) - chunks).pow(2).flatten(1).mean(1)
    w, err = action_slice_optimize(policy, cond, chunks, num_iters=30, lr=0.05)
    assert (err < start).all()
    assert torch.equal(w[:, ~policy.action_mask()], torch.zeros_like(w[:, ~policy.action_mask()]))
    torch.testing.assert_close((policy.sample(obs, w) - chunks).pow(2).flatten(1).mean(1), err)


def test_pca_head_round_trips_its_basis_and_its_state():
    gen = torch.Generator().manual_seed(0)
    shape, k = (4, 8), 5
    span = torch.linalg.qr(torch.randn(32, k, generator=gen)).Q.T  # an orthonormal k-dim subspace of R^32
    targets = (torch.randn(200, k, generator=gen) @ span + 0.3).view(200, *shape)
    net = PCANoisePolicyNet(6, shape, k=k, hidden=16, depth=1)
    ratio = net.fit_basis(targets)
    assert bool(net.fitted) and ratio.sum() == pytest.approx(1.0, abs=1e-5)
    torch.testing.assert_close(net.reconstruct(net.coefficients(targets)), targets, rtol=0, atol=1e-4)
    torch.testing.assert_close(net.basis @ net.basis.T, torch.eye(k), rtol=0, atol=1e-5)
    again = PCANoisePolicyNet(6, shape, k=k, hidden=16, depth=1)
    again.load_state_dict(net.state_dict())
    obs = torch.randn(3, 6)
    torch.testing.assert_close(again(obs), net(obs))
    with pytest.raises(ValueError, match="k must be in 1..32"):
        PCANoisePolicyNet(6, shape, k=33)


@pytest.mark.slow
def test_flowdagger_adapts_a_world_action_model_with_the_pca_head(tmp_path):
    base = PretrainConfig(family="wam", num_demos=2, train_steps=30, hidden=32, depth=1, batch_size=32)
    algo = {"inverter": "joint", "head": "pca", "pca_k": 16, "pca_warmup": 8, "updates_per_episode": 4, "batch_size": 16,
            "successful_only": False, "hidden": 32, "max_recon_error": 1.0, "max_noise_sq_norm": None}
    metrics = run(tiny_config(tmp_path, base=base, algo=algo))
    totals = metrics["totals"]
    assert totals["kept"] >= 8 and totals["updates"] > 0  # the basis was fit and learning steps ran
    ckpt = safe_torch_load(tmp_path / "run" / "noise_policy.pt")
    assert ckpt["head"] == "pca" and ckpt["k"] == 16 and bool(ckpt["state_dict"]["fitted"])
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["algo_config"]["head"] == "pca"

    from tensordict import TensorDict

    from fdtorchrl.runs import load_run

    wam, noise_policy, steered = load_run(tmp_path / "run")
    assert isinstance(wam, WorldActionModel)
    td = steered(TensorDict({keys.OBS: torch.randn(3, 39)}, batch_size=[3]))
    assert td[keys.ACTION_CHUNK].shape == (3, 4, 4) and td[keys.NOISE].shape == (3, *wam.noise_shape)
    net = noise_policy.module  # the deployed noise lies on mean + span(basis)
    w = td[keys.NOISE]
    torch.testing.assert_close(net.reconstruct(net.coefficients(w)), w, rtol=0, atol=1e-4)
