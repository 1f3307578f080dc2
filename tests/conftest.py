"""Shared fixtures: analytic base policies whose Euler maps invert in closed form."""
from __future__ import annotations

import pytest
import torch

from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy

pytest_plugins = ["fast_tier"]  # `-m "not slow"` fails when a module's unmarked tests take over 20 s CPU (tests/fast_tier.py)

# One intra-op thread, as a session runs by default (ExperimentConfig.torch_threads): the tests' models are tiny, so a
# second thread only spins, and since a session gives the caller's count back on close, every module starts alike.
torch.set_num_threads(1)


class LinearFieldPolicy(GenerativePolicy):
    """``v(x, t, s) = rate * x + s`` broadcast over the chunk: each Euler step is affine.

    ``x_{k+1} = (1 + dt rate) x_k + dt s``, so ``x_k = (x_{k+1} - dt s) / (1 + dt rate)``
    exactly, and ``dt * |rate|`` is the Lipschitz factor of the per-step fixed point.
    """

    def __init__(self, rate: float, *, horizon: int = 4, action_dim: int = 2, num_steps: int = 10):
        super().__init__()
        self.rate = rate
        self.noise_shape = (horizon, action_dim)
        self.num_steps = num_steps
        self.dummy = torch.nn.Parameter(torch.zeros(()))  # so .parameters() is not empty

    def encode(self, obs):
        return obs[..., : self.noise_shape[1]]

    def velocity(self, x, t, cond):
        return self.rate * x + cond[..., None, :]

    def exact_inverse(self, obs, actions):
        cond = self.encode(obs)[..., None, :]
        grid = self.time_grid().to(actions)
        x = actions
        for k in reversed(range(self.num_steps)):
            dt = grid[k + 1] - grid[k]
            x = (x - dt * cond) / (1 + dt * self.rate)
        return x


class SineFieldPolicy(GenerativePolicy):
    """A nonlinear field ``v = amp * sin(x + t) + s`` (Lipschitz constant ``amp``)."""

    def __init__(self, amp: float = 2.0, *, horizon: int = 4, action_dim: int = 2, num_steps: int = 10):
        super().__init__()
        self.amp = amp
        self.noise_shape = (horizon, action_dim)
        self.num_steps = num_steps

    def encode(self, obs):
        return obs[..., : self.noise_shape[1]]

    def velocity(self, x, t, cond):
        return self.amp * torch.sin(x + t) + cond[..., None, :]


@pytest.fixture
def linear_policy():
    return LinearFieldPolicy(rate=-1.5)


@pytest.fixture
def sine_policy():
    return SineFieldPolicy()


@pytest.fixture
def metaworld_base():
    """A tiny frozen flow-matching base of MetaWorld's shapes (39-d observation, 4-d action, horizon 4), seeded by ``_seed``."""
    return FlowMatchingPolicy(FlowMatchingConfig(obs_dim=39, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
