"""Downstream columns of the inversion benchmark: FlowDAgger trained on each inverter's targets.

    python benchmarks/inversion_downstream.py                       # assembly + hammer, 3 seeds, every method
    python benchmarks/inversion_downstream.py --tasks assembly-v3 --seeds 0 --methods euler_reverse fixed_point_M5

Every (task, method, seed) cell is one main-job run with only the inverter
settings changed (same base per (task, seed), same operator, same 50
episodes, same 25 fixed evaluation episodes); a finished cell is read back
from its run directory, so an interrupted benchmark resumes. Writes
benchmarks/results/inversion_downstream.{md,json}.
"""
from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from _common import quiet, run_cell, task_base, write
from fdtorchrl.experiment import ExperimentConfig

# method -> overrides of FlowDAggerConfig. The pipeline's typicality filter (drop ||w*||^2/d > 3)
# stays on except where a row says otherwise.
METHODS: dict[str, dict] = {
    "euler_reverse": {"inverter": "euler_reverse"},
    "fixed_point_M5": {"inverter": "fixed_point"},
    "anderson_tol1e-4": {"inverter": "anderson", "inverter_kwargs": {"tol": 1e-4}},
    "trajectory_fp_k5": {"inverter": "trajectory_fixed_point", "inverter_kwargs": {"num_iters": 5}},
    "adam_20": {"inverter": "optimize", "inverter_kwargs": {"num_iters": 20, "lr": 1e-2}},
    "fixed_point_M5_no_filter": {"inverter": "fixed_point", "max_noise_sq_norm": None},
    "fixed_point_M5_project3": {"inverter": "fixed_point", "project_noise_sq_norm": 3.0, "max_noise_sq_norm": None, "max_recon_error": None},
}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=["assembly-v3", "hammer-v3"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--runs", default="runs/benchmark-inversion-downstream")
    p.add_argument("--tag", default="", help="write results/inversion_downstream_<tag>.* (a subset run keeps the main table)")
    args = p.parse_args()
    quiet()
    cells: dict[tuple[str, str], list[dict]] = {}
    for task in args.tasks:
        for seed in args.seeds:
            for method in args.methods:
                cfg = ExperimentConfig(
                    task=task, seed=seed, episodes=args.episodes, algo=METHODS[method], base=task_base(task), progress=False,
                    run_dir=str(Path(args.runs) / f"{task}-{method}-e{args.episodes}-s{seed}"),
                )
                cells.setdefault((task, method), []).append(run_cell(cfg, log_line=f"{task} {method} seed {seed}: "))

    mean = statistics.mean
    lines = [
        f"FlowDAgger trained on each inverter's targets: {args.episodes} adaptation episodes, seeds {args.seeds}, "
        f"{cells[(args.tasks[0], args.methods[0])][0]['settings']['eval_episodes']} fixed evaluation episodes per point, main-job defaults otherwise (hammer's base from {task_base('hammer-v3').num_demos} demos) "
        "(typicality filter ||w*||^2/d <= 3 and recon-error filter 1e-2 on, except: `no_filter` keeps atypical targets; "
        "`project3` scales targets with ||w*||^2/d > 3 back onto ||w||^2/d = 3 and keeps every one).",
        "",
        "| task | method | base SR | adapted SR (mean) | per seed | gain | chunks kept / dropped (mean) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (task, method), ms in cells.items():
        per_seed = " ".join(f"{m['adapted_sr']:.2f}" for m in ms)
        lines.append(
            f"| {task} | {method} | {mean(m['base_sr'] for m in ms):.2f} | **{mean(m['adapted_sr'] for m in ms):.2f}** | {per_seed} | "
            f"{mean(m['gain'] for m in ms):+.2f} | {mean(m['totals']['kept'] for m in ms):.0f} / {mean(m['totals']['dropped'] for m in ms):.0f} |"
        )
    payload = {"args": vars(args), "methods": METHODS, "cells": [{"task": t, "method": k, "runs": [{x: m[x] for x in ("seed", "base_sr", "adapted_sr", "gain", "evaluations", "totals", "wall_time_s")} for m in ms]} for (t, k), ms in cells.items()]}
    write("inversion_downstream" + (f"_{args.tag}" if args.tag else ""), payload, "\n".join(lines))


if __name__ == "__main__":
    main()
