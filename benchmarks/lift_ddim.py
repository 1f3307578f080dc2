"""FlowDAgger vs DSRL on robosuite Lift, both adapting the same frozen DDIM base (paper appendix B.4, Fig. 6).

    python benchmarks/lift_ddim.py                          # seeds 0-2, flowdagger and dsrl, 50 episodes, 15 rollouts every 5
    python benchmarks/lift_ddim.py --seeds 0 --methods flowdagger_drop3
    python benchmarks/lift_ddim.py --quick                  # 10 episodes, seed 0, to check the pipeline

A cell per (method, seed): each seed has its own DDIM base (the base of :func:`fdtorchrl.experiment.lift_config`,
pretrained from noisy scripted-expert demos of Lift), shared by every method of that seed, with the same 50-episode
budget and fixed evaluation episodes. ``flowdagger`` is the Lift recipe's default (the typical target);
``flowdagger_drop3`` the flow-matching default (per-step FP M = 5, atypical targets dropped); DSRL runs SAC in the
base's noise space on Lift's sparse success reward. ``--finished-only`` tabulates the finished cells (a partial
table), ``--keep-committed`` adds the committed json's runs of the seeds not run here (each with its ``origin``).
Writes results/lift_ddim[_quick].{md,json,png}.
"""
from __future__ import annotations

import json
from pathlib import Path
from statistics import mean

import harness
from fdtorchrl.experiment import lift_config

METHODS = {  # column -> (algorithm, overrides of lift_config's algo settings)
    "flowdagger": ("flowdagger", None),
    "dsrl": ("dsrl", None),
    "flowdagger_drop3": ("flowdagger", {"inverter": "fixed_point", "max_recon_error": 1e-2, "max_noise_sq_norm": 3.0}),
}


def table(d: dict) -> str:
    results, lift = d["results"], lift_config()
    first = next(iter(results.values()))["runs"][0]
    episodes, eval_episodes, points = first["evaluations"][-1]["episode"], harness.eval_episodes(first), [e["episode"] for e in first["evaluations"][1:]]
    lines = [
        f"robosuite Lift (Panda, OSC position control, {lift.max_episode_steps}-step episodes). Every method adapts the same frozen DDIM base per seed "
        f"({lift.base.num_demos} demos at action noise {lift.base.action_noise}, K={lift.base.num_steps}, eta=0, base seed = seed) from {episodes} episodes; "
        f"seeds {sorted({x['seed'] for r in results.values() for x in r['runs']})}; {eval_episodes} fixed evaluation rollouts per point; FlowDAgger's expert takes over at an action gap of {lift.disagreement_threshold}. "
        "`flowdagger` is `lift_config(algorithm=\"flowdagger\")`'s default (the typical target)" + ("; `flowdagger_drop3` the settings it replaced." if "flowdagger_drop3" in results else "."),
        "",
        "| method | seed | base SR | " + " | ".join(f"SR after {e}" for e in points) + " | gain | corrected episodes / steps | kept / dropped | wall time |",
        "|---|---|---|" + "---|" * len(points) + "---|---|---|---|",
    ]
    for method, r in results.items():
        for x in r["runs"]:
            t = x["totals"]
            lines.append(f"| {method} | {x['seed']} | {x['base_sr']:.2f} | " + " | ".join(f"{e['success_rate']:.2f}" for e in x["evaluations"][1:])
                         + f" | **{x['gain']:+.2f}** | {t['intervened_episodes']} / {t['intervened_steps']} | {t['kept']} / {t['dropped']} | {x['wall_time_s']:.0f} s |")
    lines += ["", "| method | seeds | mean base SR | mean adapted SR | mean gain | mean SR over the points 5-50 |", "|---|---|---|---|---|---|"]
    for method, r in results.items():
        lines.append(f"| {method} | {len(r['runs'])} | {mean(x['base_sr'] for x in r['runs']):.2f} | {mean(x['adapted_sr'] for x in r['runs']):.2f} | **{r['gain_mean']:+.2f}** | {r['curve_mean']:.2f} |")
    if "flowdagger" in results:
        fd = results["flowdagger"]
        lines += ["", f"Bar (FlowDAgger's mean gain over the frozen DDIM base >= +0.20 within {episodes} episodes, {len(fd['runs'])} seeds): "
                  f"**{'met' if fd['gain_mean'] >= 0.2 else 'not met'}** ({fd['gain_mean']:+.2f})."]
    if d.get("missing"):
        lines += ["", f"**Partial table**: not finished when it was written: {', '.join(d['missing'])}."]
    return "\n".join(lines)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    for method, r in results.items():
        runs = [x["evaluations"] for x in r["runs"]]
        xs = [e["episode"] for e in runs[0]]
        ax.plot(xs, [mean(x[i]["success_rate"] for x in runs) for i in range(len(xs))], marker="o", ms=3, label=f"{method} ({len(runs)} seeds)")
    ax.set_xlabel("adaptation episodes (0: frozen DDIM base)")
    ax.set_ylabel(f"success rate ({harness.eval_episodes(next(iter(results.values()))['runs'][0])} rollouts), mean over seeds")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("robosuite Lift, DDIM base", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = harness.parser(__doc__, "lift")
    p.add_argument("--quick", action="store_true", help="10 episodes, 10 evaluation rollouts, seed 0")
    p.add_argument("--methods", nargs="+", default=["flowdagger", "dsrl"], choices=list(METHODS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--finished-only", action="store_true", help="tabulate the finished cells, run none (a partial table)")
    p.add_argument("--keep-committed", action="store_true", help="also tabulate the committed json's runs of the seeds not run here")
    args = harness.parse(p, smoke={"quick": True, "methods": ["flowdagger"]})
    episodes, eval_every, eval_episodes = (10, 5, 10) if args.quick else (50, 5, 15)
    seeds = [0] if args.quick else args.seeds

    def config(method, seed):
        algorithm, algo = METHODS[method]
        return lift_config(algorithm=algorithm, seed=seed, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes, progress=False, logger="",
                           run_dir=str(Path(args.runs) / f"Lift-ddim-{method}-e{episodes}-n{eval_episodes}-s{seed}"), **({} if algo is None else {"algo": algo}))

    cells, missing = harness.sessions((((m, s), config(m, s)) for s in seeds for m in args.methods), finished_only=args.finished_only)
    results = {m: {"runs": [harness.kept(x, (*harness.RUN_FIELDS, "algo_config")) for x in cells[(m,)]]} for m in args.methods if (m,) in cells}
    committed = harness.RESULTS / "lift_ddim.json"
    if args.keep_committed and not args.quick and committed.is_file():
        old = json.loads(committed.read_text())
        for method, r in old["results"].items():
            extra = [{**x, "origin": x.get("origin", f"committed lift_ddim.json of {old['machine']['date']}")} for x in r["runs"] if x["seed"] not in seeds]
            if extra:
                results.setdefault(method, {"runs": []})["runs"] = sorted(results.get(method, {"runs": []})["runs"] + extra, key=lambda x: x["seed"])
    for r in results.values():
        r["gain_mean"] = mean(x["gain"] for x in r["runs"])
        r["curve_mean"] = mean(mean(e["success_rate"] for e in x["evaluations"][1:]) for x in r["runs"])
    name = "lift_ddim_quick" if args.quick else "lift_ddim"
    harness.OUT.mkdir(parents=True, exist_ok=True)
    plot(results, harness.OUT / f"{name}.png")
    payload = {"results": results, **({"missing": [f"{m} seed {s}" for m, s in missing]} if missing else {})}
    harness.write(name, payload, threads=harness.cell_threads(m for ms in cells.values() for m in ms))


if __name__ == "__main__":
    main()
