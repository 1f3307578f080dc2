"""FlowDAgger vs DSRL on robosuite Lift, both adapting the same frozen DDIM base (paper appendix B.4, Fig. 6).

    python benchmarks/lift_ddim.py                          # seeds 0-2, flowdagger and dsrl, 50 episodes, 15 rollouts every 5
    python benchmarks/lift_ddim.py --seeds 0 --methods flowdagger_drop3
    python benchmarks/lift_ddim.py --quick                  # 10 episodes, seed 0, to check the pipeline

Each seed has its own DDIM base (epsilon-prediction, eta = 0, the base of
:func:`fdtorchrl.experiment.lift_config`, pretrained from noisy scripted-expert demos
of Lift), shared by every method of that seed, with the same 50-episode budget and
the same fixed evaluation episodes. ``flowdagger`` is the Lift recipe's default
(``lift_config(algorithm="flowdagger")``: the typical target, see benchmarks/README.md);
``flowdagger_drop3`` is the library's flow-matching default it replaced (per-step FP
M = 5, atypical targets dropped); DSRL runs SAC in the base's noise space on Lift's
sparse success reward. Every (method, seed) cell is resumable. Writes
benchmarks/results/lift_ddim.{md,json,png}.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from statistics import mean

from _common import RESULTS, cell_threads, finished_run, quiet, run_cell, write
from fdtorchrl.experiment import ExperimentConfig, lift_config

#: columns: name -> (algorithm, overrides of lift_config's algo settings)
METHODS = {
    "flowdagger": ("flowdagger", None),  # the recipe's default
    "dsrl": ("dsrl", None),
    "flowdagger_drop3": ("flowdagger", {"inverter": "fixed_point", "max_recon_error": 1e-2, "max_noise_sq_norm": 3.0}),
}


def cell_config(method: str, *, episodes: int, eval_every: int, eval_episodes: int, seed: int, runs: str) -> ExperimentConfig:
    algorithm, algo = METHODS[method]
    extra = {} if algo is None else {"algo": algo}
    return lift_config(
        algorithm=algorithm, seed=seed, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes,
        progress=False, logger="", run_dir=str(Path(runs) / f"Lift-ddim-{method}-e{episodes}-n{eval_episodes}-s{seed}"), **extra,
    )


def plot(curves: dict[str, list[list[dict]]], path: Path, eval_episodes: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    for method, runs in curves.items():
        xs = [e["episode"] for e in runs[0]]
        ax.plot(xs, [mean(r[i]["success_rate"] for r in runs) for i in range(len(xs))], marker="o", ms=3, label=f"{method} ({len(runs)} seeds)")
    ax.set_xlabel("adaptation episodes (0: frozen DDIM base)")
    ax.set_ylabel(f"success rate ({eval_episodes} rollouts), mean over seeds")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("robosuite Lift, DDIM base", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def keep_committed(results: dict[str, dict], methods: list[str], seeds: list[int]) -> list[int]:
    """Add the committed ``lift_ddim.json`` runs of ``methods`` whose seed is not in ``seeds``; returns those seeds."""
    path = RESULTS / "lift_ddim.json"
    committed = json.loads(path.read_text())["results"] if path.is_file() else {}
    kept = set()
    for method in methods:
        old = [x for x in committed.get(method, {}).get("runs", []) if x["seed"] not in seeds]
        if old:
            runs = results.setdefault(method, {"runs": []})["runs"]
            runs[:] = sorted(old + runs, key=lambda x: x["seed"])
            kept.update(x["seed"] for x in old)
    return sorted(kept)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="10 episodes, 10 evaluation rollouts, seed 0")
    p.add_argument("--methods", nargs="+", default=["flowdagger", "dsrl"], choices=list(METHODS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--runs", default="runs/benchmark-lift")
    p.add_argument("--finished-only", action="store_true", help="tabulate the finished cells, run none (a partial table)")
    p.add_argument("--keep-committed", action="store_true", help="also tabulate the committed json's runs of the seeds not run here (a machine without their run dirs)")
    args = p.parse_args()
    episodes, eval_every, eval_episodes = (10, 5, 10) if args.quick else (50, 5, 15)
    seeds = [0] if args.quick else args.seeds
    quiet()
    results: dict[str, dict] = {}
    missing: list[str] = []
    cells: list[dict] = []
    for seed in seeds:
        for method in args.methods:
            cfg = cell_config(method, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes, seed=seed, runs=args.runs)
            m = finished_run(cfg) if args.finished_only else run_cell(cfg, log_line=f"Lift {method} seed {seed}: ")
            if m is None:
                missing.append(f"{method} seed {seed}")
                continue
            cells.append(m)
            results.setdefault(method, {"runs": []})["runs"].append(
                {k: m[k] for k in ("seed", "base_sr", "adapted_sr", "gain", "evaluations", "totals", "wall_time_s", "algo_config")}
            )
    kept_seeds = keep_committed(results, list(METHODS), seeds) if args.keep_committed and not args.quick else []
    for r in results.values():
        r["gain_mean"] = mean(x["gain"] for x in r["runs"])
        r["curve_mean"] = mean(mean(e["success_rate"] for e in x["evaluations"][1:]) for x in r["runs"])
    lift = lift_config()
    points = [e["episode"] for e in next(iter(results.values()))["runs"][0]["evaluations"][1:]]
    lines = [
        f"robosuite Lift (Panda, OSC position control, {lift.max_episode_steps}-step episodes). Every method adapts the same frozen DDIM base per seed "
        f"({lift.base.num_demos} demos at action noise {lift.base.action_noise}, K={lift.base.num_steps}, eta=0, base seed = seed) from {episodes} episodes; "
        f"seeds {sorted({x['seed'] for r in results.values() for x in r['runs']})}; {eval_episodes} fixed evaluation rollouts per point; FlowDAgger's expert takes over at an action gap of {lift.disagreement_threshold}. "
        "`flowdagger` is `lift_config(algorithm=\"flowdagger\")`'s default (the typical target)"
        + ("; `flowdagger_drop3` the settings it replaced." if "flowdagger_drop3" in results else "."),
        "",
        "| method | seed | base SR | " + " | ".join(f"SR after {e}" for e in points) + " | gain | corrected episodes / steps | kept / dropped | wall time |",
        "|---|---|---|" + "---|" * len(points) + "---|---|---|---|",
    ]
    for method, r in results.items():
        for x in r["runs"]:
            t = x["totals"]
            lines.append(
                f"| {method} | {x['seed']} | {x['base_sr']:.2f} | " + " | ".join(f"{e['success_rate']:.2f}" for e in x["evaluations"][1:])
                + f" | **{x['gain']:+.2f}** | {t['intervened_episodes']} / {t['intervened_steps']} | {t['kept']} / {t['dropped']} | {x['wall_time_s']:.0f} s |"
            )
    lines += ["", "| method | seeds | mean base SR | mean adapted SR | mean gain | mean SR over the points 5-50 |", "|---|---|---|---|---|---|"]
    for method, r in results.items():
        lines.append(
            f"| {method} | {len(r['runs'])} | {mean(x['base_sr'] for x in r['runs']):.2f} | {mean(x['adapted_sr'] for x in r['runs']):.2f} | "
            f"**{r['gain_mean']:+.2f}** | {r['curve_mean']:.2f} |"
        )
    fd = results.get("flowdagger")
    if fd is not None:
        verdict = "met" if fd["gain_mean"] >= 0.2 else "not met"
        lines += ["", f"Issue bar (FlowDAgger's mean gain over the frozen DDIM base >= +0.20 within {episodes} episodes, {len(fd['runs'])} seeds): **{verdict}** ({fd['gain_mean']:+.2f})."]
    if kept_seeds:
        lines += ["", f"Seeds {kept_seeds}: the committed cells, kept as they were (run before this table's other cells, with the library of their date; "
                  "their run directories were not on the machine that ran the rest)."]
    if missing:
        lines += ["", f"**Partial table**: not finished when it was written: {', '.join(missing)}."]
    name = "lift_ddim_quick" if args.quick else "lift_ddim"
    plot({k: [x["evaluations"] for x in r["runs"]] for k, r in results.items()}, RESULTS / f"{name}.png", eval_episodes)
    write(name, {"results": results}, "\n".join(lines), threads=cell_threads(cells))


if __name__ == "__main__":
    main()
