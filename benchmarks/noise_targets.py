"""Which noise target makes FlowDAgger learn fastest, on tasks the default filter was not chosen on.

    python benchmarks/noise_targets.py                                   # 2 tasks x 4 targets x seeds 0-2
    python benchmarks/noise_targets.py --seeds 0 --tasks soccer-v3       # one cell row

A cell per (task, target, seed): one main-job session (50 episodes, 25 evaluation episodes, an evaluation
every 5 for the learning curve) with only the target settings changed, on MetaWorld tasks that neither
``inversion_downstream`` (assembly, hammer) nor ``method_comparison`` (its six tasks) uses; 20-demo bases.

* ``drop3``: per-step FP M = 5, drop ``||w*||^2/d > 3`` and action MSE > 1e-2;
* ``no_filter``: the same without the typicality filter (the library's default);
* ``project3``: targets above 3 scaled back onto ``||w||^2/d = 3``, every one kept;
* ``typical``: ``newton_typical`` (Newton per step, then where ``||w*||^2/d > 3`` the least
  reconstruction error with ``||w||^2/d <= 3`` exactly), every one kept.

Writes results/noise_targets.{md,json}.
"""
from __future__ import annotations

from pathlib import Path
from statistics import mean

import harness

from fdtorchrl.experiment import ExperimentConfig

TASKS = ["soccer-v3", "pick-place-v3"]
TARGETS = {
    "drop3": {"max_noise_sq_norm": 3.0},
    "no_filter": {"max_noise_sq_norm": None},
    "project3": {"project_noise_sq_norm": 3.0, "max_noise_sq_norm": None, "max_recon_error": None},
    "typical": {"inverter": "newton_typical", "max_recon_error": None},
}
POINTS = (10, 25, 50)


def summary(cells: list[dict]) -> dict[str, dict]:
    """target -> task -> SR at each of ``POINTS``, the curve's mean (points 5-50), gain and base SR, means over seeds."""
    out: dict[str, dict] = {}
    for c in cells:
        ms = c["runs"]
        row = {f"sr_{p}": mean(next((e["success_rate"] for e in m["evaluations"] if e["episode"] == p), float("nan")) for m in ms) for p in POINTS}
        row |= {"curve": mean(mean(e["success_rate"] for e in m["evaluations"][1:]) for m in ms), "gain": mean(m["gain"] for m in ms), "base_sr": mean(m["base_sr"] for m in ms)}
        out.setdefault(c["target"], {})[c["task"]] = row
    return out


def table(d: dict) -> str:
    a, s = d["args"], summary(d["cells"])
    lines = [
        f"FlowDAgger with each noise target: main-job settings (50 episodes, 25 fixed evaluation episodes, an evaluation every 5), "
        f"seeds {a['seeds']}, tasks the default filter was not chosen on ({', '.join(a['tasks'])}; 20-demo flow-matching bases). "
        "SR after 10 / 25 / 50 episodes is the learning speed; `curve` is the mean SR over the 10 evaluation points (5-50).",
        "",
        "| task | target | base SR | SR@10 | SR@25 | SR@50 | curve | gain (per seed) | kept / dropped (mean) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in d["cells"]:
        r, ms = s[c["target"]][c["task"]], c["runs"]
        per_seed = " ".join(f"{m['gain']:+.2f}" for m in ms)
        lines.append(f"| {c['task']} | {c['target']} | {r['base_sr']:.2f} | {r['sr_10']:.2f} | {r['sr_25']:.2f} | {r['sr_50']:.2f} | {r['curve']:.2f} | "
                     f"**{r['gain']:+.2f}** ({per_seed}) | {mean(m['totals']['kept'] for m in ms):.0f} / {mean(m['totals']['dropped'] for m in ms):.0f} |")
    lines += ["", "| target | mean SR@10 | mean SR@25 | mean SR@50 | mean curve | mean gain |", "|---|---|---|---|---|---|"]
    for target, per_task in s.items():
        lines.append(f"| {target} | " + " | ".join(f"{mean(r[k] for r in per_task.values()):.2f}" for k in ("sr_10", "sr_25", "sr_50", "curve", "gain")) + " |")
    return "\n".join(lines)


def main() -> None:
    p = harness.parser(__doc__, "noise-targets")
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--targets", nargs="+", default=list(TARGETS), choices=list(TARGETS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = harness.parse(p, smoke={"tasks": TASKS[:1], "targets": ["no_filter"], "seeds": [0]})
    grid = [((task, target, seed), ExperimentConfig(task=task, seed=seed, episodes=50, eval_every=5, algo=TARGETS[target], base=harness.task_base(task), progress=False,
                                                   logger="", run_dir=str(Path(args.runs) / f"{task}-{target}-s{seed}")))
            for seed in args.seeds for task in args.tasks for target in args.targets]
    runs, _ = harness.sessions(grid)
    cells = [{"task": t, "target": k, "runs": [harness.kept(m) for m in ms]} for (t, k), ms in runs.items()]
    harness.write("noise_targets", {"args": vars(args), "targets": TARGETS, "summary": summary(cells), "cells": cells})


if __name__ == "__main__":
    main()
