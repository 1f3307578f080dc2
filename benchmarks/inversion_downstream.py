"""FlowDAgger trained on each inverter's targets: the downstream columns of the inversion benchmark.

    python benchmarks/inversion_downstream.py                       # assembly + hammer, 3 seeds, every method
    python benchmarks/inversion_downstream.py --tasks assembly-v3 --seeds 0 --methods euler_reverse fixed_point_M5

A cell per (task, method, seed): one main-job session with only the inverter settings changed (same base
per (task, seed), operator, 50 episodes and 25 fixed evaluation episodes). Writes
results/inversion_downstream[_<tag>].{md,json}.
"""
from __future__ import annotations

import statistics
from pathlib import Path

import harness

from fdtorchrl.experiment import ExperimentConfig

# method -> overrides of FlowDAggerConfig; the typicality filter (drop ||w*||^2/d > 3) stays on unless a row says otherwise
METHODS: dict[str, dict] = {
    "euler_reverse": {"inverter": "euler_reverse", "max_noise_sq_norm": 3.0},
    "fixed_point_M5": {"inverter": "fixed_point", "max_noise_sq_norm": 3.0},
    "anderson_tol1e-4": {"inverter": "anderson", "inverter_kwargs": {"tol": 1e-4}, "max_noise_sq_norm": 3.0},
    "trajectory_fp_k5": {"inverter": "trajectory_fixed_point", "inverter_kwargs": {"num_iters": 5}, "max_noise_sq_norm": 3.0},
    "adam_20": {"inverter": "optimize", "inverter_kwargs": {"num_iters": 20, "lr": 1e-2}, "max_noise_sq_norm": 3.0},
    "fixed_point_M5_no_filter": {"inverter": "fixed_point", "max_noise_sq_norm": None},
    "fixed_point_M5_project3": {"inverter": "fixed_point", "project_noise_sq_norm": 3.0, "max_noise_sq_norm": None, "max_recon_error": None},
}


def table(d: dict) -> str:
    mean, a = statistics.mean, d["args"]
    lines = [
        f"FlowDAgger trained on each inverter's targets: {a['episodes']} adaptation episodes, seeds {a['seeds']}, "
        f"{harness.eval_episodes(d['cells'][0]['runs'][0])} fixed evaluation episodes per point, main-job defaults otherwise (hammer's base from {harness.task_base('hammer-v3').num_demos} demos) "
        "(typicality filter ||w*||^2/d <= 3 and recon-error filter 1e-2 on, except: `no_filter` keeps atypical targets; "
        "`project3` scales targets with ||w*||^2/d > 3 back onto ||w||^2/d = 3 and keeps every one).",
        "",
        "| task | method | base SR | adapted SR (mean) | per seed | gain | chunks kept / dropped (mean) |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in d["cells"]:
        ms = c["runs"]
        per_seed = " ".join(f"{m['adapted_sr']:.2f}" for m in ms)
        lines.append(
            f"| {c['task']} | {c['method']} | {mean(m['base_sr'] for m in ms):.2f} | **{mean(m['adapted_sr'] for m in ms):.2f}** | {per_seed} | "
            f"{mean(m['gain'] for m in ms):+.2f} | {mean(m['totals']['kept'] for m in ms):.0f} / {mean(m['totals']['dropped'] for m in ms):.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = harness.parser(__doc__, "inversion-downstream")
    p.add_argument("--tasks", nargs="+", default=["assembly-v3", "hammer-v3"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--tag", default="", help="write results/inversion_downstream_<tag>.* (a subset run keeps the main table)")
    args = harness.parse(p, smoke={"tasks": ["assembly-v3"], "seeds": [0], "methods": ["fixed_point_M5"]})
    grid = [((task, method, seed), ExperimentConfig(task=task, seed=seed, episodes=args.episodes, algo=METHODS[method], base=harness.task_base(task), progress=False,
                                                   run_dir=str(Path(args.runs) / f"{task}-{method}-e{args.episodes}-s{seed}")))
            for task in args.tasks for seed in args.seeds for method in args.methods]
    cells, _ = harness.sessions(grid)
    payload = {"args": vars(args), "methods": METHODS, "cells": [{"task": t, "method": k, "runs": [harness.kept(m) for m in ms]} for (t, k), ms in cells.items()]}
    harness.write("inversion_downstream" + (f"_{args.tag}" if args.tag else ""), payload)


if __name__ == "__main__":
    main()
