"""FlowDAgger's gain over the frozen base with the main job's defaults, over several pipeline seeds.

    python benchmarks/adaptation_gain.py                 # 3 seeds, main-job defaults (assembly-v3, 50 episodes)
    python benchmarks/adaptation_gain.py --tag ema -- --algo.ema_decay 0.99   # main-job overrides after --

A cell per seed: the whole pipeline (base pretrained with that seed, 50 adaptation episodes, the same
fixed evaluation episodes for every seed). Writes results/adaptation_gain[_<tag>].{md,json}.
"""
from __future__ import annotations

import statistics
from pathlib import Path

import harness

from fdtorchrl.cli import apply_overrides
from fdtorchrl.experiment import ExperimentConfig


def table(d: dict) -> str:
    a, runs = d["args"], d["runs"]
    s = runs[0]["settings"]
    lines = [
        f"FlowDAgger on `{a['task']}`, main-job defaults" + (f" with `{' '.join(a['overrides'])}`" if a["overrides"] else "") + f", {a['episodes']} adaptation episodes, "
        f"{s['eval_episodes']} fixed evaluation episodes (initial-state seeds {s['eval_seed']}..{s['eval_seed'] + s['eval_episodes'] - 1}); "
        f"each seed pretrains its own base; runs used torch_threads={s['torch_threads']}.",
        "",
        "| seed | base SR | adapted SR | gain | SR at each evaluation | intervened episodes / steps | chunks kept / dropped | wall time (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in runs:
        t = m["totals"]
        curve = " ".join(f"{e['success_rate']:.2f}" for e in m["evaluations"])
        lines.append(f"| {m['seed']} | {m['base_sr']:.2f} | {m['adapted_sr']:.2f} | {m['gain']:+.2f} | {curve} | {t['intervened_episodes']} / {t['intervened_steps']} | {t['kept']} / {t['dropped']} | {m['wall_time_s']:.0f} |")
    mean = lambda k: statistics.mean(m[k] for m in runs)  # noqa: E731
    lines.append(f"| **mean** | {mean('base_sr'):.2f} | {mean('adapted_sr'):.2f} | **{mean('gain'):+.2f}** | | | | {mean('wall_time_s'):.0f} |")
    return "\n".join(lines)


def main() -> None:
    p = harness.parser(__doc__, "adaptation-gain")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--task", default="assembly-v3")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--tag", default="")
    p.add_argument("overrides", nargs="*", help="main-job overrides, e.g. --algo.lr 3e-4 (after --)")
    args = harness.parse(p, smoke={"seeds": [0]})
    runs = []
    for seed in args.seeds:
        run_dir = Path(args.runs) / f"{args.task}-e{args.episodes}-s{seed}{'-' + args.tag if args.tag else ''}"
        cfg = apply_overrides(ExperimentConfig(task=args.task, seed=seed, episodes=args.episodes, run_dir=str(run_dir), progress=False), args.overrides)
        m = harness.session(cfg, log_line=f"seed {seed}: ")
        runs.append({**harness.kept(m), "settings": {**m["settings"], "run_dir": cfg.run_dir}})  # as given (a run read back keeps the path it ran at)
    harness.write("adaptation_gain" + (f"_{args.tag}" if args.tag else ""), {"args": vars(args), "runs": runs})


if __name__ == "__main__":
    main()
