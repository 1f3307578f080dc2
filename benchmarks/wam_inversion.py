"""World-action model inversion: joint inversion against the action-slice-only variant (paper appendix A.2).

    python benchmarks/wam_inversion.py                  # the 4 cross-family tasks, seed-0 bases (~4 min)

For each task's world-action base (the cross-family benchmark's seed-0 base), two
sets of 256 chunks are inverted: the base's own actions (``sample(s, w)``, ``w ~ N(0, I)``)
and scripted-expert chunks. Methods, all in the same run, scored by the action MSE of
``decode(sample(s, w*))`` against the chunk:

* ``joint``: the joint target (the base's clean latent from the reference noise, only the
  action slice moved), terminal denoise by Adam anchored at the base's pre-terminal
  state (at most 200 steps, tolerance 1e-3), fixed point M = 5 before it (the default);
* ``per-step FP, all steps``: the same target, fixed point M = 5 on every step, the terminal one included;
* ``one-step-lag``: the same target, one explicit reverse pass;
* ``action-slice Adam``: Adam on the action frames of the noise only (others at the
  reference), through the whole chained sampler, 100 and 300 steps (lr 0.05).

Writes benchmarks/results/wam_inversion.{md,json}.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from _common import expert_chunk_set, quiet, task_base, write
from cross_family import TASKS
from fdtorchrl.inversion.joint import action_slice_optimize, joint_inversion
from fdtorchrl.inversion.per_step import euler_reverse, fixed_point
from fdtorchrl.pretrain import load_or_pretrain

LATENT = {
    "joint (terminal Adam + FP M5)": lambda p, c, t: joint_inversion(p, c, t),
    "per-step FP M5, all steps": lambda p, c, t: fixed_point(p, c, t, num_iters=5),
    "one-step-lag": lambda p, c, t: euler_reverse(p, c, t),
}
ACTION_ONLY = {"action-slice Adam, 100 steps": 100, "action-slice Adam, 300 steps": 300}


def score(base, cond, chunks) -> dict:
    rows = {}
    target = base.inversion_target(cond, chunks)
    for name, fn in LATENT.items():
        t0 = time.perf_counter()
        res = fn(base, cond, target)
        ms = (time.perf_counter() - t0) * 1e3 / chunks.shape[0]
        with torch.no_grad():
            per_chunk = (base.decode(base.sample_from_cond(cond, res.noise), cond) - chunks).pow(2).flatten(1).mean(1)
        rows[name] = {"action_mse": per_chunk.mean().item(), "median_mse": per_chunk.median().item(), "kept_1e-2": (per_chunk <= 1e-2).float().mean().item(), "nfe_per_chunk": res.mean_nfe, "ms_per_chunk": ms, "noise_sq_norm_mean": res.noise.flatten(1).pow(2).mean(1).mean().item(),
                      "terminal_contraction_median": res.contraction[:, -1].nanmedian().item()}
    for name, iters in ACTION_ONLY.items():
        t0 = time.perf_counter()
        w, err = action_slice_optimize(base, cond, chunks, num_iters=iters, lr=0.05)
        ms = (time.perf_counter() - t0) * 1e3 / chunks.shape[0]
        rows[name] = {"action_mse": err.mean().item(), "median_mse": err.median().item(), "kept_1e-2": (err <= 1e-2).float().mean().item(), "nfe_per_chunk": float(iters * base.num_steps), "ms_per_chunk": ms, "noise_sq_norm_mean": w.flatten(1).pow(2).mean(1).mean().item()}
    return rows


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--chunks", type=int, default=256)
    p.add_argument("--seed", type=int, default=123)
    args = p.parse_args()
    quiet()
    torch.set_num_threads(1)
    payload, lines = {}, []
    for task in args.tasks:
        base = load_or_pretrain(dataclasses.replace(task_base(task), family="wam"), progress=False)
        obs, expert = expert_chunk_set(task, base.action_shape[0], chunks=args.chunks, seed=args.seed)
        with torch.no_grad():
            own = base.sample(obs, torch.randn(obs.shape[0], *base.noise_shape, generator=torch.Generator().manual_seed(args.seed)))
        cond = base.encode(obs).detach()
        payload[task] = {"own": score(base, cond, own), "expert": score(base, cond, expert)}
        lines += [
            f"### `{task}`: world-action base from {task_base(task).num_demos} demos (noise {base.noise_shape[0]}x{base.noise_shape[1]} = "
            f"{base.noise_shape[0] * base.noise_shape[1]} dims, action slice {base.action_shape[0] * base.action_shape[1]}; K={base.num_steps}: "
            f"{base.num_steps - 1} Euler steps sigma {base.config.sigma_max:g} -> {base.config.sigma_min:g}, terminal denoise)",
            "",
            "| method | action MSE, base's own actions | action MSE, expert chunks (mean / median) | expert chunks under FlowDAgger's 1e-2 | network evals / chunk | ms / chunk (expert) | mean ‖w*‖²/d (expert) |",
            "|---|---|---|---|---|---|---|",
        ]
        for name in payload[task]["own"]:
            o, e = payload[task]["own"][name], payload[task]["expert"][name]
            lines.append(f"| {name} | {o['action_mse']:.2e} | {e['action_mse']:.2e} / {e['median_mse']:.2e} | {e['kept_1e-2']:.0%} | {e['nfe_per_chunk']:.0f} | {e['ms_per_chunk']:.2f} | {e['noise_sq_norm_mean']:.2f} |")
        j, a = payload[task]["expert"]["joint (terminal Adam + FP M5)"]["action_mse"], payload[task]["expert"]["action-slice Adam, 100 steps"]["action_mse"]
        lines += ["", f"Joint vs action-slice (100 steps) on expert chunks: {a / max(j, 1e-30):.0f}x lower error; terminal step's fixed-point contraction (median): "
                  f"{payload[task]['expert']['per-step FP M5, all steps']['terminal_contraction_median']:.2f}.", ""]
    write("wam_inversion", payload, "\n".join(lines))


if __name__ == "__main__":
    main()
