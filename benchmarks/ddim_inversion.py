"""DDIM inversion on MetaWorld and robosuite Lift: per-step fixed point against the one-step-lag inverse (issue 5's first number).

    python benchmarks/ddim_inversion.py                  # assembly, hammer, dial-turn, Lift (~4 min)

For each task a DDIM (epsilon-prediction, cosine schedule, K = 10, eta = 0) base
is pretrained on the same demos as the task's flow-matching base (cached under
``base-ddim-*``). 256 scripted-expert chunks are inverted with the one-step-lag
inverse of diffusers' ``DDIMInverseScheduler`` (epsilon evaluated at the step's
known end: ``euler_reverse`` in the step form), per-step fixed point (M = 5, 10)
with and without the safeguard that keeps each step's lowest-residual update (for
steps whose map does not contract), and Anderson, all in the same run; each is scored by the action MSE of
``sample(s, w*)`` against the expert chunk. Writes
benchmarks/results/ddim_inversion.{md,json}.
"""
from __future__ import annotations

import argparse
import time

import torch

from _common import expert_chunk_set, quiet, task_base, write
from fdtorchrl.inversion.solvers import anderson, euler_reverse, fixed_point
from fdtorchrl.policies.diffusion import DDIMPolicy
from fdtorchrl.pretrain import load_or_pretrain

METHODS = {
    "one-step-lag inverse (DDIMInverseScheduler form)": lambda p, c, a: euler_reverse(p, c, a),
    "per-step FP M5": lambda p, c, a: fixed_point(p, c, a, num_iters=5),
    "per-step FP M10": lambda p, c, a: fixed_point(p, c, a, num_iters=10),
    "per-step FP M5, safeguarded": lambda p, c, a: fixed_point(p, c, a, num_iters=5, safeguard=True),
    "per-step FP M10, safeguarded": lambda p, c, a: fixed_point(p, c, a, num_iters=10, safeguard=True),
    "Anderson tol 1e-5": lambda p, c, a: anderson(p, c, a, tol=1e-5, num_iters=20),
}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=["assembly-v3", "hammer-v3", "dial-turn-v3", "Lift"])
    p.add_argument("--chunks", type=int, default=256)
    p.add_argument("--seed", type=int, default=123)
    args = p.parse_args()
    quiet()
    torch.set_num_threads(1)
    payload, lines = {}, []
    for task in args.tasks:
        base = load_or_pretrain(task_base(task), progress=False, family=DDIMPolicy)
        obs, actions = expert_chunk_set(task, base.noise_shape[0], chunks=args.chunks, seed=args.seed)
        with torch.no_grad():
            cond = base.encode(obs)
            rows = {}
            for name, fn in METHODS.items():
                t0 = time.perf_counter()
                res = fn(base, cond, actions)
                ms = (time.perf_counter() - t0) * 1e3 / obs.shape[0]
                mse = (base.sample_from_cond(cond, res.noise) - actions).pow(2).mean().item()
                sq = res.noise.flatten(1).pow(2).mean(1)
                rows[name] = {"action_mse": mse, "nfe_per_chunk": res.mean_nfe, "ms_per_chunk": ms, "noise_sq_norm_mean": sq.mean().item(), "max_contraction": res.contraction.nan_to_num(0).max().item()}
        lag = rows[next(iter(METHODS))]["action_mse"]
        payload[task] = rows
        lines += [
            f"### `{task}`: {obs.shape[0]} scripted-expert chunks, DDIM base from {task_base(task).num_demos} demos (H={base.noise_shape[0]}, A={base.noise_shape[1]}, K={base.num_steps})",
            "",
            "| inverter | action MSE | one-step-lag MSE ÷ this | velocity evals / chunk | ms / chunk (batched) | mean ‖w‖²/d | max contraction |",
            "|---|---|---|---|---|---|---|",
            *[f"| {k} | {r['action_mse']:.2e} | {lag / r['action_mse']:.3g}x | {r['nfe_per_chunk']:.1f} | {r['ms_per_chunk']:.3f} | {r['noise_sq_norm_mean']:.2f} | {r['max_contraction']:.2f} |" for k, r in rows.items()],
            "",
        ]
    write("ddim_inversion", {"args": vars(args), "tasks": payload}, "\n".join(lines))


if __name__ == "__main__":
    main()
