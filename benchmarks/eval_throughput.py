"""Evaluation env steps per second, next to the raw simulator's, on the same machine in the same run.

    python benchmarks/eval_throughput.py [--task assembly-v3] [--envs 25] [--steps 300]

Raw: MetaWorld's env stepped directly with random actions, one env, no TorchRL.
Evaluation: ``fdtorchrl.evaluation.Evaluation`` (a TorchRL collector) with the default base policy on a
batched TorchRL env (one copy per evaluation episode, one policy call per
chunk for the whole batch).
"""
from __future__ import annotations

import time

import harness
import numpy as np
import torch

from fdtorchrl.envs import TaskEnv
from fdtorchrl.envs.metaworld import MetaWorldTask
from fdtorchrl.evaluation import Evaluation
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.steered import SteeredPolicy
from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain


def raw_steps_per_second(task: str, steps: int) -> float:
    env = MetaWorldTask(task, max_episode_steps=steps, terminate_on_success=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        env._env.step(a)
    return steps / (time.perf_counter() - t0)


def table(d: dict) -> str:
    a, raw, ev = d["args"], d["raw_steps_per_s"], d["eval_steps_per_s"]
    return "\n".join([
        f"`{a['task']}`: {a['envs']} evaluation episodes of up to {a['steps']} steps, default base, 4 actions per chunk.",
        "",
        "| what | env steps / s | ratio to raw |",
        "|---|---|---|",
        f"| raw MetaWorld step (1 env, no TorchRL, no policy) | {raw:.0f} | 1.00 |",
        f"| `evaluate` (batched TorchRL env + policy) | {ev:.0f} | {ev / raw:.2f} |",
    ])


def main() -> None:
    p = harness.parser(__doc__, "eval-throughput")
    p.add_argument("--task", default="assembly-v3")
    p.add_argument("--envs", type=int, default=25)
    p.add_argument("--steps", type=int, default=300)
    args = harness.parse(p, smoke={"envs": 2, "steps": 20})
    base_cfg = PretrainConfig(task=args.task)
    base = load_or_pretrain(harness.smoke_base(base_cfg) if args.smoke else base_cfg, progress=False, cache_dir="runs/smoke/cache" if args.smoke else None)
    evaluation = Evaluation(TaskEnv(args.task, max_episode_steps=args.steps), base, episodes=args.envs, seed=10_000, execute_steps=4, max_steps=args.steps)
    policy = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0)))
    evaluation.run(policy)  # warm-up
    raw = raw_steps_per_second(args.task, 3000)
    res = evaluation.run(policy)
    args_out = {k: v for k, v in vars(args).items() if k not in ("runs", "smoke")}
    harness.write(f"eval_throughput_{args.task}", {"args": args_out, "raw_steps_per_s": raw, "eval_steps_per_s": res.steps_per_second, "eval_env_steps": res.env_steps})


if __name__ == "__main__":
    main()
