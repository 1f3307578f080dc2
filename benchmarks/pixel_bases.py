"""Where a task's pixel base leaves room: its SR on held-out initial states (not the evaluation episodes).

    python benchmarks/pixel_bases.py hammer-v3 '{"batch_size": 128}'
    python benchmarks/pixel_bases.py lever-pull-v3 '{"batch_size": 128, "train_steps": 2000}'

Pretrains (or loads from the cache) the pixel base of ``task`` with the given ``PretrainConfig``
settings (camera ``corner`` unless ``cameras`` is given) and evaluates the frozen base on 25 initial
states of seed 20000, apart from the sessions' evaluation episodes (seed 10000), so choosing
:data:`harness.PIXEL_BASES` never looks at the episodes a result is measured on. Prints one JSON line.
"""
from __future__ import annotations

import json
import sys
import time

import torch

HELD_OUT_SEED = 20_000


def main() -> None:
    from harness import quiet

    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.experiment import ExperimentConfig, task_env
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import SteeredPolicy
    from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

    if len(sys.argv) not in (2, 3):
        raise SystemExit(f"usage: {sys.argv[0]} TASK ['{{\"setting\": value, ...}}']")
    quiet()
    task, settings = sys.argv[1], json.loads(sys.argv[2]) if len(sys.argv) == 3 else {}
    torch.set_num_threads(1)
    base_cfg = PretrainConfig(task=task, **{"cameras": "corner", **settings})
    t0 = time.perf_counter()
    base = load_or_pretrain(base_cfg, threads=1)
    t1 = time.perf_counter()
    cfg = ExperimentConfig(task=task, base=base_cfg)
    evaluation = Evaluation(task_env(cfg), base, episodes=25, seed=HELD_OUT_SEED, execute_steps=base_cfg.horizon, max_steps=cfg.max_episode_steps)
    frozen = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(HELD_OUT_SEED)))
    result = evaluation.run(frozen)
    print(json.dumps({"task": task, "settings": settings, "held_out_sr": result.success_rate, "pretrain_s": t1 - t0, "eval_s": time.perf_counter() - t1}))


if __name__ == "__main__":
    main()
