"""The DSRL cross-check: stable-baselines3's SAC on our noise-space env, with our DSRL's settings.

DSRL's authors built on stable-baselines3. ``run_sb3_cell(cfg)`` runs SB3's SAC
(twin Q, automatic entropy, soft targets; ``MlpPolicy`` of the same width and
depth) on :class:`~fdtorchrl.envs.noise_space.NoiseSpaceGym` over the same
frozen base, with the same budget (episodes, 100 gradient steps after each,
learning starts, batch, learning rate, gamma, tau, noise bound, sparse success
reward), normalised observations as our actor sees them, and evaluates its
deterministic policy with the same ``evaluate`` on the same initial states.
It returns (and writes to ``<run_dir>/metrics.json``) metrics in the format of
``fdtorchrl.session.run``; a finished run with the same settings is read back.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from harness import finished_run
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from fdtorchrl import keys
from fdtorchrl.envs.noise_space import NoiseSpaceGym
from fdtorchrl.evaluation import Evaluation
from fdtorchrl.experiment import task_env
from fdtorchrl.io import atomic_json_dump
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.steered import SteeredPolicy
from fdtorchrl.pretrain import load_or_pretrain


class SB3Noise(TensorDictModuleBase):
    """Noise source: SB3's deterministic action on the base-normalised observation."""

    def __init__(self, model, base):
        super().__init__()
        self.model, self.base = model, base
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = self.base.obs_norm(td.get(keys.OBS)).numpy().astype(np.float32)
        action, _ = self.model.predict(obs, deterministic=True)
        td.set(keys.NOISE, torch.as_tensor(action, dtype=torch.float32).reshape(*td.batch_size, *self.base.noise_shape))
        return td


def run_sb3_cell(cfg, *, log_line: str = "") -> dict:
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    saved = finished_run(cfg)
    if saved is not None:
        return saved
    run_dir = Path(cfg.run_dir)
    t_start = time.perf_counter()
    torch.set_num_threads(cfg.torch_threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    base = load_or_pretrain(cfg.base_config(), cache_dir=cfg.cache_dir, progress=False)
    evaluation = Evaluation(task_env(cfg), base, episodes=cfg.eval_episodes, seed=cfg.eval_seed,
                            execute_steps=cfg.execute_steps, max_steps=cfg.max_episode_steps)  # the session's own evaluation (conditioned for a generalist base)

    def eval_point(actor, episode: int) -> dict:
        res = evaluation.run(actor)
        return {"episode": episode, "success_rate": res.success_rate, "successes": res.successes, "env_steps": res.env_steps, "steps_per_second": res.steps_per_second}

    base_eval = eval_point(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(cfg.eval_seed))), 0)
    dsrl = cfg.algo_config()
    env = NoiseSpaceGym(cfg.task, base, execute_steps=cfg.execute_steps, bound=dsrl.bound, reward=dsrl.reward, max_episode_steps=cfg.max_episode_steps, normalize_obs=True,
                        conditioning=cfg.base_conditioning())
    model = SAC(
        "MlpPolicy", env, learning_rate=dsrl.lr, buffer_size=dsrl.capacity, learning_starts=dsrl.learning_starts, batch_size=dsrl.batch_size,
        tau=dsrl.tau, gamma=dsrl.gamma, train_freq=(1, "episode"), gradient_steps=dsrl.updates_per_episode, ent_coef="auto",
        policy_kwargs={"net_arch": [dsrl.hidden] * dsrl.depth}, seed=cfg.seed, device="cpu", verbose=0,
    )
    evals, episodes = [dict(base_eval)], 0
    actor = SteeredPolicy(base, SB3Noise(model, base))
    while episodes < cfg.episodes:
        n = min(cfg.eval_every, cfg.episodes - episodes)
        model.learn(total_timesteps=10**9, callback=StopTrainingOnMaxEpisodes(max_episodes=n), reset_num_timesteps=False)
        episodes += n
        evals.append(eval_point(actor, episodes))
    final = evals[-1]
    metrics = {
        "task": cfg.task, "algorithm": "dsrl_sb3", "seed": cfg.seed, "base_sr": base_eval["success_rate"], "adapted_sr": final["success_rate"],
        "gain": final["success_rate"] - base_eval["success_rate"], "evaluations": evals,
        "eval_initial_state_seeds": [cfg.eval_seed + i for i in range(cfg.eval_episodes)],
        "totals": {"updates": int(model._n_updates), "autonomous": int(model.num_timesteps), "env_steps": env.env_steps},
        "wall_time_s": time.perf_counter() - t_start, "settings": dataclasses.asdict(cfg), "run_dir": str(run_dir),
    }
    atomic_json_dump(metrics, run_dir / "metrics.json")
    evaluation.close()
    print(f"{log_line}base {metrics['base_sr']:.2f} -> adapted {metrics['adapted_sr']:.2f} ({metrics['gain']:+.2f}) in {metrics['wall_time_s']:.0f} s", flush=True)
    return metrics
