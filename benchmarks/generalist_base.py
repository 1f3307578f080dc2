"""The generalist base's own success rate on each task of its task set.

    python benchmarks/generalist_base.py                       # mt17, 3 base seeds x 17 tasks x 25 episodes
    python benchmarks/generalist_base.py --seeds 0 --episodes 15 --eval-seed 50000 --tag tune   # demo-count tuning
    python benchmarks/generalist_base.py --family ddim         # the same task set and demos, a DDIM base

One base per seed (``PretrainConfig(tasks="mt17", seed=s, family=...)``, cached like every base); a cell per
(seed, task): the base with N(0, I) noise on the task's env (its one-hot appended), on the main job's fixed
evaluation initial states (``--eval-seed``). The demo counts were tuned on evaluation seed 50000, not on the
reported one. A family other than flow matching writes ``generalist_base_<family>.{md,json}``.
"""
from __future__ import annotations

import dataclasses
import statistics
import time
from pathlib import Path

import harness

from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.policies import FAMILIES

BARS = "bars: >= 8 of 12 adaptation tasks in [0.15, 0.85], hammer in [0.2, 0.6], held-out mean >= 0.85"


def summary(rows: dict) -> dict:
    adapt = [t for t, r in rows.items() if r["role"] == "adapt"]
    held = [r["sr"] for r in rows.values() if r["role"] == "held_out"]
    return {"adapt_in_band": sum(0.15 <= rows[t]["sr"] <= 0.85 for t in adapt), "adapt_tasks": len(adapt),
            "hammer_sr": rows.get("hammer-v3", {}).get("sr", float("nan")), "held_out_mean": statistics.mean(held) if held else float("nan")}


def table(d: dict) -> str:
    a, b, rows = d["args"], d["base"], d["tasks"]
    s = summary(rows)
    lines = [
        f"Generalist base `{a['tasks']}`: {a.get('family', 'flow_matching').replace('_', ' ')}, width {b['hidden']}, depth {b['depth']}, {b['train_steps']} gradient steps, "
        f"observation + {len(rows)}-d task one-hot, tasks sampled equally; `demos`: the task's scripted demos, their actions perturbed by "
        f"Gaussian noise of std {b['action_noise']}; {a['episodes']} evaluation episodes per task (initial-state seeds {a['eval_seed']}..{a['eval_seed'] + a['episodes'] - 1}), "
        f"base seeds {a['seeds']}; pretraining {', '.join(f'{k}: {v:.0f} s' for k, v in d['pretrain_s'].items())} (0 s: read from the cache).",
        "",
        "| task | role | demos | SR (mean) | per seed |",
        "|---|---|---|---|---|",
        *(f"| {t} | {r['role']} | {r['demos']} | {r['sr']:.2f} | {' '.join(f'{v:.2f}' for v in r['per_seed'])} |" for t, r in rows.items()),
    ]
    outside = ", ".join(f"{t} {r['sr']:.2f}" for t, r in rows.items() if r["role"] == "adapt" and not 0.15 <= r["sr"] <= 0.85)
    ok = lambda c: "met" if c else "**not met**"  # noqa: E731
    lines += ["", f"Adaptation tasks in [0.15, 0.85]: {s['adapt_in_band']} of {s['adapt_tasks']} ({ok(s['adapt_in_band'] >= 8)}; outside: {outside or 'none'}). "
              f"Hammer {s['hammer_sr']:.2f} ({ok(0.2 <= s['hammer_sr'] <= 0.6)}). Held-out mean {s['held_out_mean']:.2f} ({ok(s['held_out_mean'] >= 0.85)}). {BARS}."]
    if len(a["seeds"]) < 3 and not a["tag"]:
        lines.append(f"\n{harness.coverage(len(a['seeds']), 3, 'base seeds')} ({a['seeds']}); the others did not finish (their cells resume).")
    return "\n".join(lines)


def main() -> None:
    from fdtorchrl.generalist import evaluate_tasks
    from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

    p = harness.parser(__doc__, "generalist-base")
    p.add_argument("--tasks", default="mt17")
    p.add_argument("--family", default="flow_matching", choices=sorted(FAMILIES))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--eval-seed", type=int, default=ExperimentConfig.eval_seed)
    p.add_argument("--tag", default="")
    args = harness.parse(p, smoke={"tasks": "hammer-v3:1,dial-turn-v3:1", "seeds": [0], "episodes": 2, "tag": "smoke"})
    base_cfg = PretrainConfig(tasks=args.tasks, family=args.family)
    family = "" if args.family == "flow_matching" else f"{args.family}-"  # the digest leaves the family out; flow matching's cells keep their names
    ts = base_cfg.task_set
    per_seed: dict[str, list[float]] = {t: [] for t in ts.tasks}
    pretrain_s = {}
    for seed in args.seeds:
        base = PretrainConfig(tasks=args.tasks, seed=seed, family=args.family)
        cfg = ExperimentConfig(task=ts.tasks[0], base=dataclasses.replace(base, train_steps=20) if args.smoke else base, eval_episodes=args.episodes, eval_seed=args.eval_seed, progress=False)
        t0 = time.perf_counter()
        policy = load_or_pretrain(cfg.base, progress=False, cache_dir="runs/smoke/cache" if args.smoke else None)
        pretrain_s[seed] = time.perf_counter() - t0
        for task in ts.tasks:
            path = Path(args.runs) / f"{ts.name}-{family}{cfg.base.digest()}-e{args.episodes}-es{args.eval_seed}" / f"{task}.json"
            successes = harness.cell(path, lambda: {"task": task, "seed": seed, "successes": evaluate_tasks(cfg, policy, [task])[task]})["successes"]  # noqa: B023
            per_seed[task].append(sum(successes) / len(successes))
            print(f"seed {seed} {task}: {per_seed[task][-1]:.2f}", flush=True)
    rows = {t: {"role": ts.role(t), "demos": ts.demos[t], "sr": statistics.mean(v), "per_seed": v} for t, v in per_seed.items() if v}
    name = "generalist_base" + (f"_{args.family}" if family else "") + (f"_{args.tag}" if args.tag else "")
    harness.write(name, {"args": vars(args), "base": {**base_cfg.__dict__, "train_steps": base_cfg.steps}, "summary": summary(rows), "tasks": rows, "pretrain_s": pretrain_s})


if __name__ == "__main__":
    main()
