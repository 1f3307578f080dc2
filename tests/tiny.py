"""Toy-scale settings and stand-ins shared by the tests."""
import runpy
import sys
from pathlib import Path

import torch

from fdtorchrl import keys
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.pretrain import PretrainConfig


def render_every(env, n: int):
    """A random policy of ``env`` that asks for the next observation on every ``n``-th call (``"render"`` True)."""
    calls = [0]

    def policy(td):
        calls[0] += 1
        td.set(keys.ACTION, env.action_spec.rand())
        td.set(keys.RENDER, torch.full((*td.batch_size, 1), calls[0] % n == 0))
        return td

    return policy


class ZeroExecutor(torch.nn.Module):
    """A stand-in deployed policy for operator tests: always proposes zeros (A = ``action_dim``, 4 by default; H = 4)."""

    in_keys, out_keys = [keys.OBS], [keys.ACTION, keys.NOISE, keys.CHUNK_START]

    def __init__(self, action_dim: int = 4):
        super().__init__()
        self.action_dim = action_dim

    def replan(self, td, mask):
        pass

    def forward(self, td):
        n = td.batch_size[0]
        td.set(keys.ACTION, torch.zeros(n, self.action_dim))
        td.set(keys.NOISE, torch.zeros(n, 4, self.action_dim))
        td.set(keys.CHUNK_START, torch.ones(n, 1, dtype=torch.bool))
        return td


def tiny_config(tmp_path, **overrides) -> ExperimentConfig:
    """A real MetaWorld run at toy scale: 2-demo base, 40-step episodes, random-step takeovers."""
    settings = dict(
        task="assembly-v3",
        episodes=3,
        eval_every=3,
        eval_episodes=2,
        max_episode_steps=40,
        gate="random",
        random_takeover=(2, 10),
        takeover_steps=12,
        base=PretrainConfig(num_demos=2, train_steps=30, hidden=32, depth=1, batch_size=32),
        algo={"updates_per_episode": 4, "batch_size": 16, "successful_only": False, "hidden": 32, "max_recon_error": 1.0, "max_noise_sq_norm": None},
        run_dir=str(tmp_path / "run"),
        cache_dir=str(tmp_path / "cache"),
        progress=False,
    )
    return ExperimentConfig(**{**settings, **overrides})


def crash_on_update(session, n: int) -> None:
    """Make ``session``'s ``n``-th update raise ``KeyboardInterrupt`` (after that episode's data is written, before its checkpoint)."""
    update, calls = session.adapter.update, {"n": 0}

    def crashing():
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt("simulated crash")
        return update()

    session.adapter.update = crashing


RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def run_recipe(name, argv, monkeypatch):
    """Run ``recipes/<name>`` as ``__main__`` with ``argv``; returns its exit code (0 if it returned)."""
    monkeypatch.setattr(sys, "argv", [str(RECIPES / name), *argv])
    try:
        runpy.run_path(str(RECIPES / name), run_name="__main__")
    except SystemExit as exit_:
        return exit_.code
    return 0


def camera_base(size: int = 8, horizon: int = 4, seed: int = 0, cameras=("top",)):
    """A tiny flow-matching base on :class:`tests.user_env.CameraPointEnv`'s dict observation: the state and the
    camera's pixels (scaled to [0, 1]) into the vector encoder. Random weights."""
    from torchrl.data import Bounded, Composite, Unbounded

    from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy

    class CameraBase(FlowMatchingPolicy):
        family = "camera_test"

        def __init__(self):
            torch.manual_seed(seed)
            super().__init__(FlowMatchingConfig(obs_dim=2 + 3 * size * size * len(cameras), action_dim=2, horizon=horizon, num_steps=4, cond_dim=16, hidden=32, depth=1))
            self.encodes = 0

        @property
        def observation_spec(self):
            return Composite({keys.STATE: Unbounded((2,)), keys.IMAGES: Composite({c: Bounded(0, 255, (3, size, size), dtype=torch.uint8) for c in cameras})})

        def encode(self, obs):
            self.encodes += 1
            imgs = [obs.get((keys.IMAGES, c)).float().flatten(-3) / 255.0 for c in cameras]
            return super().encode(torch.cat([obs.get(keys.STATE), *imgs], -1))

    return CameraBase().freeze()
