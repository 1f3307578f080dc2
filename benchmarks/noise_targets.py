"""Which noise target makes FlowDAgger learn fastest (issue 16 item 2), and the default typicality filter (issue 14 item 5).

    python benchmarks/noise_targets.py                                   # 2 tasks x 4 targets x seeds 0-2
    python benchmarks/noise_targets.py --seeds 0 --tasks soccer-v3       # one cell row

Every (task, target, seed) cell is one main-job run (50 episodes, 25 evaluation episodes, an
evaluation every 5 episodes for the learning curve) with only the target settings changed, on
MetaWorld tasks the old default (drop at ``||w*||^2/d > 3``) was *not* chosen on:
``inversion_downstream`` used assembly and hammer, ``method_comparison`` assembly, hammer,
dial-turn, lever-pull, box-close and stick-push. Each task's flow-matching base is the main
job's (20 demos). The targets:

* ``drop3``: per-step FP M = 5, drop ``||w*||^2/d > 3`` and action MSE > 1e-2 (the default until 2026-12-17);
* ``no_filter``: the same, no typicality filter (the recon-error filter stays; the default since);
* ``project3``: targets above 3 scaled back onto ``||w||^2/d = 3``, every one kept;
* ``typical``: the constrained solve (``newton_typical``: Newton per step, then where
  ``||w*||^2/d > 3`` the least reconstruction error with ``||w||^2/d <= 3`` exactly), every one kept.

Cells are resumable (a finished run is read back). Writes results/noise_targets.{md,json}.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from statistics import mean

from _common import quiet, run_cell, task_base, write
from fdtorchrl.experiment import ExperimentConfig

TASKS = ["soccer-v3", "pick-place-v3"]
TARGETS = {
    "drop3": {"max_noise_sq_norm": 3.0},
    "no_filter": {"max_noise_sq_norm": None},
    "project3": {"project_noise_sq_norm": 3.0, "max_noise_sq_norm": None, "max_recon_error": None},
    "typical": {"inverter": "newton_typical", "max_recon_error": None},
}
POINTS = (10, 25, 50)


def sr_at(m: dict, episode: int) -> float:
    return next(e["success_rate"] for e in m["evaluations"] if e["episode"] == episode)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--targets", nargs="+", default=list(TARGETS), choices=list(TARGETS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--runs", default="runs/benchmark-noise-targets")
    args = p.parse_args()
    quiet()
    cells: dict[tuple[str, str], list[dict]] = {}
    for seed in args.seeds:
        for task in args.tasks:
            for target in args.targets:
                cfg = ExperimentConfig(
                    task=task, seed=seed, episodes=50, eval_every=5, algo=TARGETS[target], base=task_base(task), progress=False, logger="",
                    run_dir=str(Path(args.runs) / f"{task}-{target}-s{seed}"),
                )
                cells.setdefault((task, target), []).append(run_cell(cfg, log_line=f"{task} {target} seed {seed}: "))
    lines = [
        f"FlowDAgger with each noise target: main-job settings (50 episodes, 25 fixed evaluation episodes, an evaluation every 5), "
        f"seeds {args.seeds}, tasks the default filter was not chosen on ({', '.join(args.tasks)}; 20-demo flow-matching bases). "
        "SR after 10 / 25 / 50 episodes is the learning speed; `curve` is the mean SR over the 10 evaluation points (5-50).",
        "",
        "| task | target | base SR | SR@10 | SR@25 | SR@50 | curve | gain (per seed) | kept / dropped (mean) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    summary: dict[str, dict] = {}
    for (task, target), ms in cells.items():
        row = {f"sr_{e}": mean(sr_at(m, e) for m in ms) for e in POINTS}
        row["curve"] = mean(mean(e["success_rate"] for e in m["evaluations"][1:]) for m in ms)
        row["gain"] = mean(m["gain"] for m in ms)
        row["base_sr"] = mean(m["base_sr"] for m in ms)
        summary.setdefault(target, {})[task] = row
        per_seed = " ".join(f"{m['gain']:+.2f}" for m in ms)
        kept = mean(m["totals"]["kept"] for m in ms)
        dropped = mean(m["totals"]["dropped"] for m in ms)
        lines.append(
            f"| {task} | {target} | {row['base_sr']:.2f} | {row['sr_10']:.2f} | {row['sr_25']:.2f} | {row['sr_50']:.2f} | {row['curve']:.2f} | "
            f"**{row['gain']:+.2f}** ({per_seed}) | {kept:.0f} / {dropped:.0f} |"
        )
    lines += ["", "| target | mean SR@10 | mean SR@25 | mean SR@50 | mean curve | mean gain |", "|---|---|---|---|---|---|"]
    for target, per_task in summary.items():
        lines.append(
            f"| {target} | " + " | ".join(f"{mean(r[k] for r in per_task.values()):.2f}" for k in ("sr_10", "sr_25", "sr_50", "curve", "gain")) + " |"
        )
    payload = {
        "args": vars(args), "targets": TARGETS, "summary": summary,
        "cells": [{"task": t, "target": k, "runs": [{x: m[x] for x in ("seed", "base_sr", "adapted_sr", "gain", "evaluations", "totals", "wall_time_s")} for m in ms]} for (t, k), ms in cells.items()],
    }
    write("noise_targets", payload, "\n".join(lines))


if __name__ == "__main__":
    main()
