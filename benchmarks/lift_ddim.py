"""FlowDAgger vs DSRL on robosuite Lift, both adapting the same frozen DDIM base (paper appendix B.4, Fig. 6).

    python benchmarks/lift_ddim.py             # 50 episodes per method, 15 evaluation rollouts every 5 episodes
    python benchmarks/lift_ddim.py --quick     # 10 episodes, to check the pipeline (~3 min)

One seed (seed 0), as the issue allows. The base is a DDIM (epsilon-prediction,
eta = 0) head pretrained from 20 noisy scripted-expert demos of Lift
(:class:`~fdtorchrl.operators.scripted.LiftExpert`); both methods get the same
base, the same 50-episode budget, the same fixed evaluation episodes. FlowDAgger
is corrected by the scripted lift expert under the disagreement gate; DSRL runs
SAC in the base's noise space on Lift's sparse success reward. Finished runs are
read back, so the benchmark resumes. Writes benchmarks/results/lift_ddim.{md,json,png}.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from _common import RESULTS, quiet, run_cell, write
from fdtorchrl.experiment import ExperimentConfig, lift_config

#: columns: name -> (algorithm, overrides). ``flowdagger_nofilter`` (no typicality filter) is the labelled
#: variant of the method comparison (issue 4), not the default.
#: The last two were tried after the first two ended below the base: fewer updates per episode
#: (overfitting a few hundred targets?) and an EMA-deployed noise policy (a smoother deployment).
METHODS = {
    "flowdagger": ("flowdagger", {}),
    "dsrl": ("dsrl", {}),
    "flowdagger_nofilter": ("flowdagger", {"max_noise_sq_norm": None}),
    "flowdagger_nofilter_upd20": ("flowdagger", {"max_noise_sq_norm": None, "updates_per_episode": 20}),
    "flowdagger_nofilter_ema": ("flowdagger", {"max_noise_sq_norm": None, "ema_decay": 0.99}),
}
#: Rows on a second, weaker base (10 demos at action noise 0.2: SR 0.68 over 25 rollouts, 0.53 over these 15),
#: tried because the default base's 0.80 leaves at most +0.20: name -> (method, base overrides).
OTHER_BASE = {"flowdagger@10demos": ("flowdagger", {"num_demos": 10, "action_noise": 0.2}),
              "flowdagger_nofilter@10demos": ("flowdagger_nofilter", {"num_demos": 10, "action_noise": 0.2})}


def cell_config(method: str, *, episodes: int, eval_every: int, eval_episodes: int, seed: int, runs: str) -> ExperimentConfig:
    column, base = OTHER_BASE.get(method, (method, {}))
    algorithm, algo = METHODS[column]
    cfg = lift_config(
        algorithm=algorithm, algo=algo, seed=seed, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes,
        progress=False, run_dir=str(Path(runs) / f"Lift-ddim-{method}-e{episodes}-n{eval_episodes}-s{seed}"),
    )
    return dataclasses.replace(cfg, base=dataclasses.replace(cfg.base, **base))


def plot(curves: dict[str, list[dict]], base_sr: float, path: Path, eval_episodes: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    for method, evals in curves.items():
        ax.plot([e["episode"] for e in evals], [e["success_rate"] for e in evals], marker="o", ms=3, label=method)
    ax.axhline(base_sr, ls="--", color="gray", label="frozen DDIM base (20 demos)")
    ax.set_xlabel("adaptation episodes")
    ax.set_ylabel(f"success rate ({eval_episodes} rollouts)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("robosuite Lift, DDIM base, seed 0", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="10 episodes, 10 evaluation rollouts")
    p.add_argument("--methods", nargs="+", default=[*METHODS, *OTHER_BASE], choices=[*METHODS, *OTHER_BASE])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--runs", default="runs/benchmark-lift")
    args = p.parse_args()
    episodes, eval_every, eval_episodes = (10, 5, 10) if args.quick else (50, 5, 15)
    quiet()
    results = {}
    for method in args.methods:
        cfg = cell_config(method, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes, seed=args.seed, runs=args.runs)
        results[method] = run_cell(cfg, log_line=f"Lift {method}: ")
    base_sr = results[args.methods[0]]["base_sr"]
    lift = lift_config()
    lines = [
        f"robosuite Lift (Panda, OSC position control, {lift.max_episode_steps}-step episodes). Both methods adapt the same frozen DDIM base "
        f"({lift.base.num_demos} demos at action noise {lift.base.action_noise}, K={lift.base.num_steps}, eta=0) from {episodes} episodes; seed {args.seed} only; "
        f"{eval_episodes} fixed evaluation rollouts per point; FlowDAgger's expert takes over at an action gap of {lift.disagreement_threshold}.",
        "",
        "| method | base SR | SR after " + " | SR after ".join(str(e["episode"]) for e in results[args.methods[0]]["evaluations"][1:]) + " | gain | corrected episodes / steps | env steps | wall time |",
        "|---|---|" + "---|" * (len(results[args.methods[0]]["evaluations"]) - 1) + "---|---|---|---|",
    ]
    for method, m in results.items():
        t = m["totals"]
        lines.append(
            f"| {method} | {m['base_sr']:.2f} | " + " | ".join(f"{e['success_rate']:.2f}" for e in m["evaluations"][1:])
            + f" | **{m['gain']:+.2f}** | {t['intervened_episodes']} / {t['intervened_steps']} | {t['env_steps']} | {m['wall_time_s']:.0f} s |"
        )
    fd = results.get("flowdagger")
    if fd is not None:
        verdict = "met" if fd["gain"] >= 0.2 else "not met"
        lines += ["", f"Issue bar (FlowDAgger improves the DDIM base by >= +0.2 SR within {episodes} episodes): **{verdict}** ({fd['gain']:+.2f})."]
        lines.append(
            "Mean SR over the 10 evaluation points after adaptation starts (5-50), against the base: "
            + ", ".join(f"{k} {sum(e['success_rate'] for e in m['evaluations'][1:]) / (len(m['evaluations']) - 1):.2f} vs {m['base_sr']:.2f}" for k, m in results.items())
            + "."
        )
    name = "lift_ddim_quick" if args.quick else "lift_ddim"
    plot({k: v["evaluations"] for k, v in results.items()}, base_sr, RESULTS / f"{name}.png", eval_episodes)
    write(name, {"results": results}, "\n".join(lines))


if __name__ == "__main__":
    main()
