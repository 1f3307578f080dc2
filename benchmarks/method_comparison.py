"""FlowDAgger against every baseline on the same collectors, envs and budget (paper Table 1, Fig. 3).

    python benchmarks/method_comparison.py --quick      # 2 tasks x 1 seed x 10 episodes, a few minutes per method
    python benchmarks/method_comparison.py              # 6 tasks x 7 methods x 3 seeds x 50 episodes
    python benchmarks/method_comparison.py --methods dsrl dsrl_sb3 --keep-committed   # re-run two columns, keep the rest
    python benchmarks/method_comparison.py --base mt17  # every method on the one mt17 generalist base, 12 tasks

A cell per (task, method, seed): one main-job session (``dsrl_sb3``: stable-baselines3's SAC on the same noise-space
env, the cross-check of our DSRL) with the task's shared base, operator, gate, budget and fixed evaluation episodes.
``--keep-committed`` runs only ``--methods`` and takes every other column from the committed json (each cell keeps
its ``origin``; the table says which columns were re-run, with which commit, and whether their base evaluation
matches the kept cells' episode by episode). ``--finished-only`` reads finished cells back and runs none.
``--base mt17``: every method adapts the same frozen generalist base (base seed = the run's seed) on each of the
twelve adaptation tasks; ``--available`` builds its table from the cells that finished (coverage stated), and with
``--keep-committed`` a cell the runs directory lacks is the committed one. Writes
results/method_comparison[_quick|_generalist].{md,json} and a learning-curve PNG (mean over seeds, min/max shaded).
"""
from __future__ import annotations

import json
import statistics
from pathlib import Path

import harness

from fdtorchrl.experiment import ExperimentConfig

TASKS = ["assembly-v3", "hammer-v3", "dial-turn-v3", "lever-pull-v3", "box-close-v3", "stick-push-v3"]
METHODS = ["frozen", "sft", "lora_dagger", "residual_dagger", "dsrl", "dsrl_sb3", "flowdagger", "flowdagger_nofilter", "flowdagger_drop3", "flowdagger_ungated", "flowdagger_density"]
VARIANTS = {  # columns that run a registered algorithm with other settings: name -> (algorithm, overrides)
    "dsrl_sb3": ("dsrl", {}),  # DSRL's settings, run by stable-baselines3's SAC (sb3_dsrl.run_sb3_cell)
    # "flowdagger" is the library's default: steer_gate "auto" is ungated on a single-task base, the density gate on a generalist
    "flowdagger_nofilter": ("flowdagger", {"max_noise_sq_norm": None, "steer_gate": "always"}),
    "flowdagger_drop3": ("flowdagger", {"max_noise_sq_norm": 3.0, "steer_gate": "always"}),  # the typicality filter: drop ||w*||^2/d > 3
    "flowdagger_ungated": ("flowdagger", {"steer_gate": "always"}),  # steers wherever it is deployed (the paper's method)
    "flowdagger_density": ("flowdagger", {"steer_gate": "density"}),  # steers only near corrected states, on any base
}
DEFAULT_METHODS = METHODS[:7]
CURVES = ["flowdagger", "flowdagger_nofilter", "flowdagger_drop3", "flowdagger_ungated", "flowdagger_density", "residual_dagger", "dsrl", "dsrl_sb3"]
mean = statistics.mean


def plot_curves(cells: dict, tasks: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(len(tasks), 6)
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    for ax, task in zip(axes.flat, tasks):
        for method in [m for m in CURVES if cells.get((task, m))]:
            runs = cells[(task, method)]
            episodes = [e["episode"] for e in runs[0]["evaluations"]]
            srs = [[r["evaluations"][i]["success_rate"] for r in runs] for i in range(len(episodes))]
            line = ax.plot(episodes, [mean(s) for s in srs], marker="o", ms=3, label=method)[0]
            ax.fill_between(episodes, [min(s) for s in srs], [max(s) for s in srs], color=line.get_color(), alpha=0.15)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("adaptation episodes")
        ax.set_ylim(-0.02, 1.02)
    for row in axes:
        row[0].set_ylabel("success rate")
    handles = {label: h for ax in axes.flat for h, label in zip(*ax.get_legend_handles_labels())}  # every method drawn, in the last panel's legend
    axes.flat[len(tasks) - 1].legend(list(handles.values()), list(handles), fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def verdicts(cells: dict, tasks: list[str], methods: list[str], avg: dict, base_avg: float) -> list[str]:
    """FlowDAgger's gain and rank; DSRL against SB3's spread."""
    out = [""]
    baselines = [m for m in methods if not m.startswith("flowdagger")]
    for fd in [m for m in methods if m.startswith("flowdagger")]:
        below = [f"{b} ({avg[b]:.2f})" for b in baselines if avg[fd] <= avg[b]]
        out.append(f"- `{fd}`: mean gain over the base **{avg[fd] - base_avg:+.2f}**; above {len(baselines) - len(below)} of {len(baselines)} baselines" + (f"; not above {', '.join(below)}" if below else ""))
    if "dsrl" in methods and "dsrl_sb3" in methods:
        inside = []
        for t in tasks:
            ours, sb3 = mean(m["adapted_sr"] for m in cells[(t, "dsrl")]), [m["adapted_sr"] for m in cells[(t, "dsrl_sb3")]]
            inside.append(min(sb3) <= ours <= max(sb3))
            out.append(f"  - {t}: DSRL (ours) mean {ours:.2f}, SB3 SAC per seed {', '.join(f'{v:.2f}' for v in sb3)}: {'inside' if inside[-1] else 'outside'} its spread")
        out.insert(len(out) - len(tasks), f"- DSRL (ours) mean {avg['dsrl']:.2f} vs SB3 SAC {avg['dsrl_sb3']:.2f}; ours inside SB3's per-seed [min, max] on {sum(inside)} of {len(tasks)} tasks:")
    return out


def rerun_notes(cells: dict, origin: dict, tasks: list[str], rerun: list[str]) -> list[str]:
    """Which columns were re-run, when, from which commit (their cells' ``origin``); whether they adapted the kept cells' bases."""
    stamp = origin[(tasks[0], rerun[0])].removeprefix("re-run, ")
    when, _, sha = stamp.partition(", library commit ")
    kept = {k: v for k, v in cells.items() if k[1] not in rerun}
    out = [f"Columns {', '.join(f'`{m}`' for m in rerun)} re-run ({when}), library code of commit `{sha}`; "
           f"the other columns are the committed cells ({'; '.join(sorted({origin[k] for k in kept}))})."]
    ref = next(m for m in METHODS if (tasks[0], m) in kept)
    diff = []
    for t in tasks:  # the base's evaluation, episode by episode: equal SR can hide another base
        old_base = {r["seed"]: r["evaluations"][0] for r in kept[(t, ref)]}
        diff += [f"{t} seed {r['seed']} ({m}: SR {r['base_sr']:.2f} vs {old_base[r['seed']]['success_rate']:.2f})"
                 for m in rerun for r in cells[(t, m)] if r["seed"] in old_base and r["evaluations"][0]["successes"] != old_base[r["seed"]]["successes"]]
    n = sum(len(cells[(t, m)]) for t in tasks for m in rerun)
    if diff:
        out.append(f"The re-run cells' base evaluation (per-episode successes) differs from the kept cells' (`{ref}`) on {len(diff)} of {n} runs: {', '.join(diff)}. There the re-run cells adapted "
                   "another base than the kept cells (pretrained on this machine from the same settings; see benchmarks/README.md on `PIPELINE_VERSION`): "
                   "compare them with the kept columns by their gain over their own base (table below), not by SR.")
    else:
        out.append(f"The re-run cells' base evaluation (per-episode successes) equals the kept cells' (`{ref}`) on all {n} runs.")
    out += ["", "| task | base of the re-run cells | " + " | ".join(f"{m} (Δ own base)" for m in rerun) + " |", "|---|---|" + "---|" * len(rerun)]
    for t in tasks:
        out.append(f"| {t} | {mean(r['base_sr'] for r in cells[(t, rerun[0])]):.2f} | "
                   + " | ".join(f"{mean(r['adapted_sr'] for r in cells[(t, m)]):.2f} ({mean(r['gain'] for r in cells[(t, m)]):+.2f})" for m in rerun) + " |")
    return out + [""]


def table(d: dict) -> str:
    if d["args"].get("base"):
        return generalist_table(d)
    a, tasks, seeds, episodes = d["args"], d["tasks"], d["seeds"], d["episodes"]
    cells = {(c["task"], c["method"]): [r for r in c["runs"] if r["seed"] in seeds] for c in d["cells"] if c["task"] in tasks}
    origin = {(c["task"], c["method"]): c.get("origin") for c in d["cells"]}
    methods, notes = list(a["methods"]), []
    if a.get("keep_committed"):
        methods = [m for m in METHODS if m in a["methods"] or all((t, m) in cells for t in tasks)]
        notes = rerun_notes({k: v for k, v in cells.items() if k[1] in methods}, origin, tasks, list(a["methods"]))
        if not a["quick"] and set(tasks) != set(TASKS):
            notes.insert(0, f"{harness.coverage(len(tasks), len(TASKS), 'tasks')}. The rows of {', '.join(t for t in TASKS if t not in tasks)} are left out until their "
                         "re-run cells finish (their committed cells stay in the json, each with its `origin`).")
    base_sr = {t: mean(m["base_sr"] for m in cells[(t, methods[0])]) for t in tasks}
    lines = [
        f"Every method adapts the task's frozen base from {episodes} additional episodes (SFT: {episodes} offline scripted demos), "
        f"seeds {seeds}, {harness.eval_episodes(cells[(tasks[0], methods[0])][0])} fixed evaluation episodes; success rate after adaptation, mean over seeds. **Bold**: best per task.",
        "", *notes, "| task | base | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods),
    ]
    means = {t: {k: mean(m["adapted_sr"] for m in cells[(t, k)]) for k in methods} for t in tasks}
    for t, row in means.items():
        lines.append(f"| {t} | {base_sr[t]:.2f} | " + " | ".join((f"**{v:.2f}**" if v == max(row.values()) else f"{v:.2f}") for v in row.values()) + " |")
    avg, base_avg = {k: mean(means[t][k] for t in tasks) for k in methods}, mean(base_sr.values())
    lines.append("| **mean** | " + f"{base_avg:.2f} | " + " | ".join(f"{v:.2f}" for v in avg.values()) + " |")
    lines.append("| **Δ vs base** | | " + " | ".join(f"{v - base_avg:+.2f}" for v in avg.values()) + " |")
    lines += verdicts(cells, tasks, methods, avg, base_avg)
    lines += ["", "| method | wall time per run (s, mean) | env steps per run (adaptation) | gradient updates per run |", "|---|---|---|---|"]
    for k in methods:
        runs = [m for t in tasks for m in cells[(t, k)]]
        lines.append(f"| {k} | {mean(m['wall_time_s'] for m in runs):.0f} | {mean(m['totals'].get('env_steps', 0) for m in runs):.0f} | {mean(m['totals'].get('updates', 0) for m in runs):.0f} |")
    name = "method_comparison" + ("_quick" if a["quick"] else "")
    return "\n".join([*lines, "", f"Learning curves: `{name}_curves.png` (mean over seeds, min/max shaded)."])


def generalist_table(d: dict) -> str:
    a, tasks, seeds, episodes = d["args"], d["tasks"], d["seeds"], d["episodes"]
    cells = {(c["task"], c["method"]): c["runs"] for c in d["cells"]}
    methods = [m for m in METHODS if any(k[1] == m for k in cells)]
    covered = [t for t in tasks if any((t, m) in cells for m in methods)]
    runs_of = {m: {(t, r["seed"]): r for (t, mm), rs in cells.items() if mm == m for r in rs} for m in methods}
    base_of = {c: r["base_sr"] for m in methods for c, r in runs_of[m].items()}  # every run of a (task, seed) evaluates the same base
    base_sr = {t: mean(v for (tt, _), v in base_of.items() if tt == t) for t in covered}
    n_cells, n_all = d["coverage"]["cells"], d["coverage"]["of"]
    n_kept = sum(r["origin"].startswith("committed") for rs in cells.values() for r in rs)
    lines = [
        f"Every method adapts the same frozen `{a['base']}` generalist base (base seed = run seed) on each task from {episodes} episodes "
        f"(SFT: {episodes} scripted demos), {a['eval_episodes']} fixed evaluation episodes; success rate after adaptation, mean over the seeds that finished "
        f"(in brackets when fewer than {len(seeds)}). `base`: the frozen base's SR, mean over the seeds that ran. `flowdagger` is the library's "
        "default (every inverted target kept, `max_noise_sq_norm=None`; `steer_gate=\"auto\"`, on this conditioned base the density gate: steers only "
        "near corrected states, else N(0, I); `prior_preservation.md`); `flowdagger_ungated` steers everywhere (`steer_gate=\"always\"`, the paper's "
        "method); `flowdagger_drop3` is ungated and drops targets with ||w*||^2/d > 3 (the typicality filter). Per-seed values: the json's `cells[].runs`.",
        "",
        f"**Coverage: {n_cells} of {n_all} (task, method, seed) cells** ({len(tasks)} tasks x {n_all // max(len(tasks) * len(seeds), 1)} methods x seeds {seeds}); `-`: not run."
        + (f" {n_kept} cells are the committed results' (their run directories were not on the machine that wrote this table; each names its source in the json's `origin`)." if n_kept else ""),
        "", "| task | base | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods),
    ]
    for t in covered:
        row = []
        for m in methods:
            runs = cells.get((t, m), [])
            v = f"{mean(r['adapted_sr'] for r in runs):.2f}" if runs else "-"
            row.append(v if len(runs) in (0, len(seeds)) else f"{v} ({len(runs)})")
        lines.append(f"| {t} | {base_sr[t]:.2f} | " + " | ".join(row) + " |")
    gain = {m: [r["gain"] for t in covered for r in cells.get((t, m), [])] for m in methods}
    lines.append("| **mean gain over own base** | | " + " | ".join(f"{mean(g):+.2f} ({len(g)} runs)" if g else "-" for g in gain.values()) + " |")
    common = sorted(set.intersection(*(set(v) for v in runs_of.values()))) if methods else []
    if common:  # paired: the (task, seed) cells every shown method ran
        lines += ["", f"On the {len(common)} (task, seed) cells every shown method ran ({len({t for t, _ in common})} tasks), mean SR: "
                  + ", ".join(f"{m} {mean(runs_of[m][c]['adapted_sr'] for c in common):.2f}" for m in methods) + f" (base {mean(runs_of[methods[0]][c]['base_sr'] for c in common):.2f})."]
    if "flowdagger" in methods:
        fd_of, pairs = {c: r["gain"] for c, r in runs_of["flowdagger"].items()}, []
        for other in [m for m in methods if m != "flowdagger"]:
            ot_of = {c: r["gain"] for c, r in runs_of[other].items()}
            both = sorted(fd_of.keys() & ot_of.keys())
            if both:
                fd, ot = mean(fd_of[c] for c in both), mean(ot_of[c] for c in both)
                ahead, tied = sum(fd_of[c] > ot_of[c] for c in both), sum(fd_of[c] == ot_of[c] for c in both)
                pairs.append(f"| {other} | {len(both)} ({len({t for t, _ in both})} tasks) | {fd:+.2f} | {ot:+.2f} | {fd - ot:+.2f} | {ahead} / {tied} / {len(both) - ahead - tied} |")
        if pairs:
            lines += ["", "FlowDAgger against each baseline on the (task, seed) cells both ran: mean gain over the base, their difference "
                      "(flowdagger minus baseline), and in how many cells FlowDAgger's adapted SR is above, equal to or below the baseline's "
                      "(one evaluation episode is 0.04 of SR; 25-episode SRs near 0.5 are ±0.1):", "",
                      "| baseline | paired cells | flowdagger gain | baseline gain | difference | flowdagger above / equal / below |", "|---|---|---|---|---|---|", *pairs]
    if covered:
        lines += ["", "Learning curves: `method_comparison_generalist_curves.png` (mean over the seeds that finished, min/max shaded)."]
    if d.get("renamed"):
        lines += ["", "Columns named after the settings they ran with, not re-run: " + "; ".join(f"`{m}` {how}" for m, how in d["renamed"].items()) + "."]
    return "\n".join(lines)


def config(task: str, method: str, seed: int, *, episodes: int, eval_every: int, eval_episodes: int, base, run_dir: Path) -> ExperimentConfig:
    algorithm, algo = VARIANTS.get(method, (method, {}))
    return ExperimentConfig(task=task, algorithm=algorithm, algo=algo, seed=seed, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes,
                            base=base, progress=False, run_dir=str(run_dir))


def runner(method: str):
    """What runs a cell of ``method`` other than a ``Session``: SB3's SAC for ``dsrl_sb3``."""
    if method != "dsrl_sb3":
        return None
    from sb3_dsrl import run_sb3_cell

    return run_sb3_cell


def main() -> None:
    p = harness.parser(__doc__, "method-comparison")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, choices=METHODS)
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--eval-every", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=25)
    p.add_argument("--quick", action="store_true", help="2 tasks, 1 seed, 10 episodes, 10 evaluation episodes")
    p.add_argument("--keep-committed", action="store_true", help="run only --methods; every other column from the committed results json")
    p.add_argument("--finished-only", action="store_true", help="read finished runs back, run none (an unfinished cell is an error)")
    p.add_argument("--base", default="", help="a generalist task set (mt17): every task adapts that one base")
    p.add_argument("--available", action="store_true", help="with --base: a partial table from the finished cells, running none")
    args = harness.parse(p, smoke={"quick": True, "tasks": TASKS[:1], "methods": ["frozen", "flowdagger"]})
    if args.base:
        return generalist(args)
    tasks, seeds = args.tasks or (TASKS[:2] if args.quick else TASKS), args.seeds or ([0] if args.quick else [0, 1, 2])
    episodes = args.episodes or (10 if args.quick else 50)
    eval_every, eval_episodes = (5, 10) if args.quick else (args.eval_every, args.eval_episodes)
    name = "method_comparison" + ("_quick" if args.quick else "")
    grid = [((t, m, s), config(t, m, s, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes, base=harness.task_base(t),
                               run_dir=Path(args.runs) / f"{t}-{m}-e{episodes}-n{eval_episodes}-s{s}"), runner(m)) for t in tasks for s in seeds for m in args.methods]
    cells, missing = harness.sessions(grid, finished_only=args.finished_only)
    if missing:
        raise SystemExit(f"--finished-only: not finished: {missing}")
    stored = [{"task": t, "method": k, "runs": [harness.kept(m) for m in ms]} for (t, k), ms in cells.items()]
    if args.keep_committed:  # the re-run cells replace their committed ones; every other committed cell stays, each with its origin
        old = json.loads((harness.RESULTS / f"{name}.json").read_text())
        ends = sorted(harness.finished_at(m) for ms in cells.values() for m in ms)
        for c in stored:
            c["origin"] = f"re-run, cells finished {ends[0]} to {ends[-1]}, library commit {harness.commit()}"
        stored += [{**c, "origin": c.get("origin", f"run {old['machine']['date']}")} for c in old["cells"] if (c["task"], c["method"]) not in cells]
    payload = {"args": vars(args), "tasks": tasks, "seeds": seeds, "episodes": episodes, "cells": stored}
    harness.OUT.mkdir(parents=True, exist_ok=True)
    plot_curves({(c["task"], c["method"]): [r for r in c["runs"] if r["seed"] in seeds] for c in stored}, tasks, harness.OUT / f"{name}_curves.png")
    harness.write(name, payload)


def generalist(args) -> None:
    """The comparison on one shared generalist base (``--base``): cells run seed by seed, a partial table allowed."""
    from fdtorchrl.envs.conditioning import task_set
    from fdtorchrl.pretrain import PretrainConfig

    ts = task_set(args.base)
    tasks = args.tasks or [t for t in ts.tasks if ts.role(t) == "adapt"]
    seeds, episodes = args.seeds or [0, 1, 2], args.episodes or 50
    kept: dict[tuple, dict] = {}
    if args.keep_committed:  # a committed cell stands where this machine has no run
        old = json.loads((harness.RESULTS / "method_comparison_generalist.json").read_text())
        default = {"torch_threads": old["machine"]["torch_threads"], "origin": f"committed table of {old['machine']['date']}"}
        kept = {(c["task"], c["method"], r["seed"]): {**default, **r} for c in old["cells"] for r in c["runs"]}
    methods = [m for m in METHODS if m in args.methods or any(k[1] == m for k in kept)]
    all_seeds = sorted(set(seeds) | {k[2] for k in kept})
    cells: dict[tuple[str, str], list[dict]] = {}
    for seed in all_seeds:  # seed 0 across tasks first
        for task in tasks:
            for method in methods:
                cfg = config(task, method, seed, episodes=episodes, eval_every=args.eval_every, eval_episodes=args.eval_episodes, base=PretrainConfig(tasks=args.base),
                             run_dir=Path(args.runs) / f"{ts.name}-{task}-{method}-e{episodes}-n{args.eval_episodes}-s{seed}")
                run_now = not args.available and seed in seeds and method in args.methods and (task, method, seed) not in kept
                m = harness.session(cfg, log_line=f"{task} {method} seed {seed}: ", finished_only=not run_now, run=runner(method))
                if m is not None:
                    m = {**harness.kept(m), "torch_threads": m["settings"]["torch_threads"], "origin": f"finished {harness.finished_at(m)}"}
                m = m or kept.get((task, method, seed))
                if m is not None:
                    cells.setdefault((task, method), []).append(m)
    payload = {"args": vars(args), "tasks": tasks, "seeds": all_seeds, "episodes": episodes,
               "coverage": {"cells": sum(len(v) for v in cells.values()), "of": len(tasks) * len(methods) * len(all_seeds)},
               "cells": [{"task": t, "method": k, "runs": rs} for (t, k), rs in cells.items()]}
    if cells:
        harness.OUT.mkdir(parents=True, exist_ok=True)
        plot_curves(cells, [t for t in tasks if any(k[0] == t for k in cells)], harness.OUT / "method_comparison_generalist_curves.png")
    harness.write("method_comparison_generalist", payload, threads=harness.cell_threads(r for rs in cells.values() for r in rs))


if __name__ == "__main__":
    main()
