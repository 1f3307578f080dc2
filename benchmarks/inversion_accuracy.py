"""Per-step fixed-point inversion vs a single Euler reverse pass, on scripted-expert chunks.

    python benchmarks/inversion_accuracy.py [--task assembly-v3] [--chunks 256] [--iters 5]

Inverts the same expert chunks (clean scripted-expert rollouts, chunk starts
at every step) through the main job's default base, reconstructs them with the
base's K-step sampler, and reports action MSE, velocity evaluations and wall
time per chunk, with ratios to Euler reverse measured in the same run.
"""
from __future__ import annotations

import argparse
import time

import torch

from _common import quiet, write
from fdtorchrl import keys
from fdtorchrl.envs.metaworld import make_metaworld_env
from fdtorchrl.inversion.solvers import euler_reverse, fixed_point
from fdtorchrl.operators.scripted import MetaWorldExpert
from fdtorchrl.pretrain import PretrainConfig, collect_demos, demo_chunks, load_or_pretrain


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="assembly-v3")
    p.add_argument("--chunks", type=int, default=256)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--seed", type=int, default=123)
    args = p.parse_args()
    quiet()
    base = load_or_pretrain(PretrainConfig(task=args.task), progress=False)
    env = make_metaworld_env(args.task, num_envs=8)
    rollout = collect_demos(MetaWorldExpert(args.task), env, max_steps=300, noise_std=0.0, seed=args.seed)
    data = demo_chunks(rollout, base.noise_shape[0], labels="expert")
    idx = torch.randperm(data.batch_size[0], generator=torch.Generator().manual_seed(args.seed))[: args.chunks]
    obs, actions = data[idx].get(keys.OBS), data[idx].get(keys.EXPERT_CHUNK)

    rows = {}
    for name, fn in (("euler_reverse", lambda c, a: euler_reverse(base, c, a)), (f"fixed_point_M{args.iters}", lambda c, a: fixed_point(base, c, a, num_iters=args.iters))):
        with torch.no_grad():
            cond = base.encode(obs)
            fn(cond[:8], actions[:8])  # warm-up
            t0 = time.perf_counter()
            res = fn(cond, actions)
            batched = (time.perf_counter() - t0) / obs.shape[0]
            singles = []
            for i in range(16):
                t0 = time.perf_counter()
                fn(cond[i : i + 1], actions[i : i + 1])
                singles.append(time.perf_counter() - t0)
            recon = base.sample_from_cond(cond, res.noise)
        rows[name] = {
            "action_mse": (recon - actions).pow(2).mean().item(),
            "nfe_per_chunk": res.nfe,
            "ms_per_chunk_batched": 1e3 * batched,
            "ms_per_chunk_single": 1e3 * sorted(singles)[len(singles) // 2],
            "noise_sq_norm": res.noise.flatten(1).pow(2).mean(1).mean().item(),
        }
    ref = rows["euler_reverse"]
    lines = [
        f"Inversion of {obs.shape[0]} scripted-expert chunks (H={base.noise_shape[0]}, A={base.noise_shape[1]}, K={base.num_steps}) on `{args.task}`, default base.",
        "",
        "| method | action MSE | MSE ratio to Euler reverse | velocity evals / chunk | ms / chunk (batched) | ms / chunk (single) | mean ‖w‖²/d |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['action_mse']:.2e} | {r['action_mse'] / ref['action_mse']:.2e} | {r['nfe_per_chunk']} | {r['ms_per_chunk_batched']:.3f} | {r['ms_per_chunk_single']:.2f} | {r['noise_sq_norm']:.2f} |"
        )
    fp = rows[f"fixed_point_M{args.iters}"]
    lines += ["", f"Euler reverse MSE / fixed point MSE = **{ref['action_mse'] / fp['action_mse']:.0f}x**."]
    write(f"inversion_accuracy_{args.task}", {"args": vars(args), "rows": rows}, "\n".join(lines))


if __name__ == "__main__":
    main()
