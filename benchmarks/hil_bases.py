"""Where a gym-hil base leaves room, and whether its own demos lie on its support, on held-out initial states.

    python benchmarks/hil_bases.py '{"num_demos": 50, "action_noise": 0.5}'

Pretrains (or loads from the cache) a state base of ``gym_hil/PandaPickCubeBase-v0`` from noisy
scripted demos with the given ``PretrainConfig`` settings (over :data:`harness.HIL_BASE`'s), then on
initial states of seed 20000, apart from the sessions' evaluation episodes (seed 10000), so choosing
the base never looks at the episodes a result is measured on:

* ``held_out_sr``: the frozen base's SR on 25 episodes;
* ``demo_sq_median`` / ``demo_off_support``: 8 fresh noisy demos of the same expert and noise (seed
  123), cut into chunks and inverted through the base: the median ``||w*||^2 / d`` of their noise, and
  the share outside N(0, I)'s typical set (> 3). A base that models its demos' spread puts them near 1;
  one that memorised its demos needs noise far outside N(0, I) for any other chunk, so a correction
  there cannot be steered to. ``sample_sq_median``: the same for the base's own samples (about 1).

Prints one JSON line.
"""
from __future__ import annotations

import json
import sys
import time

import torch

HELD_OUT_SEED = 20_000
SUPPORT_SEED = 123


def measure(settings: dict) -> dict:
    from harness import HIL_BASE, HIL_TASK

    from fdtorchrl import keys
    from fdtorchrl.envs import make_env
    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.experiment import ExperimentConfig, task_env
    from fdtorchrl.inversion.transform import ActionInversion
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.operators import scripted_expert
    from fdtorchrl.policies.steered import SteeredPolicy
    from fdtorchrl.pretrain import PretrainConfig, collect_demos, demo_chunks, load_or_pretrain

    torch.set_num_threads(1)
    base_cfg = PretrainConfig(**{**HIL_BASE, **settings})
    t0 = time.perf_counter()
    base = load_or_pretrain(base_cfg, threads=1, progress=False)
    t1 = time.perf_counter()
    cfg = ExperimentConfig(task=HIL_TASK, base=base_cfg, max_episode_steps=base_cfg.max_episode_steps)
    evaluation = Evaluation(task_env(cfg), base, episodes=25, seed=HELD_OUT_SEED, execute_steps=base_cfg.horizon, max_steps=cfg.max_episode_steps)
    frozen = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(HELD_OUT_SEED)))
    sr = evaluation.run(frozen).success_rate
    env = make_env(HIL_TASK, num_envs=8, max_episode_steps=base_cfg.max_episode_steps)
    rollout = collect_demos(scripted_expert(HIL_TASK), env, max_steps=base_cfg.max_episode_steps, noise_std=base_cfg.action_noise, seed=SUPPORT_SEED)
    env.close()
    demos = demo_chunks(rollout, base_cfg.horizon).select(keys.OBS, keys.EXPERT_CHUNK)
    inversion = ActionInversion(base)
    sq = inversion.invert(demos.clone()).get(keys.NOISE_SQ_NORM)
    obs = demos.get(keys.OBS)
    cond = base.encode(obs)
    own = base.decode(base.sample_from_cond(cond, torch.randn(len(obs), *base.noise_shape, generator=torch.Generator().manual_seed(SUPPORT_SEED))), cond)
    own_sq = inversion.invert(demos.clone().set(keys.EXPERT_CHUNK, own)).get(keys.NOISE_SQ_NORM)
    return {"settings": settings, "held_out_sr": sr, "demo_chunks": len(sq), "demo_sq_median": float(sq.median()), "demo_off_support": float((sq > 3).float().mean()),
            "sample_sq_median": float(own_sq.median()), "pretrain_s": t1 - t0, "eval_s": time.perf_counter() - t1}


def main() -> None:
    from harness import quiet

    quiet()
    print(json.dumps(measure(json.loads(sys.argv[1]) if len(sys.argv) > 1 else {})), flush=True)


if __name__ == "__main__":
    main()
