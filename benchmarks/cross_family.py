"""FlowDAgger across base-policy families: a flow-matching head and a world-action model (paper Table 2 in miniature).

    python benchmarks/cross_family.py                       # 4 tasks x 2 families x 3 seeds, 50 episodes each
    python benchmarks/cross_family.py --families wam        # one family's cells (e.g. one process per family)
    python benchmarks/cross_family.py --quick               # 1 task, 1 seed, 10 episodes

Per (task, family, seed): the family's base pretrained from the task's shared demos
(:func:`_common.task_base`, with ``family`` set), then one FlowDAgger run of 50
episodes with the scripted expert under the disagreement gate, 25 fixed evaluation
rollouts. The flow-matching head uses the default per-step fixed point and the full
noise head; the world-action model uses the joint inversion (terminal Adam solve at
sigma_min, fixed point before it) and the PCA head (k = 64 of its 128 noise dimensions,
fit on the first 256 inverted targets), as in the paper's Cosmos-Policy runs.
Finished cells are read back. Writes benchmarks/results/cross_family[_quick].{md,json}.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
from pathlib import Path

from _common import quiet, run_cell, task_base, write
from fdtorchrl.experiment import ExperimentConfig

TASKS = ["assembly-v3", "hammer-v3", "dial-turn-v3", "lever-pull-v3"]
#: family -> FlowDAgger overrides
FAMILY_ALGO = {"flow_matching": {}, "wam": {"inverter": "joint", "head": "pca", "pca_k": 64, "pca_warmup": 256}}


def cell_config(task: str, family: str, seed: int, *, episodes: int, eval_episodes: int, eval_every: int, runs: str) -> ExperimentConfig:
    return ExperimentConfig(
        task=task, algorithm="flowdagger", algo=FAMILY_ALGO[family], seed=seed, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes,
        base=dataclasses.replace(task_base(task), family=family), progress=False,
        run_dir=str(Path(runs) / f"{task}-{family}-flowdagger-e{episodes}-n{eval_episodes}-s{seed}"),
    )


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--families", nargs="+", default=list(FAMILY_ALGO), choices=list(FAMILY_ALGO))
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--runs", default="runs/benchmark-cross-family")
    args = p.parse_args()
    tasks = args.tasks or (TASKS[:1] if args.quick else TASKS)
    seeds = args.seeds or ([0] if args.quick else [0, 1, 2])
    episodes, eval_episodes, eval_every = (10, 10, 5) if args.quick else (50, 25, 10)
    quiet()
    cells: dict[tuple[str, str], list[dict]] = {}
    total, n = len(tasks) * len(args.families) * len(seeds), 0
    for task in tasks:
        for seed in seeds:
            for family in args.families:
                n += 1
                cfg = cell_config(task, family, seed, episodes=episodes, eval_episodes=eval_episodes, eval_every=eval_every, runs=args.runs)
                cells.setdefault((task, family), []).append(run_cell(cfg, log_line=f"[{n}/{total}] {task} {family} seed {seed}: "))
    mean = statistics.mean
    head = " | ".join(f"{f} base | {f} FlowDAgger | Δ" for f in args.families)
    lines = [
        f"FlowDAgger on each family's frozen base, {episodes} adaptation episodes, seeds {seeds}, {eval_episodes} fixed evaluation rollouts; "
        "success rate, mean over seeds (per-seed values in the JSON).",
        "",
        f"| task | {head} |",
        "|---|" + "---|---|---|" * len(args.families),
    ]
    summary = {f: {"base": [], "adapted": []} for f in args.families}
    for task in tasks:
        row = []
        for f in args.families:
            b, a = mean(m["base_sr"] for m in cells[(task, f)]), mean(m["adapted_sr"] for m in cells[(task, f)])
            summary[f]["base"].append(b)
            summary[f]["adapted"].append(a)
            row.append(f"{b:.2f} | {a:.2f} | {a - b:+.2f}")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    lines.append("| **mean** | " + " | ".join(f"{mean(s['base']):.2f} | {mean(s['adapted']):.2f} | **{mean(s['adapted']) - mean(s['base']):+.2f}**" for s in summary.values()) + " |")
    lines += ["", "| family | corrections kept / dropped (sum) | optimiser steps per run | wall time per run (s, mean) |", "|---|---|---|---|"]
    for f in args.families:
        runs = [m for t in tasks for m in cells[(t, f)]]
        lines.append(
            f"| {f} | {sum(m['totals']['kept'] for m in runs)} / {sum(m['totals']['dropped'] for m in runs)} | "
            f"{mean(m['totals']['updates'] for m in runs):.0f} | {mean(m['wall_time_s'] for m in runs):.0f} |"
        )
    if "wam" in summary:
        gain = mean(summary["wam"]["adapted"]) - mean(summary["wam"]["base"])
        lines += ["", f"Issue bar (FlowDAgger improves the world-action base on the mean of the tasks): **{'met' if gain > 0 else 'not met'}** ({gain:+.2f})."]
    write("cross_family_quick" if args.quick else "cross_family", {"cells": {f"{t}|{f}": v for (t, f), v in cells.items()}}, "\n".join(lines))


if __name__ == "__main__":
    main()
