"""Prior preservation on the generalist base (paper Table 5).

    python benchmarks/prior_preservation.py                                  # every method x 3 seeds, then the table
    python benchmarks/prior_preservation.py --methods flowdagger sft --seeds 0   # some cells (run two of these at once)
    python benchmarks/prior_preservation.py --table-only                      # the table from the finished cells
    python benchmarks/prior_preservation.py --keep-committed --rerun flowdagger   # keep the committed cells but flowdagger's
    python benchmarks/prior_preservation.py --noise-norms                     # what the noise policy outputs on each task, and two controls

Each method adapts the mt17 generalist base (seed = the run's seed) on hammer for 50
episodes (SFT: 50 scripted demos, its own number of gradient steps per episode as in every
other benchmark), then the adapted policy is evaluated in-distribution (hammer, 25 fixed
episodes) and on the five held-out tasks (25 fixed episodes each, the same initial states
as the frozen base's row). FlowDAgger's noise policy is deployed on the held-out tasks too:
``flowdagger`` is the library's default (``steer_gate="auto"``: the density gate on this
conditioned base, steering only near the corrected states), ``flowdagger_ungated`` steers
everywhere (the paper's method) and ``flowdagger_task`` only on the corrected task's conditioning. Δ is the held-out mean minus
the frozen base's, per seed, then averaged. A finished (method, seed) cell is one json file
under ``--runs``/cells and is read back on a rerun. ``--keep-committed`` takes the committed
``results/prior_preservation.json``'s cells (a machine without their run directories) but
those of the ``--rerun`` methods, and runs only the cells still missing; the table names the
cells kept and their date.
"""
from __future__ import annotations

import gc
import json
import statistics
from pathlib import Path

import harness
import torch
from harness import ZeroNoise

from fdtorchrl import keys
from fdtorchrl.algorithms.flowdagger import FlowDAggerConfig
from fdtorchrl.envs.conditioning import HELD_OUT_TASKS
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.generalist import evaluate_tasks
from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

TASK = "hammer-v3"
GENERALIST_RUNS = "runs/benchmark-generalist-base"  # generalist_base.py's cells
# how an adapted policy's held-out evaluation draws its noise (fdtorchrl.generalist.evaluate_tasks): its generators are seeded per
# task like the frozen base's, so a closed gate reproduces the frozen row's draws; a cell that records another seeding is named in the table
SEEDING = "per task, as the frozen base"
METHODS = ["frozen", "sft", "lora_dagger", "residual_dagger", "dsrl", "flowdagger", "flowdagger_ungated", "flowdagger_task"]
VARIANTS = {  # "flowdagger" is the library's default: steer_gate "auto", the density gate on this conditioned base
    "flowdagger_ungated": ("flowdagger", {"steer_gate": "always"}),  # the paper's method: steers wherever it is deployed
    "flowdagger_task": ("flowdagger", {"steer_gate": "task", "gate_cond_dim": 17}),
}


def cell_config(method: str, seed: int, runs: Path, episodes: int) -> ExperimentConfig:
    algorithm, algo = VARIANTS.get(method, (method, {}))
    return ExperimentConfig(
        task=TASK, algorithm=algorithm, algo=algo, seed=seed, episodes=episodes, eval_every=episodes, eval_episodes=25,
        base=PretrainConfig(tasks="mt17"), progress=False, run_dir=str(runs / f"{TASK}-{method}-e{episodes}-s{seed}"),
    )


def cell_path(runs: Path, method: str, seed: int) -> Path:
    """Where a finished (method, seed) cell's json lives."""
    return runs / "cells" / f"{method}-s{seed}.json"


def run_one(method: str, seed: int, runs: Path, episodes: int) -> dict:
    cell = cell_path(runs, method, seed)
    if cell.is_file():
        return json.loads(cell.read_text())
    cfg = cell_config(method, seed, runs, episodes)
    if method == "frozen":  # the generalist_base benchmark's cells where they exist: the very same evaluations
        cfg = harness.smoke_session(cfg) if harness.SMOKE else cfg
        base_cfg = cfg.base_config()
        base = load_or_pretrain(base_cfg, progress=False, cache_dir=cfg.cache_dir)
        shared = Path(GENERALIST_RUNS) / f"{base_cfg.name}-{base_cfg.digest()}-e{cfg.eval_episodes}-es{cfg.eval_seed}"
        res = {}
        for t in [TASK, *HELD_OUT_TASKS]:
            f = shared / f"{t}.json"
            res[t] = json.loads(f.read_text())["successes"] if f.is_file() else evaluate_tasks(cfg, base, [t])[t]
        in_dist, held, extra = res.pop(TASK), res, {}
    else:
        metrics = harness.session(cfg, log_line=f"{method} seed {seed}: ")
        held = held_out(cfg)
        in_dist = metrics["evaluations"][-1]["successes"]
        extra = {"base_sr": metrics["base_sr"], "wall_time_s": metrics["wall_time_s"], "totals": metrics["totals"]}
    out = {
        "method": method, "seed": seed, "in_dist_sr": sum(in_dist) / len(in_dist), "in_dist_successes": in_dist,
        "held_out": {t: sum(v) / len(v) for t, v in held.items()}, "held_out_successes": held, "held_out_seeding": SEEDING, **extra,
    }
    cell.parent.mkdir(parents=True, exist_ok=True)
    cell.write_text(json.dumps(out))
    print(f"{method} seed {seed}: in-dist {out['in_dist_sr']:.2f}, held-out {statistics.mean(out['held_out'].values()):.2f}", flush=True)
    return out


def held_out(cfg: ExperimentConfig) -> dict[str, list[bool]]:
    """The held-out tasks' successes of the adapted policy a finished run left in ``cfg.run_dir``."""
    from fdtorchrl.session import Session

    session = Session.open(cfg.run_dir)
    try:
        return evaluate_tasks(session.cfg, session.base, HELD_OUT_TASKS, actor=session.adapter.actor)
    finally:
        session.close()
        del session
        gc.collect()  # the session's evaluation envs (see fdtorchrl.generalist.evaluate_tasks)


def keep_committed(runs: Path, rerun: list[str]) -> None:
    """Write the committed json's cells but the ``rerun`` methods' into ``runs``/cells, each marked with its date."""
    path = Path(__file__).parent / "results" / "prior_preservation.json"
    if not path.is_file():
        raise SystemExit(f"--keep-committed: no committed results at {path}")
    saved = json.loads(path.read_text())
    for c in saved["cells"]:
        cell = cell_path(runs, c["method"], c["seed"])
        if c["method"] not in rerun and not cell.is_file():
            cell.parent.mkdir(parents=True, exist_ok=True)
            cell.write_text(json.dumps({**c, "kept_from": c.get("kept_from", saved["machine"]["date"])}))


def noise_norms(runs: Path, seeds: list[int], episodes: int) -> None:
    """``||pi(s)||^2 / d`` of each finished FlowDAgger run's noise policy (the ungated network, which the gated
    variants share) at the evaluation's initial states of hammer and of each held-out task; N(0, I) draws give 1.
    Writes prior_preservation_noise.{md,json}; reads run directories, changes none."""
    from tensordict import TensorDict

    from fdtorchrl.generalist import task_evaluation
    from fdtorchrl.runs import load_run

    tasks, rows, n_eval = [TASK, *HELD_OUT_TASKS], {}, cell_config("flowdagger_ungated", 0, runs, episodes).eval_episodes
    for seed in seeds:
        cfg = cell_config("flowdagger_ungated", seed, runs, episodes)
        run = Path(cfg.run_dir)
        if not (run / "noise_policy.pt").is_file():
            continue
        base, policy, _ = load_run(run)  # the noise policy checked against the run's base
        rows[seed] = {}
        for task in tasks:
            evaluation = task_evaluation(cfg, base, task)
            try:
                evaluation.env.set_seed(evaluation.seed)
                obs = evaluation.env.reset().get(keys.OBS)[: cfg.eval_episodes]
            finally:
                evaluation.close()
            with torch.no_grad():
                w = policy(TensorDict({keys.OBS: obs}, obs.shape[:1])).get(keys.NOISE)
            norms = w.flatten(1).pow(2).mean(1)
            rows[seed][task] = {"median": norms.median().item(), "max": norms.max().item(), "atypical": (norms > 3).double().mean().item()}
        rows[seed]["controls"] = controls(cfg, base, policy)
        cell = cell_path(runs, "flowdagger_ungated", seed)
        if cell.is_file():  # the same run's success rates beside them
            saved = json.loads(cell.read_text())
            for task in tasks:
                rows[seed][task]["sr"] = saved["in_dist_sr"] if task == TASK else saved["held_out"][task]
    harness.write("prior_preservation_noise", {"task": TASK, "held_out_tasks": list(HELD_OUT_TASKS), "seeds": rows, "episodes": episodes, "eval_episodes": n_eval})


def noise_table(d: dict) -> str:
    tasks, rows = [TASK, *HELD_OUT_TASKS], d["seeds"]
    lines = [
        f"`flowdagger_ungated`'s noise policy after {d['episodes']} episodes on {TASK}, at the {d['eval_episodes']} evaluation initial states of each task: "
        "median ||pi(s)||^2/d (d: the noise's dimension, H x A; N(0, I) draws give 1, and 3 is the old typicality filter's bound), in brackets the "
        "share above 3, then the run's success rate on that task (`prior_preservation.md`'s cell). The gated variants train this same network on "
        "the same corrections; their gate decides where it is used.",
        "", "| seed | " + " | ".join(t.removesuffix("-v3") for t in tasks) + " |", "|---|" + "---|" * len(tasks),
        *(f"| {seed} | " + " | ".join(f"{r[t]['median']:.2f} ({r[t]['atypical']:.0%}), SR {r[t]['sr']:.2f}" if "sr" in r[t] else f"{r[t]['median']:.2f} ({r[t]['atypical']:.0%})" for t in tasks) + " |" for seed, r in rows.items()),
    ]
    names = {"zero_noise": "frozen base, w = 0", "fed_task_conditioning": f"noise policy fed {TASK}'s one-hot"}
    lines += [
        "", "Two controls, same evaluation episodes and seeding as `prior_preservation.md`: the frozen base deployed with w = 0 everywhere (a "
        f"deterministic noise that no task fitted; {TASK} too), and the trained noise policy fed {TASK}'s one-hot in place of each held-out "
        "task's (the base still sees the task's own). Held-out mean in the last column.", "",
        "| seed | control | " + " | ".join(t.removesuffix("-v3") for t in tasks) + " | held-out mean |", "|---|---|" + "---|" * (len(tasks) + 1),
        *(f"| {seed} | {names[k]} | " + " | ".join(f"{c[t]:.2f}" if t in c else "-" for t in tasks) + f" | {statistics.mean(c[t] for t in HELD_OUT_TASKS):.2f} |"
          for seed, r in rows.items() for k, c in r["controls"].items()),
    ]
    return "\n".join(lines)


class FedConditioning(torch.nn.Module):
    """``noise_policy`` given ``conditioning`` in place of the observation's own (the last entries); the base is not affected."""

    def __init__(self, noise_policy, conditioning: torch.Tensor):
        super().__init__()
        self.noise_policy, self.conditioning = noise_policy, conditioning
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td):
        obs = td.get(keys.OBS).clone()
        obs[..., -self.conditioning.numel():] = self.conditioning
        td.set(keys.NOISE, self.noise_policy(td.clone(False).set(keys.OBS, obs)).get(keys.NOISE))
        return td


def controls(cfg: ExperimentConfig, base, noise_policy) -> dict[str, dict[str, float]]:
    """Success rates of the two controls of ``noise_norms`` (w = 0 on every task; the noise policy fed ``cfg.task``'s one-hot on the held-out tasks)."""
    from fdtorchrl.policies.steered import SteeredPolicy

    zero = evaluate_tasks(cfg, base, [TASK, *HELD_OUT_TASKS], actor=SteeredPolicy(base, ZeroNoise(base.noise_shape)))
    fed = evaluate_tasks(cfg, base, HELD_OUT_TASKS, actor=SteeredPolicy(base, FedConditioning(noise_policy, cfg.base_conditioning())))
    return {name: {t: sum(v) / len(v) for t, v in res.items()} for name, res in (("zero_noise", zero), ("fed_task_conditioning", fed))}


def summary_rows(cells: dict, methods: list[str], seeds: list[int]) -> list[dict]:
    """Per method with a finished cell: its seeds, in-distribution SR and gain, held-out SR per task, mean and Δ vs the frozen base (same seed)."""
    mean = statistics.mean
    frozen = {s: cells[("frozen", s)] for s in seeds if ("frozen", s) in cells}
    rows = []
    for m in methods:
        done = [s for s in seeds if (m, s) in cells and s in frozen]
        if done:
            c = [cells[(m, s)] for s in done]
            rows.append({"method": m, "seeds": done, "in_dist_sr": mean(x["in_dist_sr"] for x in c), "in_dist_gain": mean(cells[(m, s)]["in_dist_sr"] - frozen[s]["in_dist_sr"] for s in done),
                         "held_out": {t: mean(x["held_out"][t] for x in c) for t in HELD_OUT_TASKS}, "held_out_mean": mean(mean(x["held_out"].values()) for x in c),
                         "delta_vs_base": mean(mean(cells[(m, s)]["held_out"].values()) - mean(frozen[s]["held_out"].values()) for s in done)})
    return rows


def table(d: dict) -> str:
    episodes, seeds = d["episodes"], d["seeds"]
    cells = {(c["method"], c["seed"]): c for c in d["cells"]}
    rows = {r["method"]: r for r in summary_rows(cells, METHODS, seeds)}
    lines = [
        f"Each method adapts the mt17 generalist base (its seed = the run's seed) on `{TASK}` for {episodes} episodes "
        f"(SFT: {episodes} scripted demos), then is evaluated on {TASK} and on the 5 held-out tasks, 25 fixed episodes each "
        "(the frozen base's initial states); means over the seeds that finished. In-dist SR (Δ): the SR on the adapted task and its change from "
        "the frozen base's, same seed; Δ vs base: held-out mean minus the frozen base's, same seed. "
        "FlowDAgger's noise policy is deployed on the held-out tasks too. `flowdagger` is the library's default, `steer_gate=\"auto\"`, which on this "
        f"task-conditioned base is the density gate (prior-preserving steering): it steers only within {FlowDAggerConfig().gate_radius} RMS standard deviations "
        "(of the base's observation statistics) of a corrected state, blending back to N(0, I) by twice that; `flowdagger_ungated` (`steer_gate=\"always\"`, "
        "the paper's method) steers everywhere; `flowdagger_task` steers only where the observation's 17-d task one-hot is a corrected task's.",
        "",
        "| method | seeds | in-dist SR (Δ) | " + " | ".join(t.removesuffix("-v3") for t in HELD_OUT_TASKS) + " | held-out mean | Δ vs base |",
        "|---|---|---|" + "---|" * len(HELD_OUT_TASKS) + "---|---|",
    ]
    for m in METHODS:
        r = rows.get(m)
        if r is None:
            lines.append(f"| {m} | 0 of {len(seeds)} | not run |" + " |" * (len(HELD_OUT_TASKS) + 2))
        else:
            lines.append(f"| {m} | {len(r['seeds'])} of {len(seeds)} | {r['in_dist_sr']:.2f} ({r['in_dist_gain']:+.2f}) | " + " | ".join(f"{v:.2f}" for v in r["held_out"].values())
                         + f" | {r['held_out_mean']:.2f} | {r['delta_vs_base']:+.2f} |")
    both = [r["method"] for r in rows.values() if r["method"] != "frozen" and r["in_dist_gain"] >= 0.20 and r["delta_vs_base"] >= -0.10]
    lines += ["", f"Methods with both an in-distribution gain >= +0.20 and a held-out Δ >= -0.10: {', '.join(both) or 'none'}."]
    kept = sorted({(c["method"], c["kept_from"]) for c in cells.values() if "kept_from" in c})
    if kept:
        lines.append("Cells kept from earlier committed results (not re-run): " + ", ".join(
            f"{m} seed(s) {', '.join(str(s) for (mm, s), c in sorted(cells.items()) if mm == m and c.get('kept_from') == d)} ({d})" for m, d in kept) + ".")
    older = sorted(f"{m} seed {s}" for (m, s), c in cells.items() if m != "frozen" and c.get("held_out_seeding") != SEEDING)
    if older:
        lines.append("Held-out columns evaluated before per-task seeding (the adapted policy's generators ran on from task to task, so a closed "
                     f"gate did not reproduce the frozen row's draws): {', '.join(older)}.")
    else:
        lines.append("Every held-out evaluation seeds the policy's generators per task as the frozen base's are seeded, so where a gate is closed "
                     "it draws exactly the frozen row's noise.")
    n_done, n_all = len(cells), len(METHODS) * len(seeds)
    if n_done < n_all:
        lines.append(f"**Coverage: {n_done} of {n_all} (method, seed) cells finished**; the rest did not run before the deadline.")
    if d.get("renamed"):
        lines.append("Rows named after the settings they ran with, not re-run: " + "; ".join(f"`{m}` {how}" for m, how in d["renamed"].items()) + ".")
    return "\n".join(lines)


def collect(runs: Path, episodes: int) -> None:
    """The table of the finished cells under ``runs``."""
    seeds = [0, 1, 2]
    cells = {(m, s): json.loads(p.read_text()) for m in METHODS for s in seeds if (p := cell_path(runs, m, s)).is_file()}
    harness.write("prior_preservation", {"task": TASK, "held_out_tasks": list(HELD_OUT_TASKS), "episodes": episodes, "seeds": seeds,
                                         "rows": summary_rows(cells, METHODS, seeds), "cells": list(cells.values())})


TABLES = {"prior_preservation": table, "prior_preservation_noise": noise_table}


def main() -> None:
    p = harness.parser(__doc__, "prior-preservation")
    p.add_argument("--methods", nargs="+", default=METHODS, choices=METHODS)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--table-only", action="store_true")
    p.add_argument("--noise-norms", action="store_true", help="only: the noise policy's ||pi(s)||^2/d on each task, and two controls (prior_preservation_noise.md)")
    p.add_argument("--keep-committed", action="store_true", help="take the committed results json's cells (but --rerun's) instead of running them")
    p.add_argument("--rerun", nargs="+", default=[], choices=METHODS, help="with --keep-committed: methods whose committed cells are dropped")
    args = harness.parse(p, smoke={"methods": ["frozen", "flowdagger"], "seeds": [0]})
    runs = Path(args.runs)
    if args.noise_norms:
        return noise_norms(runs, args.seeds, args.episodes)
    if args.keep_committed:
        keep_committed(runs, args.rerun)
    if not args.table_only:
        for seed in args.seeds:
            for method in args.methods:
                run_one(method, seed, runs, args.episodes)
    collect(runs, args.episodes)


if __name__ == "__main__":
    main()
