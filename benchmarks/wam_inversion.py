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

import dataclasses
import time

import harness
import torch
from cross_family import TASKS

from fdtorchrl.inversion.joint import action_slice_optimize, joint_inversion
from fdtorchrl.inversion.per_step import euler_reverse, fixed_point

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


def table(d: dict) -> str:
    lines = []
    for task, b in d["bases"].items():
        (h, n), own, expert = b["noise"], d[task]["own"], d[task]["expert"]
        lines += [
            f"### `{task}`: world-action base from {b['demos']} demos (noise {h}x{n} = {h * n} dims, action slice {b['action'][0] * b['action'][1]}; K={b['K']}: "
            f"{b['K'] - 1} Euler steps sigma {b['sigma_max']:g} -> {b['sigma_min']:g}, terminal denoise)",
            "",
            "| method | action MSE, base's own actions | action MSE, expert chunks (mean / median) | expert chunks under FlowDAgger's 1e-2 | network evals / chunk | ms / chunk (expert) | mean ‖w*‖²/d (expert) |",
            "|---|---|---|---|---|---|---|",
            *(f"| {name} | {own[name]['action_mse']:.2e} | {e['action_mse']:.2e} / {e['median_mse']:.2e} | {e['kept_1e-2']:.0%} | {e['nfe_per_chunk']:.0f} | {e['ms_per_chunk']:.2f} | {e['noise_sq_norm_mean']:.2f} |"
              for name, e in expert.items()),
        ]
        j, a = expert["joint (terminal Adam + FP M5)"]["action_mse"], expert["action-slice Adam, 100 steps"]["action_mse"]
        lines += ["", f"Joint vs action-slice (100 steps) on expert chunks: {a / max(j, 1e-30):.0f}x lower error; terminal step's fixed-point contraction (median): "
                  f"{expert['per-step FP M5, all steps']['terminal_contraction_median']:.2f}.", ""]
    return "\n".join(lines)


def main() -> None:
    from fdtorchrl.pretrain import load_or_pretrain

    p = harness.parser(__doc__, "wam-inversion")
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--chunks", type=int, default=256)
    p.add_argument("--seed", type=int, default=123)
    args = harness.parse(p, smoke={"tasks": TASKS[:1], "chunks": 8})
    payload, bases = {}, {}
    for task in args.tasks:
        base_cfg = dataclasses.replace(harness.task_base(task), family="wam")
        base = load_or_pretrain(harness.smoke_base(base_cfg) if args.smoke else base_cfg, progress=False, cache_dir="runs/smoke/cache" if args.smoke else None)
        obs, expert = harness.expert_chunk_set(task, base.action_shape[0], chunks=args.chunks, seed=args.seed, demos=1 if args.smoke else 8)
        with torch.no_grad():
            own = base.sample(obs, torch.randn(obs.shape[0], *base.noise_shape, generator=torch.Generator().manual_seed(args.seed)))
        cond = base.encode(obs).detach()
        payload[task] = {"own": score(base, cond, own), "expert": score(base, cond, expert)}
        bases[task] = {"demos": base_cfg.num_demos, "noise": list(base.noise_shape), "action": list(base.action_shape), "K": base.num_steps,
                       "sigma_max": base.config.sigma_max, "sigma_min": base.config.sigma_min}
    harness.write("wam_inversion", {**payload, "bases": bases})


if __name__ == "__main__":
    main()
