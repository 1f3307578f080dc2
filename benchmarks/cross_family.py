"""FlowDAgger across base-policy families: a flow-matching head and a world-action model (paper Table 2 in miniature).

    python benchmarks/cross_family.py                       # 4 tasks x 2 families x 3 seeds, 50 episodes each
    python benchmarks/cross_family.py --families wam        # one family's cells (e.g. one process per family)
    python benchmarks/cross_family.py --quick               # 1 task, 1 seed, 10 episodes

A cell per (task, family, seed): the family's base pretrained from the task's shared demos, then one FlowDAgger
session of 50 episodes (scripted expert, disagreement gate, 25 fixed evaluation rollouts). The flow-matching
head uses the per-step fixed point and the full noise head; the world-action model the joint inversion
(terminal Adam solve at sigma_min, fixed point before it) and the PCA head (k = 64 of its 128 noise dimensions,
fit on the first 256 inverted targets), as in the paper's Cosmos-Policy runs. Writes
results/cross_family[_quick].{md,json}.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from statistics import mean

import harness

from fdtorchrl.experiment import ExperimentConfig

TASKS = ["assembly-v3", "hammer-v3", "dial-turn-v3", "lever-pull-v3"]
FAMILY_ALGO = {"flow_matching": {}, "wam": {"inverter": "joint", "head": "pca", "pca_k": 64, "pca_warmup": 256}}  # family -> FlowDAgger overrides


def table(d: dict) -> str:
    cells = {tuple(k.split("|")): v for k, v in d["cells"].items()}
    tasks, families = list(dict.fromkeys(t for t, _ in cells)), list(dict.fromkeys(f for _, f in cells))
    s = next(iter(cells.values()))[0]["settings"]
    lines = [
        f"FlowDAgger on each family's frozen base, {s['episodes']} adaptation episodes, seeds {[m['seed'] for m in next(iter(cells.values()))]}, {s['eval_episodes']} fixed evaluation rollouts; "
        "success rate, mean over seeds (per-seed values in the JSON).",
        "",
        "| task | " + " | ".join(f"{f} base | {f} FlowDAgger | Δ" for f in families) + " |",
        "|---|" + "---|---|---|" * len(families),
    ]
    summary = {f: {"base": [], "adapted": []} for f in families}
    for task in tasks:
        row = []
        for f in families:
            b, a = mean(m["base_sr"] for m in cells[(task, f)]), mean(m["adapted_sr"] for m in cells[(task, f)])
            summary[f]["base"].append(b)
            summary[f]["adapted"].append(a)
            row.append(f"{b:.2f} | {a:.2f} | {a - b:+.2f}")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    lines.append("| **mean** | " + " | ".join(f"{mean(s['base']):.2f} | {mean(s['adapted']):.2f} | **{mean(s['adapted']) - mean(s['base']):+.2f}**" for s in summary.values()) + " |")
    lines += ["", "| family | corrections kept / dropped (sum) | optimiser steps per run | wall time per run (s, mean) |", "|---|---|---|---|"]
    for f in families:
        runs = [m for t in tasks for m in cells[(t, f)]]
        lines.append(f"| {f} | {sum(m['totals']['kept'] for m in runs)} / {sum(m['totals']['dropped'] for m in runs)} | "
                     f"{mean(m['totals']['updates'] for m in runs):.0f} | {mean(m['wall_time_s'] for m in runs):.0f} |")
    if "wam" in summary:
        gain = mean(summary["wam"]["adapted"]) - mean(summary["wam"]["base"])
        lines += ["", f"Bar (FlowDAgger improves the world-action base on the mean of the tasks): **{'met' if gain > 0 else 'not met'}** ({gain:+.2f})."]
    return "\n".join(lines)


def main() -> None:
    p = harness.parser(__doc__, "cross-family")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--families", nargs="+", default=list(FAMILY_ALGO), choices=list(FAMILY_ALGO))
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--quick", action="store_true")
    args = harness.parse(p, smoke={"quick": True})
    tasks, seeds = args.tasks or (TASKS[:1] if args.quick else TASKS), args.seeds or ([0] if args.quick else [0, 1, 2])
    episodes, eval_episodes, eval_every = (10, 10, 5) if args.quick else (50, 25, 10)
    grid = [((task, family, seed), ExperimentConfig(
        task=task, algorithm="flowdagger", algo=FAMILY_ALGO[family], seed=seed, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes,
        base=dataclasses.replace(harness.task_base(task), family=family), progress=False,
        run_dir=str(Path(args.runs) / f"{task}-{family}-flowdagger-e{episodes}-n{eval_episodes}-s{seed}")))
        for task in tasks for seed in seeds for family in args.families]
    cells, _ = harness.sessions(grid)
    harness.write("cross_family_quick" if args.quick else "cross_family", {"cells": {f"{t}|{f}": v for (t, f), v in cells.items()}})


if __name__ == "__main__":
    main()
