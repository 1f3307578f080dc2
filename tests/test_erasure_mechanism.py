"""Why ungated noise steering erases a small base's other skills (``benchmarks/erasure.py``).

A flow-matching base pretrained on demos whose actions carry isotropic Gaussian noise of std
sigma (the library's bases: 0.2) learns ``a(s, w) ~ mu(s) + sigma * w``: its noise-to-action map
is nearly affine with gain sigma in every direction, out to atypical noise. Steering its noise
by ``w = pi(s)`` is then an action residual ``sigma * pi(s)``, and there is no narrower set of
actions for a wrong ``w`` to stay on; a correction ``delta`` away from ``mu`` inverts to a noise
of size ``|delta| / sigma``, so a base with less demo noise only needs a larger ``w`` for the
same residual. These tests check that premise on a tiny base trained here with the base's own loss;
``benchmarks/results/erasure.md`` measures it on the mt17 base (gain 0.11-0.19 per unit of noise at
N(0, I) draws, 0.18-0.25 at the noise policy's atypical output on the held-out tasks).
"""

import pytest
import torch

from fdtorchrl.inversion.solvers import fixed_point
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy


def _base(sigma: float, *, steps: int = 800, seed: int = 0) -> FlowMatchingPolicy:
    """A tiny base on ``a = mu(s) + sigma * eps`` (2-d state, H = 2, A = 2), trained with its flow-matching loss."""
    torch.manual_seed(seed)
    policy = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=2, action_dim=2, horizon=2, num_steps=10, cond_dim=16, hidden=64, depth=2))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(steps):
        s = torch.rand(256, 2) * 2 - 1
        mu = torch.stack([0.5 * s[:, 0], -0.3 * s[:, 1]], -1)[:, None, :].expand(-1, 2, -1)
        loss = policy.training_loss(s, mu + sigma * torch.randn(256, 2, 2))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy.eval()


def _typical(n: int, sq_norm_per_dim: float, seed: int) -> torch.Tensor:
    """``n`` noises ``[n, 2, 2]`` in random directions with ``||w||^2 / d`` exactly ``sq_norm_per_dim``."""
    g = torch.randn(n, 2, 2, generator=torch.Generator().manual_seed(seed))
    return g * (sq_norm_per_dim * 4) ** 0.5 / g.flatten(1).norm(dim=1).view(-1, 1, 1)


@pytest.mark.slow
def test_demo_noise_sets_the_gain_and_the_map_is_an_action_residual():
    s = torch.rand(64, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    gains, target_norms = {}, {}
    for sigma in (0.2, 0.05):
        base = _base(sigma)
        with torch.no_grad():
            a0 = base.sample(s, torch.zeros(64, 2, 2))
            for q in (1.0, 9.0):  # a typical noise, and an atypical one (||w||^2/d = 9) as the noise policy outputs off its corrections
                w = _typical(64, q, seed=2)
                shift = base.sample(s, w) - a0
                gain = (shift.flatten(1).norm(dim=1) / w.flatten(1).norm(dim=1)).median().item()
                assert 0.4 * sigma < gain < 1.6 * sigma, (sigma, q, gain)  # the chunk moves by about sigma per unit of noise
                # nearly affine: the shift is sigma * w up to a fraction, out to atypical noise
                assert (shift - gain * w).norm() / shift.norm() < 0.5, (sigma, q)
                gains[(sigma, q)] = gain
            assert gains[(sigma, 9.0)] > 0.7 * gains[(sigma, 1.0)], sigma  # nothing compresses atypical noise back towards the typical actions
        # one action correction (0.1 on every entry away from the w = 0 chunk) inverts to a noise of size ~ 0.1 / sigma
        target = fixed_point(base, base.encode(s), a0 + 0.1, num_iters=10).noise
        target_norms[sigma] = target.flatten(1).pow(2).mean(1).sqrt().median().item()
        assert 0.4 * 0.1 / sigma < target_norms[sigma] < 2.5 * 0.1 / sigma, (sigma, target_norms[sigma])
    assert gains[(0.2, 1.0)] > 2 * gains[(0.05, 1.0)]  # less demo noise, less leverage per unit of noise ...
    assert target_norms[0.05] > 2 * target_norms[0.2]  # ... and a correspondingly larger noise for the same correction
