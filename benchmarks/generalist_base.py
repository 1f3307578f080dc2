"""The generalist base's own success rate on each task of its task set (issue 14, item 1).

    python benchmarks/generalist_base.py                       # mt17, 3 base seeds x 17 tasks x 25 episodes
    python benchmarks/generalist_base.py --seeds 0 --episodes 15 --eval-seed 50000 --tag tune   # demo-count tuning
    python benchmarks/generalist_base.py --family ddim         # the same task set and demos, a DDIM base

One base per seed (``PretrainConfig(tasks="mt17", seed=s, family=...)``, cached like every base), each
evaluated with N(0, I) noise on every task's env with the task's one-hot appended, on the
main job's fixed evaluation initial states (``--eval-seed``, default the main job's 10000).
The demo counts were tuned on evaluation seed 50000, not on the reported one. A finished
(seed, task) cell is a json file under ``--runs`` and is read back on a rerun. A family other
than flow matching writes ``generalist_base_<family>.{md,json}``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from _common import quiet, write
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.generalist import evaluate_tasks
from fdtorchrl.policies import FAMILIES
from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

BARS = "bars: >= 8 of 12 adaptation tasks in [0.15, 0.85], hammer in [0.2, 0.6], held-out mean >= 0.85"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", default="mt17")
    p.add_argument("--family", default="flow_matching", choices=sorted(FAMILIES))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--eval-seed", type=int, default=ExperimentConfig.eval_seed)
    p.add_argument("--tag", default="")
    p.add_argument("--runs", default="runs/benchmark-generalist-base")
    args = p.parse_args()
    quiet()
    torch.set_num_threads(1)
    base_cfg = PretrainConfig(tasks=args.tasks, family=args.family)
    family = "" if args.family == "flow_matching" else f"{args.family}-"  # the digest leaves the family out; flow matching's cells keep their names
    ts = base_cfg.task_set
    per_seed: dict[str, list[float]] = {t: [] for t in ts.tasks}
    pretrain_s = {}
    for seed in args.seeds:
        cfg = ExperimentConfig(task=ts.tasks[0], base=PretrainConfig(tasks=args.tasks, seed=seed, family=args.family), eval_episodes=args.episodes, eval_seed=args.eval_seed, progress=False)
        t0 = time.perf_counter()
        base = load_or_pretrain(cfg.base, progress=False)
        pretrain_s[seed] = time.perf_counter() - t0
        for task in ts.tasks:
            cell = Path(args.runs) / f"{ts.name}-{family}{cfg.base.digest()}-e{args.episodes}-es{args.eval_seed}" / f"{task}.json"
            if cell.is_file():
                successes = json.loads(cell.read_text())["successes"]
            else:
                successes = evaluate_tasks(cfg, base, [task])[task]
                cell.parent.mkdir(parents=True, exist_ok=True)
                cell.write_text(json.dumps({"task": task, "seed": seed, "successes": successes}))
            per_seed[task].append(sum(successes) / len(successes))
            print(f"seed {seed} {task}: {per_seed[task][-1]:.2f}", flush=True)

    rows = {t: {"role": ts.role(t), "demos": ts.demos[t], "sr": statistics.mean(v), "per_seed": v} for t, v in per_seed.items()}
    adapt = [t for t in ts.tasks if ts.role(t) == "adapt"]
    held = [t for t in ts.tasks if ts.role(t) == "held_out"]
    in_band = [t for t in adapt if 0.15 <= rows[t]["sr"] <= 0.85]
    held_mean = statistics.mean(rows[t]["sr"] for t in held) if held else float("nan")
    hammer = rows.get("hammer-v3", {}).get("sr", float("nan"))
    summary = {"adapt_in_band": len(in_band), "adapt_tasks": len(adapt), "hammer_sr": hammer, "held_out_mean": held_mean}
    lines = [
        f"Generalist base `{args.tasks}`: {args.family.replace('_', ' ')}, width {base_cfg.hidden}, depth {base_cfg.depth}, {base_cfg.steps} gradient steps, "
        f"observation + {len(ts.tasks)}-d task one-hot, tasks sampled equally; `demos`: the task's scripted demos, their actions perturbed by "
        f"Gaussian noise of std {base_cfg.action_noise}; "
        f"{args.episodes} evaluation episodes per task (initial-state seeds {args.eval_seed}..{args.eval_seed + args.episodes - 1}), "
        f"base seeds {args.seeds}; pretraining {', '.join(f'{s}: {v:.0f} s' for s, v in pretrain_s.items())} (0 s: read from the cache).",
        "",
        "| task | role | demos | SR (mean) | per seed |",
        "|---|---|---|---|---|",
    ]
    for t, r in rows.items():
        lines.append(f"| {t} | {r['role']} | {r['demos']} | {r['sr']:.2f} | {' '.join(f'{v:.2f}' for v in r['per_seed'])} |")
    outside = ", ".join(f"{t} {rows[t]['sr']:.2f}" for t in adapt if t not in in_band)
    ok = lambda c: "met" if c else "**not met**"  # noqa: E731
    lines += [
        "",
        f"Adaptation tasks in [0.15, 0.85]: {len(in_band)} of {len(adapt)} ({ok(len(in_band) >= 8)}; outside: "
        f"{outside or 'none'}). "
        f"Hammer {hammer:.2f} ({ok(0.2 <= hammer <= 0.6)}). Held-out mean {held_mean:.2f} ({ok(held_mean >= 0.85)}). {BARS}.",
    ]
    if len(args.seeds) < 3 and not args.tag:
        lines.append(f"\n**Coverage: {len(args.seeds)} of 3 base seeds** ({args.seeds}); the others did not finish before the deadline (their cells resume).")
    name = "generalist_base" + (f"_{args.family}" if family else "") + (f"_{args.tag}" if args.tag else "")
    write(name, {"args": vars(args), "base": {**base_cfg.__dict__, "train_steps": base_cfg.steps}, "summary": summary, "tasks": rows}, "\n".join(lines))


if __name__ == "__main__":
    main()
