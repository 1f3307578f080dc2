"""Every method under imperfect operators: the mt17 generalist base, the operator models of operator_models.py.

    python benchmarks/operator_robustness.py --shard 0/2 &  python benchmarks/operator_robustness.py --shard 1/2   # two at a time
    python benchmarks/operator_robustness.py --available   # the table from the cells that finished, running none

A cell per (method, task, operator, seed): one main-job session on the frozen `mt17` base (base seed = the run's seed),
50 adaptation episodes, 25 fixed evaluation episodes every 10, with ``operator_model`` set to the model's parameters
(``operator_models.MODELS``). A method only meets the part of an operator model it uses, and a cell is keyed by what it
uses, so cells that would run the same session are one session: the DAgger methods (FlowDAgger, LoRA-DAgger,
Residual-DAgger) meet the whole model; SFT's offline demos meet only its action models (noise, bias, sloppy; under lag or
an early hand-back its demos are the perfect expert's); the frozen base and DSRL meet no operator (one cell per task and
seed, in every operator's row). Tasks: the six of the twelve adaptation tasks whose frozen base has the lowest success
rate in method_comparison_generalist.md (the most room). Cells resume; ``--shard i/n`` runs every n-th.

Operator burden, per cell: the operator's steps (policy-side takeovers; SFT: its demos' steps), the cumulative operator
steps at each evaluation, the steps at the first evaluation at SR >= 0.8 (``steps_to_0.8``, ``None``: not reached),
and the takeovers per episode.

A session this checkout has not run, but the committed ``results/operator_robustness.json`` holds (by its session
name), is taken from there and not run again, its ``origin`` naming the commit that table was written at: the cells
of a benchmark that takes longer than one machine's stay add up over fresh checkouts.
"""
from __future__ import annotations

import json
import statistics
from pathlib import Path

import harness
import torch
from operator_models import MODELS, measure

TASKS = ["assembly-v3", "soccer-v3", "hammer-v3", "pick-place-v3", "coffee-pull-v3", "hand-insert-v3"]
OPERATORS = ["perfect", "noise", "lag", "hand_back"]
METHODS = ["frozen", "sft", "lora_dagger", "residual_dagger", "dsrl", "flowdagger"]
ACTION_MODEL_KEYS = ("noise", "bias", "sloppy", "wobble", "wobble_period", "seed")  # what an offline demonstrator's actions meet
COLLECTS = {"frozen": "autonomous", "dsrl": "autonomous", "sft": "demonstration"}  # each adapter's ``collects``; the others: "intervention"
BASE = "mt17"
mean = statistics.mean


def params(operator: str) -> dict:
    return {} if operator == "perfect" else MODELS[operator][0]


def expert_sr(operator: str, tasks: list[str], *, episodes: int, runs: str, known: dict | None = None) -> dict:
    """The scripted expert's own SR under ``operator`` on each task, measured as operator_models.py does (its setup for the
    model: the expert driving alone, or taking over a random policy), a resumable cell per (operator, task). ``known``: the
    committed table's entry for ``operator``, whose per-task SR stands where this checkout has no cell (same episodes)."""
    spec, setup = MODELS["expert" if operator == "perfect" else operator]
    kept = known["per_task"] if known and known.get("episodes") == episodes and known.get("params") == spec else {}
    cell = lambda t: Path(runs) / "expert" / f"{operator}-{t}-e{episodes}.json"  # noqa: E731
    per_task = {t: kept[t] if t in kept and not cell(t).is_file() else harness.cell(cell(t), lambda t=t: {"sr": measure(t, spec, setup, episodes)})["sr"] for t in tasks}
    return {"params": spec, "setup": setup, "episodes": episodes, "expert_sr": mean(per_task.values()), "per_task": per_task}


def used_model(method: str, operator: str) -> dict:
    """The part of the operator model ``method``'s session meets (see the module's docstring)."""
    spec, collects = params(operator), COLLECTS.get(method, "intervention")
    if collects == "intervention":
        return spec
    if collects == "demonstration":
        return {k: v for k, v in spec.items() if k in ACTION_MODEL_KEYS}
    return {}


def config(task: str, method: str, operator: str, seed: int, *, episodes: int, runs: str):
    from fdtorchrl.experiment import ExperimentConfig
    from fdtorchrl.pretrain import PretrainConfig

    model = used_model(method, operator)
    tag = "-".join(f"{k}{v}" for k, v in sorted(model.items())).replace(" ", "") or "perfect"
    return ExperimentConfig(task=task, algorithm=method, seed=seed, episodes=episodes, eval_every=10, eval_episodes=25, base=PretrainConfig(tasks=BASE),
                            operator_model=model, progress=False, run_dir=str(Path(runs) / f"{BASE}-{task}-{method}-{tag}-e{episodes}-s{seed}"))


def committed_cells() -> tuple[dict[str, dict], str, dict]:
    """The cells of the committed table by session name, the commit it was written at, and its operators."""
    path = harness.RESULTS / "operator_robustness.json"
    if harness.SMOKE or not path.is_file():
        return {}, "", {}
    d = json.loads(path.read_text())
    drop = ("method", "task", "operator", "seed")
    return {c["session"]: {k: v for k, v in c.items() if k not in drop} for c in d["cells"] if "session" in c}, d["machine"]["commit"], d.get("operators", {})


def burden(m: dict, method: str) -> dict:
    """The operator's steps over the session, at each evaluation, to SR 0.8, and takeovers per episode, from the run directory."""
    from fdtorchrl.data.memmap import read_layout, read_rows

    run = Path(m["run_dir"])
    totals = {r["episode"]: r["totals"] for r in map(json.loads, (run / "episodes.jsonl").read_text().splitlines())}
    key = {"intervention": "intervened_steps", "demonstration": "env_steps"}.get(COLLECTS.get(method, "intervention"))  # a demonstrator drives every step
    steps = lambda e: totals[e][key] if e and key else 0  # noqa: E731
    curve = [[e["episode"], steps(e["episode"]), e["success_rate"]] for e in m["evaluations"]]
    takeovers = 0
    if key == "intervened_steps":  # a takeover starts where an episode's intervened flag turns on (the per-step stream, steps/)
        frames = next((run / "steps").glob("frames*"))
        rows = read_rows(frames, read_layout(frames)[1], m["totals"]["env_steps"])
        takeovers = takeover_starts(rows["intervened"].reshape(-1), rows["episode"].reshape(-1))
    return {"operator_steps": steps(max(totals)), "curve": curve, "steps_to_0.8": next((s for _, s, sr in curve if sr >= 0.8), None),
            "takeovers_per_episode": takeovers / max(1, len(totals))}


def takeover_starts(intervened: torch.Tensor, episode: torch.Tensor) -> int:
    """How many takeovers a per-step stream holds: steps where the operator acts and did not at the episode's step before."""
    before = torch.cat([torch.zeros(1, dtype=torch.bool), intervened[:-1] & (episode[1:] == episode[:-1])])
    return int((intervened & ~before).sum())


def plot(d: dict, path: Path) -> None:
    """SR against adaptation episodes (top) and against the operator's cumulative steps (bottom), one column per operator,
    one line per method: the mean over its cells at each evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ops = list(d["operators"])
    fig, axes = plt.subplots(2, len(ops), figsize=(3.2 * len(ops), 5.6), squeeze=False)
    for col, o in enumerate(ops):
        for m in d["methods"]:
            curves = [c["curve"] for c in d["cells"] if c["method"] == m and c["operator"] == o]
            if curves:
                n = min(map(len, curves))
                at = [[c[i] for c in curves] for i in range(n)]
                sr = [mean(p[2] for p in pts) for pts in at]
                line = axes[0][col].plot([pts[0][0] for pts in at], sr, marker="o", ms=3, label=m)[0]
                axes[1][col].plot([mean(p[1] for p in pts) for pts in at], sr, marker="o", ms=3, color=line.get_color())
        axes[0][col].set_title(o, fontsize=9)
        axes[0][col].set_xlabel("adaptation episodes")
        axes[1][col].set_xlabel("operator steps (cumulative)")
        for ax in axes[:, col]:
            ax.set_ylim(-0.02, 1.02)
    for ax in axes[:, 0]:
        ax.set_ylabel("success rate")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table(d: dict) -> str:
    cells, ops, methods = d["cells"], list(d["operators"]), d["methods"]
    at = {(c["method"], c["task"], c["operator"], c["seed"]): c for c in cells}
    total = len(d["tasks"]) * len(ops) * len(methods) * len(d["seeds"])
    lines = [f"# Every method under imperfect operators, on the `{BASE}` generalist base", "", __doc__.split("\n\n", 2)[2].strip(), "",
             f"{harness.coverage(len(cells), total)} ({len(d['tasks'])} tasks x {len(ops)} operators x {len(methods)} methods x seeds {d['seeds']}; "
             f"{d['sessions']} sessions, shared as above).", "",
             "Operators: each one's parameters, and the scripted expert's own SR under it on these tasks "
             f"({next(iter(d['operators'].values()))['episodes']} episodes per task, the setups of `operator_models.md`):", "",
             "| operator | params | setup | expert SR | " + " | ".join(t.removesuffix("-v3") for t in d["tasks"]) + " |",
             "|---|---|---|---|" + "---|" * len(d["tasks"])]
    lines += [f"| {o} | `{r['params']}` | {r['setup']} | {r['expert_sr']:.2f} | " + " | ".join(f"{v:.2f}" for v in r["per_task"].values()) + " |"
              for o, r in d["operators"].items()]
    lines += ["", "Mean gain over the frozen base (cells in brackets), per operator:", "", "| method | " + " | ".join(ops) + " |", "|---|" + "---|" * len(ops)]
    for m in methods:
        row = []
        for o in ops:
            g = [c["gain"] for c in cells if c["method"] == m and c["operator"] == o]
            row.append(f"{mean(g):+.2f} ({len(g)})" if g else "-")
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    ranks = []
    for o in ops:
        gains = {m: mean(g) for m in methods if (g := [c["gain"] for c in cells if c["method"] == m and c["operator"] == o])}
        if "flowdagger" in gains:
            ranks.append(f"{o} {1 + sum(v > gains['flowdagger'] for v in gains.values())} of {len(gains)}")
    lines += ["", "FlowDAgger's rank by mean gain (1: highest): " + (", ".join(ranks) or "-") + "."]
    imperfect = [c["gain"] for c in cells if c["method"] == "flowdagger" and c["operator"] != "perfect"]
    if imperfect:
        lines += ["", f"FlowDAgger's mean gain under the imperfect operators, over their {len(imperfect)} cells: {mean(imperfect):+.2f} (bar +0.20"
                  + ("" if len(cells) == total else "; not final until every cell ran") + ")."]
    lines += ["", "FlowDAgger against each method per operator, on the (task, seed) cells both ran: mean gain difference (flowdagger minus method) "
              "and its spread over those cells (min / max), and the mean difference per seed (over that seed's tasks):", "",
              "| operator | method | cells | difference | min / max | per seed |", "|---|---|---|---|---|---|"]
    for o in ops:
        for m in [x for x in methods if x != "flowdagger"]:
            both = [(s, at[("flowdagger", t, o, s)]["gain"] - c["gain"]) for (mm, t, oo, s), c in at.items() if mm == m and oo == o and ("flowdagger", t, o, s) in at]
            if both:
                diffs = [x for _, x in both]
                per_seed = ", ".join(f"s{s} {mean(x for ss, x in both if ss == s):+.2f}" for s in sorted({s for s, _ in both}))
                lines.append(f"| {o} | {m} | {len(both)} | {mean(diffs):+.2f} | {min(diffs):+.2f} / {max(diffs):+.2f} | {per_seed} |")
    perfect, others = "perfect", [o for o in ops if o != "perfect"]
    lines += ["", f"How much each method's gain changes from the `{perfect}` operator to each other one, on the (task, seed) cells it ran "
              "under both (paired: that operator's gain minus its gain under the reference; min / max over those cells):", "",
              "| method | " + " | ".join(others) + " |", "|---|" + "---|" * len(others)]
    for m in methods:
        row = []
        for o in others:
            pairs = [c["gain"] - at[(m, t, perfect, s)]["gain"] for (mm, t, oo, s), c in at.items() if mm == m and oo == o and (m, t, perfect, s) in at]
            row.append(f"{mean(pairs):+.2f} ({min(pairs):+.2f} / {max(pairs):+.2f}, {len(pairs)})" if pairs else "-")
        lines.append(f"| {m} | " + " | ".join(row) + " |")
    lines += ["", "Operator burden, per method and operator (means over cells): the operator's steps in the session, the steps until the first "
              "evaluation at SR >= 0.8 (over the cells that reached it; `reached`: how many did), takeovers per episode:", "",
              "| operator | method | operator steps | steps to SR 0.8 | reached | takeovers / episode |", "|---|---|---|---|---|---|"]
    for o in ops:
        for m in methods:
            cs = [c for c in cells if c["method"] == m and c["operator"] == o]
            if cs:
                hit = [c["steps_to_0.8"] for c in cs if c["steps_to_0.8"] is not None]
                lines.append(f"| {o} | {m} | {mean(c['operator_steps'] for c in cs):.0f} | {f'{mean(hit):.0f}' if hit else 'not reached'} | "
                             f"{len(hit)} of {len(cs)} | {mean(c['takeovers_per_episode'] for c in cs):.2f} |")
    return "\n".join([*lines, "", "Curves: `operator_robustness_curves.png` (SR against episodes, and against the operator's cumulative steps; mean over cells)."])


def main(argv=None) -> None:
    p = harness.parser(__doc__, "operator-robustness")
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--operators", nargs="+", default=OPERATORS, choices=["perfect", *MODELS])
    p.add_argument("--methods", nargs="+", default=METHODS)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--expert-episodes", type=int, default=20, help="episodes per task of the expert's own SR under each operator")
    p.add_argument("--shard", default="0/1", help="i/n: run every n-th session from the i-th (two processes: 0/2 and 1/2)")
    p.add_argument("--available", action="store_true", help="the table from the finished cells, running none")
    args = harness.parse(p, smoke={"tasks": TASKS[:1], "operators": ["perfect", "lag"], "methods": ["frozen", "flowdagger"], "seeds": [0], "episodes": 1, "expert_episodes": 1}, argv=argv)
    shard, of = map(int, args.shard.split("/"))
    keys = [(s, t, o, m) for s in args.seeds for t in args.tasks for o in args.operators for m in args.methods]  # seed 0 everywhere first
    configs = {k: config(k[1], k[3], k[2], k[0], episodes=args.episodes, runs=args.runs) for k in keys}
    order = list(dict.fromkeys(c.run_dir for c in configs.values()))  # each session once
    previous, at, known = committed_cells()
    done: dict[str, dict | None] = {}
    for n, run_dir in enumerate(order):
        cfg, name = next(c for c in configs.values() if c.run_dir == run_dir), Path(run_dir).name
        mine = not args.available and n % of == shard and name not in previous
        m = harness.session(cfg, log_line=f"[{n + 1}/{len(order)}] {name}: ", finished_only=not mine)
        if m:
            done[run_dir] = {**harness.kept(m), **burden(m, cfg.algorithm), "session": name, "origin": f"finished {harness.finished_at(m)}"}
        elif name in previous:
            kept_from = previous[name]["origin"] if previous[name]["origin"].startswith("kept from") else f"kept from the table of commit {at}"
            done[run_dir] = {**previous[name], "origin": kept_from}
        else:
            done[run_dir] = None
    cells = [{"method": m, "task": t, "operator": o, "seed": s, **done[configs[(s, t, o, m)].run_dir]} for (s, t, o, m) in keys if done[configs[(s, t, o, m)].run_dir]]
    operators = {o: expert_sr(o, args.tasks, episodes=args.expert_episodes, runs=args.runs, known=known.get(o)) for o in args.operators}
    payload = {"tasks": args.tasks, "operators": operators, "methods": args.methods, "seeds": args.seeds, "episodes": args.episodes,
               "sessions": len(order), "cells": cells}
    harness.OUT.mkdir(parents=True, exist_ok=True)
    plot(payload, harness.OUT / "operator_robustness_curves.png")
    harness.write("operator_robustness", payload, threads=1)


if __name__ == "__main__":
    main()
