"""FlowDAgger against every baseline on the same collectors, envs and budget (paper Table 1, Fig. 3).

    python benchmarks/method_comparison.py --quick      # 2 tasks x 1 seed x 10 episodes, a few minutes per method
    python benchmarks/method_comparison.py              # 6 tasks x 7 methods x 3 seeds x 50 episodes
    python benchmarks/method_comparison.py --tasks assembly-v3 --methods flowdagger dsrl --seeds 0
    python benchmarks/method_comparison.py --methods dsrl dsrl_sb3 --keep-committed   # re-run two columns, keep the rest

Each (task, method, seed) cell is one main-job run (``dsrl_sb3``: stable-baselines3's
SAC on the same noise-space env, the cross-check of our DSRL) with the task's
shared base, the same operator and gate, the same adaptation budget and the
same fixed evaluation episodes. A finished cell is read back from its run
directory, so the benchmark resumes where it stopped. Writes
benchmarks/results/method_comparison[_quick].{md,json} and a learning-curve
PNG (mean over seeds, min/max shaded).

``--keep-committed`` re-runs only ``--methods`` and takes every other column's
cells from the committed ``results/method_comparison.json`` (a machine without
their run directories); the table says which columns were re-run when, with
which library commit, and whether the re-run cells' base evaluation matches
the kept ones' episode by episode. ``--finished-only`` builds the tables from finished runs without running
any (a partial table while cells still run elsewhere).

``--base mt17`` is the paper's regime (issue 14): every method adapts the *same* frozen
generalist base (``PretrainConfig(tasks="mt17")``, base seed = the run's seed) on each of
the twelve adaptation tasks, the task chosen by its one-hot; results go to
``method_comparison_generalist.{md,json}``. With ``--available`` the table is built from the
cells that finished (missing ones shown as ``-``, coverage stated) and no cell is run; with
``--keep-committed`` a cell the runs directory lacks is taken from the committed
``method_comparison_generalist.json`` instead of being run (another machine's cells stand).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import time
from pathlib import Path

from _common import RESULTS, cell_threads, finished_run, quiet, run_cell, task_base, write
from fdtorchrl.experiment import ExperimentConfig

TASKS = ["assembly-v3", "hammer-v3", "dial-turn-v3", "lever-pull-v3", "box-close-v3", "stick-push-v3"]
METHODS = ["frozen", "sft", "lora_dagger", "residual_dagger", "dsrl", "dsrl_sb3", "flowdagger", "flowdagger_nofilter", "flowdagger_drop3", "flowdagger_density"]
# columns that run a registered algorithm with other settings: name -> (algorithm, overrides)
VARIANTS = {
    # added after seed 0 showed the typicality filter dropping >50% of the corrections on the
    # 5-demo bases (lever-pull, stick-push); a labelled variant, not the default
    "flowdagger_nofilter": ("flowdagger", {"max_noise_sq_norm": None}),
    # the default before 2026-12-17 (drop ||w*||^2/d > 3): since then `flowdagger` keeps every target,
    # so `flowdagger_nofilter` is the default's settings and this column is the filter's
    "flowdagger_drop3": ("flowdagger", {"max_noise_sq_norm": 3.0}),
    # prior-preserving steering (issue 14): steers only near corrected states; on a generalist base this
    # column says what the gate costs on the task being adapted (prior_preservation.md says what it saves)
    "flowdagger_density": ("flowdagger", {"steer_gate": "density"}),
}
DEFAULT_METHODS = METHODS[:7]  # the variants' columns (`_nofilter`, `_drop3`, `_density`) run when named
RUN_FIELDS = ("seed", "base_sr", "adapted_sr", "gain", "evaluations", "totals", "wall_time_s")  # what a results json keeps of a run's metrics
CURVES = ["flowdagger", "flowdagger_nofilter", "flowdagger_drop3", "flowdagger_density", "residual_dagger", "dsrl", "dsrl_sb3"]


def run_method(cfg: ExperimentConfig, log_line: str, *, finished_only: bool = False) -> dict:
    if finished_only:
        saved = finished_run(cfg)
        if saved is None:
            raise SystemExit(f"--finished-only: no finished run with these settings in {cfg.run_dir}")
        return saved
    if cfg.algorithm == "dsrl_sb3":
        from sb3_dsrl import run_sb3_cell

        return run_sb3_cell(cfg, log_line=log_line)
    return run_cell(cfg, log_line=log_line)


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
        for method in CURVES:
            runs = cells.get((task, method))
            if not runs:
                continue
            episodes = [e["episode"] for e in runs[0]["evaluations"]]
            srs = [[r["evaluations"][i]["success_rate"] for r in runs] for i in range(len(episodes))]
            line = ax.plot(episodes, [statistics.mean(s) for s in srs], marker="o", ms=3, label=method)[0]
            ax.fill_between(episodes, [min(s) for s in srs], [max(s) for s in srs], color=line.get_color(), alpha=0.15)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("adaptation episodes")
        ax.set_ylim(-0.02, 1.02)
    for row in axes:
        row[0].set_ylabel("success rate")
    handles = {}  # every method drawn anywhere, in the last panel's legend
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    axes.flat[len(tasks) - 1].legend(list(handles.values()), list(handles), fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def verdicts(cells: dict, tasks: list[str], methods: list[str], avg: dict, base_avg: float) -> list[str]:
    """The issue's questions, answered from the table: FlowDAgger's gain and rank, DSRL against SB3's spread."""
    out = [""]
    baselines = [m for m in methods if not m.startswith("flowdagger")]
    for fd in [m for m in methods if m.startswith("flowdagger")]:
        above = [b for b in baselines if avg[fd] > avg[b]]
        below = [f"{b} ({avg[b]:.2f})" for b in baselines if avg[fd] <= avg[b]]
        out.append(f"- `{fd}`: mean gain over the base **{avg[fd] - base_avg:+.2f}**; above {len(above)} of {len(baselines)} baselines" + (f"; not above {', '.join(below)}" if below else ""))
    if "dsrl" in methods and "dsrl_sb3" in methods:
        inside = []
        for t in tasks:
            ours = statistics.mean(m["adapted_sr"] for m in cells[(t, "dsrl")])
            sb3 = [m["adapted_sr"] for m in cells[(t, "dsrl_sb3")]]
            inside.append(min(sb3) <= ours <= max(sb3))
            out.append(f"  - {t}: DSRL (ours) mean {ours:.2f}, SB3 SAC per seed {', '.join(f'{v:.2f}' for v in sb3)}: {'inside' if inside[-1] else 'outside'} its spread")
        out.insert(len(out) - len(tasks), f"- DSRL (ours) mean {avg['dsrl']:.2f} vs SB3 SAC {avg['dsrl_sb3']:.2f}; ours inside SB3's per-seed [min, max] on {sum(inside)} of {len(tasks)} tasks:")
    return out


def committed(name: str) -> tuple[dict, dict]:
    """The committed results' cells, ``(task, method) -> runs``, and where each came from."""
    path = RESULTS / f"{name}.json"
    if not path.is_file():
        raise SystemExit(f"--keep-committed: no committed results at {path}")
    old = json.loads(path.read_text())
    cells = {(c["task"], c["method"]): c["runs"] for c in old["cells"]}
    origin = {(c["task"], c["method"]): c.get("origin", f"run {old['machine']['date']}") for c in old["cells"]}
    return cells, origin


def library_commit() -> str:
    """The last commit that changed ``fdtorchrl/`` (with ``+dirty`` if it has uncommitted changes)."""
    root = Path(__file__).parent.parent
    git = ["git", "-C", str(root)]
    try:
        sha = subprocess.run([*git, "log", "-1", "--format=%h", "--", "fdtorchrl"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run([*git, "status", "--porcelain", "--", "fdtorchrl"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def rerun_notes(cells: dict, kept: dict, tasks: list[str], rerun: list[str], origin: dict, when: list[float]) -> list[str]:
    """What was re-run, when, with which code; whether the re-run cells adapted the same bases as the kept ones."""
    days = sorted({time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t)) for t in (min(when), max(when))})
    kept_from = sorted({origin[k] for k in kept if k[0] in tasks})
    out = [
        f"Columns {', '.join(f'`{m}`' for m in rerun)} re-run (cells finished {' to '.join(days)}), library code of commit `{library_commit()}`; "
        f"the other columns are the committed cells ({'; '.join(kept_from)}).",
    ]
    ref = next(m for m in METHODS if (tasks[0], m) in kept)
    diff = []
    for t in tasks:  # the base's evaluation, episode by episode: equal SR can hide another base
        old_base = {r["seed"]: r["evaluations"][0] for r in kept[(t, ref)]}
        for m in rerun:
            diff += [
                f"{t} seed {r['seed']} ({m}: SR {r['base_sr']:.2f} vs {old_base[r['seed']]['success_rate']:.2f})"
                for r in cells[(t, m)] if r["seed"] in old_base and r["evaluations"][0]["successes"] != old_base[r["seed"]]["successes"]
            ]
    n = sum(len(cells[(t, m)]) for t in tasks for m in rerun)
    if diff:
        out.append(
            f"The re-run cells' base evaluation (per-episode successes) differs from the kept cells' (`{ref}`) on {len(diff)} of {n} runs: {', '.join(diff)}. There the re-run cells adapted "
            "another base than the kept cells (pretrained on this machine from the same settings; see benchmarks/README.md on `PIPELINE_VERSION`): "
            "compare them with the kept columns by their gain over their own base (table below), not by SR."
        )
    else:
        out.append(f"The re-run cells' base evaluation (per-episode successes) equals the kept cells' (`{ref}`) on all {n} runs.")
    mean = statistics.mean
    out += ["", "| task | base of the re-run cells | " + " | ".join(f"{m} (Δ own base)" for m in rerun) + " |", "|---|---|" + "---|" * len(rerun)]
    for t in tasks:
        b = mean(r["base_sr"] for r in cells[(t, rerun[0])])
        out.append(f"| {t} | {b:.2f} | " + " | ".join(f"{mean(r['adapted_sr'] for r in cells[(t, m)]):.2f} ({mean(r['gain'] for r in cells[(t, m)]):+.2f})" for m in rerun) + " |")
    return out + [""]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, choices=METHODS)
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--eval-every", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=25)
    p.add_argument("--quick", action="store_true", help="2 tasks, 1 seed, 10 episodes, 10 evaluation episodes")
    p.add_argument("--runs", default="runs/benchmark-method-comparison")
    p.add_argument("--keep-committed", action="store_true", help="run only --methods; every other column from the committed results json (with --base: a cell not in --runs is taken from the committed json, not run)")
    p.add_argument("--finished-only", action="store_true", help="read finished runs back, run none (an unfinished cell is an error)")
    p.add_argument("--base", default="", help="a generalist task set (mt17): every task adapts that one base (issue 14)")
    p.add_argument("--available", action="store_true", help="with --base: a partial table from the finished cells, running none")
    args = p.parse_args()
    if args.base:
        return generalist(args)
    quick = args.quick
    tasks = args.tasks or (TASKS[:2] if quick else TASKS)
    seeds = args.seeds or ([0] if quick else [0, 1, 2])
    episodes = args.episodes or (10 if quick else 50)
    eval_every, eval_episodes = (5, 10) if quick else (args.eval_every, args.eval_episodes)
    name = "method_comparison" + ("_quick" if quick else "")
    kept, origin = committed(name) if args.keep_committed else ({}, {})
    quiet()
    cells: dict[tuple[str, str], list[dict]] = {}
    when: list[float] = []
    total, n = len(tasks) * len(args.methods) * len(seeds), 0
    for task in tasks:
        for seed in seeds:
            for method in args.methods:
                n += 1
                algorithm, algo = VARIANTS.get(method, (method, {}))
                cfg = ExperimentConfig(
                    task=task, algorithm=algorithm, algo=algo, seed=seed, episodes=episodes, eval_every=eval_every, eval_episodes=eval_episodes,
                    base=task_base(task), progress=False, run_dir=str(Path(args.runs) / f"{task}-{method}-e{episodes}-n{eval_episodes}-s{seed}"),
                )
                cells.setdefault((task, method), []).append(run_method(cfg, log_line=f"[{n}/{total}] {task} {method} seed {seed}: ", finished_only=args.finished_only))
                when.append((Path(cfg.run_dir) / "metrics.json").stat().st_mtime)
    methods = list(args.methods)
    notes: list[str] = []
    if args.keep_committed:
        others = {k: [r for r in v if r["seed"] in seeds] for k, v in kept.items() if k[1] not in args.methods}  # the table's seeds
        methods = [m for m in METHODS if m in args.methods or all((t, m) in others for t in tasks)]
        notes = rerun_notes(cells, others, tasks, list(args.methods), origin, when)
        if not quick and set(tasks) != set(TASKS):
            missing = [t for t in TASKS if t not in tasks]
            notes.insert(0, f"**Coverage: {len(tasks)} of {len(TASKS)} tasks.** The rows of {', '.join(missing)} are left out until their re-run cells finish "
                         "(their committed cells stay in the json, each with its `origin`).")
        stamp = f"re-run, cells finished by {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(max(when)))}, library commit {library_commit()}"
        origin = {**origin, **{k: stamp for k in cells}}
        stored = {**kept, **cells}  # the re-run cells replace their committed ones; every other committed cell stays
        cells = {**others, **cells}
    else:
        stored = cells

    mean = statistics.mean
    base_sr = {t: mean(m["base_sr"] for m in cells[(t, methods[0])]) for t in tasks}
    lines = [
        f"Every method adapts the task's frozen base from {episodes} additional episodes (SFT: {episodes} offline scripted demos), "
        f"seeds {seeds}, {eval_episodes} fixed evaluation episodes; success rate after adaptation, mean over seeds. **Bold**: best per task.",
        "",
        *notes,
        "| task | base | " + " | ".join(methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    means = {}
    for task in tasks:
        row = {k: mean(m["adapted_sr"] for m in cells[(task, k)]) for k in methods}
        means[task] = row
        best = max(row.values())
        lines.append(f"| {task} | {base_sr[task]:.2f} | " + " | ".join((f"**{v:.2f}**" if v == best else f"{v:.2f}") for v in row.values()) + " |")
    avg = {k: mean(means[t][k] for t in tasks) for k in methods}
    base_avg = mean(base_sr.values())
    lines.append("| **mean** | " + f"{base_avg:.2f} | " + " | ".join(f"{v:.2f}" for v in avg.values()) + " |")
    lines.append("| **Δ vs base** | | " + " | ".join(f"{v - base_avg:+.2f}" for v in avg.values()) + " |")
    lines += verdicts(cells, tasks, methods, avg, base_avg)
    lines += [
        "",
        "| method | wall time per run (s, mean) | env steps per run (adaptation) | gradient updates per run |",
        "|---|---|---|---|",
    ]
    for k in methods:
        runs = [m for t in tasks for m in cells[(t, k)]]
        lines.append(f"| {k} | {mean(m['wall_time_s'] for m in runs):.0f} | {mean(m['totals'].get('env_steps', 0) for m in runs):.0f} | {mean(m['totals'].get('updates', 0) for m in runs):.0f} |")
    plot_curves(cells, tasks, RESULTS / f"{name}_curves.png")
    lines += ["", f"Learning curves: `{name}_curves.png` (mean over seeds, min/max shaded)."]
    payload = {"args": vars(args), "tasks": tasks, "seeds": seeds, "episodes": episodes, "cells": [{"task": t, "method": k, "runs": [{x: m[x] for x in RUN_FIELDS} for m in ms]} for (t, k), ms in stored.items()]}
    if args.keep_committed:  # every committed cell stays in the json (other tasks too), each saying where it came from
        for c in payload["cells"]:
            c["origin"] = origin[(c["task"], c["method"])]
    write(name, payload, "\n".join(lines))


def generalist(args) -> None:
    """The comparison on one shared generalist base (``--base``): cells run seed by seed, a partial table allowed."""
    from fdtorchrl.envs.conditioning import task_set
    from fdtorchrl.pretrain import PretrainConfig

    ts = task_set(args.base)
    tasks = args.tasks or [t for t in ts.tasks if ts.role(t) == "adapt"]
    seeds, episodes, eval_episodes = args.seeds or [0, 1, 2], args.episodes or 50, args.eval_episodes
    quiet()
    kept = committed_generalist() if args.keep_committed else {}
    # the table covers every committed cell too, so running a few cells never drops the others from the json
    all_methods = [m for m in METHODS if m in args.methods or any(k[1] == m for k in kept)]
    all_seeds = sorted(set(seeds) | {k[2] for k in kept})
    cells: dict[tuple[str, str], list[dict]] = {}
    n_kept = 0
    order = [(seed, task, method) for seed in all_seeds for task in tasks for method in all_methods]  # seed 0 across tasks first
    for n, (seed, task, method) in enumerate(order, 1):
        algorithm, algo = VARIANTS.get(method, (method, {}))
        cfg = ExperimentConfig(
            task=task, algorithm=algorithm, algo=algo, seed=seed, episodes=episodes, eval_every=args.eval_every, eval_episodes=eval_episodes,
            base=PretrainConfig(tasks=args.base), progress=False, run_dir=str(Path(args.runs) / f"{ts.name}-{task}-{method}-e{episodes}-n{eval_episodes}-s{seed}"),
        )
        m = finished_run(cfg)
        if m is None and (task, method, seed) in kept:  # not on this machine: the committed cell stands, not re-run
            m, n_kept = kept[(task, method, seed)], n_kept + 1
        elif m is None and not args.available and seed in seeds and method in args.methods:
            m = run_method(cfg, log_line=f"[{n}/{len(order)}] {task} {method} seed {seed}: ")
        if m is not None:
            cells.setdefault((task, method), []).append(m)
    mean = statistics.mean
    seeds = all_seeds
    methods = [m for m in all_methods if any((t, m) in cells for t in tasks)]
    covered = [t for t in tasks if any((t, m) in cells for m in methods)]
    runs_of = {m: {(t, r["seed"]): r for (t, mm), rs in cells.items() if mm == m for r in rs} for m in methods}
    base_of = {c: r["base_sr"] for m in methods for c, r in runs_of[m].items()}  # every run of a (task, seed) evaluates the same base on the same episodes
    base_sr = {t: mean(v for (tt, _), v in base_of.items() if tt == t) for t in covered}  # each seed counts once, however many methods ran it
    n_cells, n_all = sum(len(v) for v in cells.values()), len(tasks) * len(all_methods) * len(seeds)
    lines = [
        f"Every method adapts the same frozen `{args.base}` generalist base (base seed = run seed) on each task from {episodes} episodes "
        f"(SFT: {episodes} scripted demos), {eval_episodes} fixed evaluation episodes; success rate after adaptation, mean over the seeds that finished "
        f"(in brackets when fewer than {len(seeds)}). `base`: the frozen base's SR, mean over the seeds that ran. `flowdagger` is the library's "
        "default (every inverted target kept, `max_noise_sq_norm=None`); `flowdagger_drop3` drops targets with ||w*||^2/d > 3, the default before "
        "2026-12-17; `flowdagger_density` is the default with the density gate (`steer_gate=\"density\"`: steers only near corrected states, "
        "else N(0, I); `prior_preservation.md`). Per-seed values: the json's `cells[].runs`.",
        "",
        f"**Coverage: {n_cells} of {n_all} (task, method, seed) cells** ({len(tasks)} tasks x {len(all_methods)} methods x seeds {seeds}); `-`: not run."
        + (f" {n_kept} cells are the committed results' (their run directories were not on the machine that wrote this table; each names its source in the json's `origin`)." if n_kept else ""),
        "",
        "| task | base | " + " | ".join(methods) + " |",
        "|---|---|" + "---|" * len(methods),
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
                  + ", ".join(f"{m} {mean(runs_of[m][c]['adapted_sr'] for c in common):.2f}" for m in methods)
                  + f" (base {mean(runs_of[methods[0]][c]['base_sr'] for c in common):.2f})."]
    if "flowdagger" in methods:  # where it ranks: against each method on the (task, seed) cells both ran
        by_seed = {m: {c: r["gain"] for c, r in runs_of[m].items()} for m in methods}
        pairs = []
        for other in [m for m in methods if m != "flowdagger"]:
            both = sorted(by_seed["flowdagger"].keys() & by_seed[other].keys())
            if both:
                fd, ot = mean(by_seed["flowdagger"][c] for c in both), mean(by_seed[other][c] for c in both)
                ahead = sum(by_seed["flowdagger"][c] > by_seed[other][c] for c in both)
                tied = sum(by_seed["flowdagger"][c] == by_seed[other][c] for c in both)
                pairs.append(f"| {other} | {len(both)} ({len({t for t, _ in both})} tasks) | {fd:+.2f} | {ot:+.2f} | {fd - ot:+.2f} | {ahead} / {tied} / {len(both) - ahead - tied} |")
        if pairs:
            lines += ["", "FlowDAgger against each baseline on the (task, seed) cells both ran: mean gain over the base, their difference "
                      "(flowdagger minus baseline), and in how many cells FlowDAgger's adapted SR is above, equal to or below the baseline's "
                      "(one evaluation episode is 0.04 of SR; 25-episode SRs near 0.5 are ±0.1):", "",
                      "| baseline | paired cells | flowdagger gain | baseline gain | difference | flowdagger above / equal / below |", "|---|---|---|---|---|---|", *pairs]
    stored = {k: [stored_run(m) for m in ms] for k, ms in cells.items()}
    payload = {"args": vars(args), "tasks": tasks, "seeds": seeds, "episodes": episodes, "coverage": {"cells": n_cells, "of": n_all},
               "cells": [{"task": t, "method": k, "runs": rs} for (t, k), rs in stored.items()]}
    if covered:
        plot_curves(cells, covered, RESULTS / "method_comparison_generalist_curves.png")
        lines += ["", "Learning curves: `method_comparison_generalist_curves.png` (mean over the seeds that finished, min/max shaded)."]
    write("method_comparison_generalist", payload, "\n".join(lines), threads=cell_threads(r for rs in stored.values() for r in rs))


def stored_run(m: dict) -> dict:
    """What the generalist json keeps of a run's metrics (or of a committed cell, which is that already)."""
    out = {x: m[x] for x in RUN_FIELDS}
    out["torch_threads"] = m["torch_threads"] if "torch_threads" in m else m["settings"]["torch_threads"]
    if "origin" in m:
        out["origin"] = m["origin"]
    else:  # a run read from its directory: when it finished
        out["origin"] = "finished " + time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime((Path(m["run_dir"]) / "metrics.json").stat().st_mtime))
    return out


def committed_generalist() -> dict[tuple[str, str, int], dict]:
    """The committed generalist cells, ``(task, method, seed) -> run``; older cells get the table's torch threads and date."""
    path = RESULTS / "method_comparison_generalist.json"
    if not path.is_file():
        raise SystemExit(f"--keep-committed: no committed results at {path}")
    old = json.loads(path.read_text())
    default = {"torch_threads": old["machine"]["torch_threads"], "origin": f"committed table of {old['machine']['date']}"}
    return {(c["task"], c["method"], r["seed"]): {**default, **r} for c in old["cells"] for r in c["runs"]}


if __name__ == "__main__":
    main()
