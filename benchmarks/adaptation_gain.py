"""FlowDAgger's gain over the frozen base with the main job's defaults, over several pipeline seeds.

    python benchmarks/adaptation_gain.py                 # 3 seeds, main-job defaults (assembly-v3, 50 episodes)
    python benchmarks/adaptation_gain.py --seeds 0 --episodes 10 --tag quick
    python benchmarks/adaptation_gain.py --tag ema -- --algo.ema_decay 0.99   # main-job overrides after --

Each seed runs the whole pipeline (base pretraining with that seed, base
evaluation, 50 adaptation episodes, evaluation) and every seed is evaluated on
the same fixed evaluation initial states. Prints one row per seed and the
mean, and writes benchmarks/results/adaptation_gain[_<tag>].{md,json}.
A finished seed is read back from its run directory when it ran with the same
settings, so an interrupted benchmark resumes where it stopped.
"""
from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from _common import quiet, run_cell, write
from fdtorchrl.cli import apply_overrides
from fdtorchrl.experiment import ExperimentConfig


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--task", default="assembly-v3")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--tag", default="")
    p.add_argument("--runs", default="runs/benchmark-adaptation-gain")
    p.add_argument("overrides", nargs="*", help="main-job overrides, e.g. --algo.lr 3e-4 (after --)")
    args = p.parse_args()
    quiet()
    results = []
    for seed in args.seeds:
        run_dir = Path(args.runs) / f"{args.task}-e{args.episodes}-s{seed}{'-' + args.tag if args.tag else ''}"
        cfg = ExperimentConfig(task=args.task, seed=seed, episodes=args.episodes, run_dir=str(run_dir), progress=False)
        m = run_cell(apply_overrides(cfg, args.overrides), log_line=f"seed {seed}: ")
        results.append({**m, "settings": {**m["settings"], "run_dir": cfg.run_dir}})  # as given (a run read back keeps the path it ran at)

    lines = [
        f"FlowDAgger on `{args.task}`, main-job defaults" + (f" with `{' '.join(args.overrides)}`" if args.overrides else "") + f", {args.episodes} adaptation episodes, "
        f"{results[0]['settings']['eval_episodes']} fixed evaluation episodes (initial-state seeds {results[0]['eval_initial_state_seeds'][0]}..{results[0]['eval_initial_state_seeds'][-1]}); "
        f"each seed pretrains its own base; runs used torch_threads={results[0]['settings']['torch_threads']}.",
        "",
        "| seed | base SR | adapted SR | gain | SR at each evaluation | intervened episodes / steps | chunks kept / dropped | wall time (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in results:
        t = m["totals"]
        curve = " ".join(f"{e['success_rate']:.2f}" for e in m["evaluations"])
        lines.append(
            f"| {m['seed']} | {m['base_sr']:.2f} | {m['adapted_sr']:.2f} | {m['gain']:+.2f} | {curve} | {t['intervened_episodes']} / {t['intervened_steps']} | {t['kept']} / {t['dropped']} | {m['wall_time_s']:.0f} |"
        )
    mean = lambda k: statistics.mean(m[k] for m in results)  # noqa: E731
    lines.append(f"| **mean** | {mean('base_sr'):.2f} | {mean('adapted_sr'):.2f} | **{mean('gain'):+.2f}** | | | | {mean('wall_time_s'):.0f} |")
    name = "adaptation_gain" + (f"_{args.tag}" if args.tag else "")
    write(name, {"args": vars(args), "runs": [{k: m[k] for k in ("seed", "base_sr", "adapted_sr", "gain", "evaluations", "totals", "wall_time_s", "settings")} for m in results]}, "\n".join(lines))


if __name__ == "__main__":
    main()
