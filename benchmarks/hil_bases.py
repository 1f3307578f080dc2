"""Where a gym-hil base leaves room: its SR on held-out initial states (not the evaluation episodes).

    python benchmarks/hil_bases.py '{"num_demos": 10, "action_noise": 0.3}'

Pretrains (or loads from the cache) a state base of ``gym_hil/PandaPickCubeBase-v0`` from noisy
scripted demos with the given ``PretrainConfig`` settings (over :data:`_common.HIL_BASE`'s) and evaluates
the frozen base on 25 initial states of seed 20000, apart from the sessions' evaluation episodes
(seed 10000), so choosing the base never looks at the episodes a result is measured on. Prints one JSON line.
"""
from __future__ import annotations

import json
import sys
import time

import torch

HELD_OUT_SEED = 20_000


def main() -> None:
    from _common import HIL_BASE, HIL_TASK, quiet

    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.experiment import ExperimentConfig, task_env
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import SteeredPolicy
    from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

    quiet()
    settings = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
    torch.set_num_threads(1)
    base_cfg = PretrainConfig(**{**HIL_BASE, **settings})
    t0 = time.perf_counter()
    base = load_or_pretrain(base_cfg, threads=1, progress=False)
    t1 = time.perf_counter()
    cfg = ExperimentConfig(task=HIL_TASK, base=base_cfg, max_episode_steps=base_cfg.max_episode_steps)
    evaluation = Evaluation(task_env(cfg), base, episodes=25, seed=HELD_OUT_SEED, execute_steps=base_cfg.horizon, max_steps=cfg.max_episode_steps)
    frozen = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(HELD_OUT_SEED)))
    result = evaluation.run(frozen)
    print(json.dumps({"task": HIL_TASK, "settings": settings, "held_out_sr": result.success_rate, "pretrain_s": t1 - t0, "eval_s": time.perf_counter() - t1}), flush=True)


if __name__ == "__main__":
    main()
