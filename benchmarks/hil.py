"""FlowDAgger, DSRL and SFT on gym-hil's PandaPickCube, the operator inside the env (the info-key protocol).

    python benchmarks/hil.py                                       # 3 algorithms x 3 seeds
    python benchmarks/hil.py --algorithms flowdagger --seeds 0     # one cell
    python benchmarks/hil.py --finished-only                       # the table of the cells run so far

Each cell is one session on ``gym_hil/PandaPickCubeBase-v0`` (:mod:`fdtorchrl.envs.hil`, state observation):
the shared state base (:data:`_common.HIL_BASE`: flow matching from noisy scripted demos, chosen on held-out
initial states by ``benchmarks/hil_bases.py`` so that it leaves room and its own demos lie on its support; cached, the same base for every cell),
50 adaptation episodes, 25 fixed evaluation episodes (seed 10000) before and after. The operator is
``--operator`` (default ``env_scripted``: the scripted expert inside the training env, gated by the session's
gate, reporting ``info["is_intervention"]`` / ``info["teleop_action"]`` as gym-hil's HIL wrappers do, read
back through the env-reported operator; the evaluation episodes run without it). SFT trains on one scripted
demonstration per episode and DSRL on its own rollouts, so the operator enters FlowDAgger's cells alone;
``operator_steps`` counts the steps the operator drove. A finished cell is read back from its run directory
and a killed one resumes from its checkpoint. Writes benchmarks/results/hil.{md,json}.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import harness
import hil_bases
from _common import HIL_TASK, RESULTS, cell_threads, finished_run, quiet, run_cell, task_base, write

ALGORITHMS = ("flowdagger", "dsrl", "sft")
#: FlowDAgger with its inverted targets kept typical (``--variants``): projected onto ``||w*||^2 / d`` = 3, or dropped above it
VARIANTS = {"project3": {"project_noise_sq_norm": 3.0, "max_recon_error": None}, "drop3": {"max_noise_sq_norm": 3.0}}
#: the fields of ``hil.json``'s ``cells`` (``cells_detail`` holds each cell's session time, inversion counts and origin too)
CELL_FIELDS = ("algorithm", "seed", "base_sr", "adapted_sr", "gain", "operator_steps")
BAR = 0.25  # FlowDAgger's mean gain over the seeds, with the base in room (SR 0.15-0.85)
#: the bases the shared one was chosen from (settings over HIL_BASE's, measured by hil_bases.py on held-out states): the
#: first is the table's earlier base, the last the one chosen
BASE_CANDIDATES = ({"num_demos": 10, "action_noise": 0.3}, {"num_demos": 50, "action_noise": 0.5}, {"num_demos": 100, "action_noise": 0.5}, {"num_demos": 100, "action_noise": 0.7})


def cell_config(algorithm: str, seed: int, args, variant: str | None = None):
    from fdtorchrl.experiment import ExperimentConfig

    base = task_base(HIL_TASK)
    threshold = args.disagreement_threshold if algorithm == "flowdagger" else 0.5  # the gate runs in FlowDAgger's sessions alone: the others keep the default
    gap = "" if threshold == 0.5 else f"-d{threshold:g}"
    run_dir = Path(args.runs) / f"{algorithm}-{args.operator}{gap}-e{args.episodes}-n{args.eval_episodes}-s{seed}{'-' + variant if variant else ''}"
    return ExperimentConfig(task=HIL_TASK, algorithm=algorithm, seed=seed, base_seed=0, episodes=args.episodes, eval_every=args.episodes, eval_episodes=args.eval_episodes,
                            algo=VARIANTS[variant] if variant else {},
                            max_episode_steps=base.max_episode_steps, base=base, operator=args.operator, disagreement_threshold=threshold,
                            eval_in_background=False, run_dir=str(run_dir), progress=False, logger="", torch_threads=1)


def candidate_bases(args) -> list[dict]:
    """``hil_bases.measure`` of each of :data:`BASE_CANDIDATES`, kept as a cell; with ``--finished-only`` the committed
    table's measurement where this checkout has none, so that writing the table pretrains nothing."""
    path = RESULTS / "hil.json"
    committed = {json.dumps(b["settings"], sort_keys=True): b for b in json.loads(path.read_text()).get("bases", [])} if path.is_file() else {}
    out = []
    for b in BASE_CANDIDATES:
        cell = Path(args.runs) / "bases" / ("-".join(f"{k}{v}" for k, v in b.items()) + ".json")
        key = json.dumps(b, sort_keys=True)
        out.append(committed[key] if args.finished_only and key in committed and not cell.is_file() else harness.cell(cell, lambda b=b: hil_bases.measure(b)))
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--eval-episodes", type=int, default=25)
    p.add_argument("--operator", default="env_scripted", help="the session's operator (env_scripted: the scripted expert inside the env, the info-key protocol)")
    p.add_argument("--disagreement-threshold", type=float, default=1.0,
                   help="the gate's L2 action gap (1.0, the Lift recipe's: at the main job's 0.5 the operator took over at the first step of every episode)")
    p.add_argument("--variants", nargs="*", default=[], choices=sorted(VARIANTS), help="FlowDAgger with typical targets too, on the same seeds")
    p.add_argument("--runs", default="runs/benchmark-hil")
    p.add_argument("--finished-only", action="store_true", help="write the table of the cells that have finished; run none")
    args = p.parse_args()
    quiet()
    args.bases = candidate_bases(args)
    cells, runs = [], []
    total = (len(ALGORITHMS) + len(args.variants)) * len(args.seeds)
    for seed in args.seeds:
        for algorithm in args.algorithms:
            cfg = cell_config(algorithm, seed, args)
            if args.finished_only and finished_run(cfg) is None:
                continue
            m = run_cell(cfg, log_line=f"[{len(cells) + 1}/{total}] {algorithm} seed {seed}: ")
            runs.append(m)
            cells.append(cell_row(m, algorithm=algorithm, seed=seed))
            report(cells, runs, args, total)
    for variant in args.variants:
        for seed in args.seeds:
            m = run_cell(cell_config("flowdagger", seed, args, variant), log_line=f"flowdagger {variant} seed {seed}: ")
            runs.append(m)
            cells.append(cell_row(m, algorithm=f"flowdagger_{variant}", seed=seed))
            report(cells, runs, args, total)


def cell_row(m: dict, **ids) -> dict:
    """A cell of the table from a finished session's metrics: ``off_support``, the kept targets outside N(0, I)'s typical set."""
    t = m["totals"]
    return {**ids, "base_sr": m["base_sr"], "adapted_sr": m["adapted_sr"], "gain": m["gain"], "operator_steps": t.get("intervened_steps", 0),
            "session_s": m["wall_time_s"], "kept": t.get("kept", 0), "dropped": t.get("dropped", 0), "off_support": t.get("off_support", 0),
            **{k: m[k] for k in ("start_sr", "gain_over_start") if k in m}}  # DSRL: its untrained actor's SR, and its gain over that


def report(cells: list[dict], runs: list[dict], args, total: int) -> None:
    """``hil.{json,md}`` from the finished cells, with FlowDAgger's cells at the main job's gap and with the policy-side operator where they ran."""
    base_cfg = task_base(HIL_TASK)
    committed = json.loads((RESULTS / "hil.json").read_text()) if (RESULTS / "hil.json").is_file() else {}
    base = vars(base_cfg) | {"family": base_cfg.family}
    earlier = committed.get("earlier_bases", [])
    if committed and committed.get("base") != base:  # cells of another base are not this table's: kept apart, with where they ran
        old = [{k: v for k, v in c.items() if k not in ("origin", "kept_from")} for c in committed.get("cells_detail", committed["cells"])]  # a record, not this table's cells
        earlier = [*earlier, {"base": committed["base"], "cells": old, "date": committed["machine"]["date"], "commit": committed["machine"].get("commit")}]
        committed = {}
    ran = {(c["algorithm"], c["seed"]) for c in cells}
    stamp = f"kept from {committed['machine']['date']}" if committed else ""
    kept = [{**c, "origin": c.get("origin", stamp)} for c in committed.get("cells_detail", committed.get("cells", [])) if (c["algorithm"], c["seed"]) not in ran]
    cells = sorted(cells + kept, key=lambda c: (c["seed"], c["algorithm"]))
    payload = {"cells": [{k: c[k] for k in CELL_FIELDS} for c in cells], "cells_detail": cells, "task": HIL_TASK, "operator": args.operator, "base": base,
               "args": {k: v for k, v in vars(args).items() if k not in ("runs", "bases")}, "total": total,  # where the runs lie is this machine's business
               "bases": args.bases, "earlier_bases": earlier}
    if args.disagreement_threshold != 0.5:  # FlowDAgger at the main job's gap, where it ran: the setting this one replaced
        other = argparse.Namespace(**{**vars(args), "disagreement_threshold": 0.5})
        found = [(seed, m) for seed in args.seeds if (m := finished_run(cell_config("flowdagger", seed, other))) is not None]
        if found:
            payload["flowdagger_gap_0.5"] = [{"seed": seed, "base_sr": m["base_sr"], "adapted_sr": m["adapted_sr"], "gain": m["gain"],
                                              "operator_steps": m["totals"].get("intervened_steps", 0), "env_steps": m["totals"].get("env_steps", 0),
                                              "intervened_episodes": m["totals"].get("intervened_episodes", 0), "autonomous": m["totals"].get("autonomous", 0)} for seed, m in found]
    if args.operator != "scripted":  # the same FlowDAgger cells with the policy-side scripted operator, where they ran: does the protocol matter?
        other = argparse.Namespace(**{**vars(args), "operator": "scripted"})
        found = [(seed, m) for seed in args.seeds if (m := finished_run(cell_config("flowdagger", seed, other))) is not None]
        if found:
            payload["flowdagger_policy_side_operator"] = [{"seed": seed, "base_sr": m["base_sr"], "adapted_sr": m["adapted_sr"], "gain": m["gain"],
                                                           "operator_steps": m["totals"].get("intervened_steps", 0)} for seed, m in found]
    write("hil", payload, threads=cell_threads(runs))


def signed(x: float) -> str:
    """``x`` to two decimals with its sign, a mean that rounds to zero as +0.00."""
    return f"{round(x, 2) + 0.0:+.2f}"


def table(d: dict) -> str:
    """``hil.md`` from its json (``harness.render``)."""
    cells, a, base = d.get("cells_detail", d["cells"]), d["args"], d["base"]
    total = d.get("total", len(a["algorithms"]) * len(a["seeds"]))
    lines = [
        f"Coverage: {len(cells)} of {total} cells (algorithms {', '.join(dict.fromkeys(c['algorithm'] for c in cells))}; seeds {', '.join(map(str, a['seeds']))}).",
        "",
        f"FlowDAgger, DSRL and SFT on gym-hil's `{d['task']}` (state observation, 21 numbers), operator `{d['operator']}` "
        f"(FlowDAgger's disagreement gate at an L2 action gap of {a['disagreement_threshold']:.1f}, takeovers of 16 steps); "
        f"{a['episodes']} adaptation episodes, {a['eval_episodes']} fixed evaluation episodes (seed 10000) per point; one shared base "
        f"(flow matching, {base['num_demos']} noisy scripted demos, action noise {base['action_noise']}, base seed 0). "
        "`operator_steps`: the steps the operator drove in FlowDAgger's gated episodes (SFT's adaptation episodes are whole scripted "
        "demonstrations, one per episode, and DSRL's its own rollouts: neither is counted there). Command: `python benchmarks/hil.py`. "
        "Session times were taken on 2 cores shared with other jobs. `kept / off support`: FlowDAgger's inverted corrections kept, and of those the ones "
        "whose target lies outside N(0, I)'s typical set (||w*||²/d > 3; - where the cell predates the count).",
        "",
        "| algorithm | seed | base SR | adapted SR | gain | operator steps | kept / off support | session (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        inverted = f"{c['kept']} / {c['off_support']}" if "off_support" in c and c["algorithm"].startswith("flowdagger") else "-"
        lines.append(f"| {c['algorithm']} | {c['seed']} | {c['base_sr']:.2f} | {c['adapted_sr']:.2f} | {c['gain']:+.2f} | {c['operator_steps']} | {inverted} | {c['session_s']:.0f} |")
    lines += ["", "| algorithm | cells | mean base SR | mean adapted SR | mean gain | spread (sd) |", "|---|---|---|---|---|---|"]
    for alg in [*ALGORITHMS, *(f"flowdagger_{v}" for v in VARIANTS)]:
        mine = [c for c in cells if c["algorithm"] == alg]
        if mine:
            gains = [c["gain"] for c in mine]
            sd = statistics.stdev(gains) if len(gains) > 1 else 0.0
            lines.append(f"| {alg} | {len(mine)} | {statistics.mean(c['base_sr'] for c in mine):.2f} | {statistics.mean(c['adapted_sr'] for c in mine):.2f} | **{signed(statistics.mean(gains))}** | {sd:.2f} |")
    started = [c for c in cells if "start_sr" in c]
    if started:
        lines += ["", "DSRL's untrained actor (tanh-bounded noise, not the base's N(0, I)) is its own starting point, evaluated on the same episodes before "
                  "it learns: " + ", ".join(f"seed {c['seed']} {c['start_sr']:.2f} (gain over it {c['gain_over_start']:+.2f})" for c in started) + "."]
    fd = [c for c in cells if c["algorithm"] == "flowdagger"]
    if fd:
        gain, base_sr = statistics.mean(c["gain"] for c in fd), statistics.mean(c["base_sr"] for c in fd)
        met = gain >= BAR and 0.15 <= base_sr <= 0.85
        lines += ["", f"Bar: FlowDAgger's mean gain ≥ +{BAR:.2f} with the base in room (0.15-0.85): gain {gain:+.2f}, base {base_sr:.2f}: **{'met' if met else 'not met'}**"
                  + (f" ({len(fd)} of {len(a['seeds'])} seeds)." if len(fd) < len(a["seeds"]) else ".")]
    counted = [c for c in fd if "off_support" in c]
    if counted:
        lines += ["", f"Of the {sum(c['kept'] for c in counted)} corrections FlowDAgger kept, {sum(c['off_support'] for c in counted)} invert to noise outside "
                  "N(0, I)'s typical set (||w*||²/d > 3)."]
    variants = {v: [c["gain"] for c in cells if c["algorithm"] == f"flowdagger_{v}"] for v in VARIANTS}
    if any(variants.values()):
        lines += ["", "FlowDAgger with its targets kept typical: " + "; ".join(f"`flowdagger_{v}` {signed(statistics.mean(g))} ({len(g)} seeds)" for v, g in variants.items() if g) + "."]
    if d.get("bases"):
        lines += ["", "How the base was chosen (`python benchmarks/hil_bases.py SETTINGS`, on held-out initial states, seed 20000, never the evaluation "
                  "episodes): the frozen base's SR on 25 episodes, and where 8 fresh noisy demos of the same expert and noise, cut into chunks, invert through it "
                  "(median ||w*||²/d, and the share above 3; the base's own samples, for reference, invert near 1). A base that modelled its demos' spread puts "
                  "them near 1; one that memorised them needs noise far outside N(0, I) for any other chunk, a person's corrections included, so FlowDAgger "
                  "cannot steer to them. The base is the one with room (0.15-0.85) whose demos lie on its support:", "",
                  "| demos | action noise | held-out SR | demo chunks, median ‖w*‖²/d | share > 3 | own samples, median | used |", "|---|---|---|---|---|---|---|"]
        for b in d["bases"]:
            st = b["settings"]
            used = all(base.get(k) == v for k, v in st.items())
            lines.append(f"| {st['num_demos']} | {st['action_noise']} | {b['held_out_sr']:.2f} | {b['demo_sq_median']:.2f} | {b['demo_off_support']:.2f} | "
                         f"{b['sample_sq_median']:.2f} | {'**this table**' if used else ''} |")
    for e in d.get("earlier_bases", []):
        by = {alg: [c["gain"] for c in e["cells"] if c["algorithm"] == alg] for alg in dict.fromkeys(c["algorithm"] for c in e["cells"])}
        kept, off = sum(c.get("kept", 0) for c in e["cells"] if c["algorithm"] == "flowdagger"), sum(c.get("off_support", 0) for c in e["cells"] if c["algorithm"] == "flowdagger")
        lines += ["", f"An earlier base ({e['base']['num_demos']} demos, action noise {e['base']['action_noise']}; cells of {e['date']}, commit {e['commit']}), "
                  "mean gain per algorithm: " + ", ".join(f"{alg} {signed(statistics.mean(g))} ({len(g)})" for alg, g in by.items())
                  + f". {off} of the {kept} corrections FlowDAgger kept there lay off support: see that base's row above."]
    if d.get("flowdagger_gap_0.5"):
        lines += ["", "FlowDAgger with the main job's gate (L2 gap 0.5), same base and episodes, run first: the gate fired in the adaptation episodes counted "
                  "below and the operator drove most of their steps (takeovers of 16 steps; an expert episode is 11-20 steps), leaving FlowDAgger few "
                  "autonomous chunks; the gap above was chosen after these cells:", "",
                  "| seed | base SR | adapted SR | gain | operator steps / env steps | intervened episodes | autonomous chunks |", "|---|---|---|---|---|---|---|"]
        for c in d["flowdagger_gap_0.5"]:
            lines.append(f"| {c['seed']} | {c['base_sr']:.2f} | {c['adapted_sr']:.2f} | {c['gain']:+.2f} | {c['operator_steps']} / {c['env_steps']} | {c['intervened_episodes']} | {c['autonomous']} |")
        lines.append(f"| mean | | | **{statistics.mean(c['gain'] for c in d['flowdagger_gap_0.5']):+.2f}** | | | |")
    if d.get("flowdagger_policy_side_operator"):
        lines += ["", "Cross-check, not part of the table: FlowDAgger with the policy-side scripted operator (`--operator scripted`: the same expert and gate, "
                  "outside the env), same gap:", "", "| seed | base SR | adapted SR | gain | operator steps |", "|---|---|---|---|---|"]
        lines += [f"| {c['seed']} | {c['base_sr']:.2f} | {c['adapted_sr']:.2f} | {c['gain']:+.2f} | {c['operator_steps']} |" for c in d["flowdagger_policy_side_operator"]]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
