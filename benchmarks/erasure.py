"""Why ungated FlowDAgger erases the mt17 base's held-out skills (``prior_preservation.md``: -0.87), and tests of the why.

    python benchmarks/erasure.py                 # every cell, then the table (a finished cell is read back)
    python benchmarks/erasure.py --table-only    # the table from the finished cells
    python benchmarks/erasure.py --runs-of ungated --deployments as_is frozen   # some cells (run two of these at once)

FlowDAgger adapts the mt17 generalist base on hammer for 50 episodes, ungated (``prior_preservation.py``'s
``flowdagger`` cell), then its noise policy is deployed on hammer and the five held-out tasks (25 fixed
episodes each, :func:`fdtorchrl.generalist.evaluate_tasks`) as it is and with its output changed:
projected onto ``||w||^2/d <= 1`` (the N(0, I) typical norm), or the same norm in a fresh random direction.
At the states it visits, the script measures the noise policy's ``||w||^2/d``, how much the noise moves the
base's chunk (the RMS of ``d chunk / d w``, by central differences, in env action units per unit of noise),
the chunk's shift from the ``w = 0`` chunk, and how much of the output the task one-hot decides. The
same runs on a base pretrained from demos with less action noise (0.05 instead of 0.2), and with
FlowDAgger's target projection (``project_noise_sq_norm=1``), say whether the explanation predicts.
Each finished cell is a json file under ``--runs``/cells.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch

from _common import quiet, run_cell, write
from fdtorchrl import keys
from fdtorchrl.envs.conditioning import HELD_OUT_TASKS
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.generalist import evaluate_tasks
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.steered import SteeredPolicy
from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

TASK, TASKS = "hammer-v3", ["hammer-v3", *HELD_OUT_TASKS]
# run name: (the base's demo action noise, FlowDAgger's overrides); every run is ungated
RUNS = {"ungated": (0.2, {}), "ungated_target_projection": (0.2, {"project_noise_sq_norm": 1.0}), "ungated_low_noise_base": (0.05, {})}
# deployment name: how the trained noise policy's output is changed before the base samples with it
DEPLOYMENTS = {"ungated": ["as_is", "frozen", "projected", "random_direction"], "ungated_target_projection": ["as_is"], "ungated_low_noise_base": ["as_is", "frozen", "projected"]}
STATES = 500  # visited states per task the mechanism is measured on


def run_config(name: str, runs: Path, seed: int) -> ExperimentConfig:
    noise, algo = RUNS[name]
    return ExperimentConfig(
        task=TASK, algorithm="flowdagger", algo={"steer_gate": "always", **algo}, seed=seed, episodes=50, eval_every=50, eval_episodes=25,
        base=PretrainConfig(tasks="mt17", action_noise=noise), progress=False, run_dir=str(runs / f"{name}-s{seed}"),
    )


class Deployed(torch.nn.Module):
    """The noise policy's ``w``, changed by ``how``, keeping each observation it was asked about in ``seen``."""

    def __init__(self, net, noise_shape, how: str, seen: list):
        super().__init__()
        self.net, self.how, self.seen = net, how, seen
        self.draw = StandardNormalNoise(noise_shape, generator=torch.Generator().manual_seed(0))  # reseeded per task by evaluate_tasks
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td):
        obs = td.get(keys.OBS)
        w = self.net(obs)
        norm = w.flatten(1).norm(dim=1).clamp_min(1e-12).view(-1, 1, 1)
        if self.how == "projected":  # onto ||w||^2 / d <= 1
            w = w * (w[0].numel() ** 0.5 / norm).clamp(max=1.0)
        elif self.how == "random_direction":
            g = self.draw(td.clone(False)).get(keys.NOISE)
            w = g * norm / g.flatten(1).norm(dim=1).view(-1, 1, 1)
        self.seen.append(obs.clone())
        td.set(keys.NOISE, w)
        return td


@torch.no_grad()
def mechanism(base, net, obs: torch.Tensor, hammer_onehot: torch.Tensor, eps: float = 1e-2) -> dict:
    """At ``obs``: ``||w||^2/d`` of the noise policy, the RMS of ``d chunk / d w`` at ``w`` and at N(0, I) draws,
    the RMS shift of the chunk from ``w = 0``'s, and the share of ``w`` the task one-hot changes."""
    cond = base.encode(obs)
    w = net(obs)
    d = w[0].numel()

    def chunk(noise):
        return base.decode(base.sample_from_cond(cond, noise), cond).flatten(1)

    def gain(at):  # ||J||_F / sqrt(d_out): the RMS change of a chunk entry when w moves by a random step of typical size (||dw||^2/d = 1)
        cols = []
        for i in range(d):
            e = torch.zeros(d)
            e[i] = eps
            cols.append((chunk(at + e.view(at.shape[1:])) - chunk(at - e.view(at.shape[1:]))) / (2 * eps))
        jac = torch.stack(cols, -1)  # [N, d_out, d]
        return jac.pow(2).sum(2).mean(1).sqrt()  # a base that learned a + sigma * w gives sigma

    fed = obs.clone()
    fed[:, -hammer_onehot.numel():] = hammer_onehot
    q = w.flatten(1).pow(2).mean(1)
    out = {
        "sq_norm_per_dim": q, "gain_at_w": gain(w), "gain_at_gaussian": gain(torch.randn(w.shape, generator=torch.Generator().manual_seed(0))),
        "shift_from_zero": (chunk(w) - chunk(torch.zeros_like(w))).pow(2).mean(1).sqrt(),
        "onehot_share": (w - net(fed)).flatten(1).norm(dim=1) / w.flatten(1).norm(dim=1).clamp_min(1e-12),
    }
    summary = {k: v.median().item() for k, v in out.items()}
    summary["atypical"] = (q > 3).double().mean().item()
    summary["mean_w"] = w.flatten(1).mean(0).tolist()  # where on the sphere it points, compared across tasks in the table
    return summary


def cell(runs: Path, name: str, seed: int, how: str) -> dict:
    """One deployment (``"frozen"``: the base's own N(0, I) draws) of run ``name``'s noise policy on every task; one json file."""
    path = runs / "cells" / f"{name}-s{seed}-{how}.json"
    if path.is_file():
        return json.loads(path.read_text())
    from fdtorchrl.runs import load_run

    cfg = run_config(name, runs, seed)
    out = {"run": name, "seed": seed, "deployment": how, "demo_action_noise": RUNS[name][0], "algo": RUNS[name][1], "sr": {}, "mechanism": {}}
    if how == "frozen":  # the base alone: no adaptation run needed
        base, noise_policy = load_or_pretrain(cfg.base_config(), progress=False).freeze(), None
    else:
        metrics = run_cell(cfg, log_line=f"{name} seed {seed}: ")
        base, noise_policy, _ = load_run(cfg.run_dir)  # the run's own copy of its base
        out.update(session_base_sr=metrics["base_sr"], session_adapted_sr=metrics["adapted_sr"], totals=metrics["totals"], wall_time_s=metrics["wall_time_s"])
    tasks = HELD_OUT_TASKS if how == "random_direction" else TASKS
    for task in tasks:
        seen: list = []
        actor = None if noise_policy is None else SteeredPolicy(base, Deployed(noise_policy.module, base.noise_shape, how, seen))
        successes = evaluate_tasks(cfg, base, [task], actor=actor)[task]
        out["sr"][task] = sum(successes) / len(successes)
        if how == "as_is":
            states = torch.cat(seen)
            states = states[torch.randperm(len(states), generator=torch.Generator().manual_seed(seed))[:STATES]]
            out["mechanism"][task] = mechanism(base, noise_policy.module, states, cfg.base_conditioning())
    print(f"{name} seed {seed} {how}: " + ", ".join(f"{t.removesuffix('-v3')} {v:.2f}" for t, v in out["sr"].items()), flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out))
    return out


def held_mean(sr: dict) -> float:
    return statistics.mean(sr[t] for t in HELD_OUT_TASKS)


def table(d: dict) -> str:
    """``erasure.md`` from its json (``harness.render``)."""
    cells = d["cells"]
    short = [t.removesuffix("-v3") for t in TASKS]
    frozen = {(c["demo_action_noise"], c["seed"]): c["sr"] for c in cells if c["deployment"] == "frozen"}
    lines = [
        f"Ungated FlowDAgger (`steer_gate=\"always\"`) adapts the mt17 generalist base on `{TASK}` for 50 episodes; its noise policy is then "
        "deployed on hammer and the 5 held-out tasks, 25 fixed episodes each (the frozen base's initial states and per-task seeding). "
        "`as_is`: the trained output; `projected`: scaled onto ||w||^2/d <= 1 where larger; `random_direction`: the same norm in a fresh N(0, I) "
        "direction at every chunk; `frozen`: the base's own N(0, I) draws. Base demo noise: the std of the Gaussian noise on the pretraining demos' "
        "actions (the library's default 0.2). Δ: held-out mean minus the frozen base's (same base, same episodes); hammer gain likewise.",
        "", "| run | base demo noise | deployment | " + " | ".join(short) + " | held-out Δ | hammer gain |", "|---|---|---|" + "---|" * len(TASKS) + "---|---|",
    ]
    for c in cells:
        sr, fz = c["sr"], frozen.get((c["demo_action_noise"], c["seed"]))
        delta = f"{held_mean(sr) - held_mean(fz):+.2f}" if fz and c["deployment"] != "frozen" else "-"
        gain = f"{sr[TASK] - fz[TASK]:+.2f}" if fz and TASK in sr and c["deployment"] != "frozen" else "-"
        lines.append(f"| {c['run']} s{c['seed']} | {c['demo_action_noise']} | {c['deployment']} | " + " | ".join(f"{sr[t]:.2f}" if t in sr else "-" for t in TASKS)
                     + f" | {delta} | {gain} |")
    lines += [
        "", "At 500 states each `as_is` deployment visited per task, medians: ||w||^2/d of the noise policy (N(0, I): 1; in brackets the share above 3); "
        "gain: the RMS change of a chunk entry (env action units) when w moves by a random step of typical size (||dw||^2/d = 1), at w and at N(0, I) "
        "draws (a base that learned a + sigma * w gives sigma); shift: the RMS change of the chunk from the w = 0 chunk's; one-hot share: "
        "||pi(s) - pi(s with hammer's one-hot)|| / ||pi(s)||; cos: between the mean w on the task's states and on hammer's.",
        "", "| run | task | ||w||^2/d | gain at w | gain at N(0, I) | shift from w=0 | one-hot share | cos(mean w, hammer's) |", "|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        mech = c["mechanism"]
        for t, m in mech.items():
            cos = torch.nn.functional.cosine_similarity(torch.tensor(m["mean_w"]), torch.tensor(mech[TASK]["mean_w"]), dim=0).item() if TASK in mech else float("nan")
            lines.append(f"| {c['run']} s{c['seed']} | {t.removesuffix('-v3')} | {m['sq_norm_per_dim']:.2f} ({m['atypical']:.0%}) | {m['gain_at_w']:.3f} | "
                         f"{m['gain_at_gaussian']:.3f} | {m['shift_from_zero']:.3f} | {m['onehot_share']:.2f} | {cos:.2f} |")
    walls = sorted({round(c["wall_time_s"]) for c in cells if "wall_time_s" in c})
    lines += ["", f"Seeds: {sorted({c['seed'] for c in cells})}; each adaptation session took {', '.join(f'{w} s' for w in walls)} on shared cores under load "
              "(other jobs beside it), so no timing here is a speed claim."]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--runs-of", nargs="+", default=list(RUNS), choices=list(RUNS), dest="names")
    p.add_argument("--deployments", nargs="+", default=None, help="only these deployments of each run (default: all of DEPLOYMENTS)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--runs", default="runs/benchmark-erasure")
    p.add_argument("--table-only", action="store_true")
    args = p.parse_args()
    quiet()
    torch.set_num_threads(1)
    runs = Path(args.runs)
    if not args.table_only:
        for seed in args.seeds:
            for name in args.names:
                for how in [h for h in DEPLOYMENTS[name] if args.deployments is None or h in args.deployments]:
                    cell(runs, name, seed, how)
    cells = [json.loads(f.read_text()) for seed in args.seeds for name in RUNS for how in DEPLOYMENTS[name] if (f := runs / "cells" / f"{name}-s{seed}-{how}.json").is_file()]
    write("erasure", {"task": TASK, "held_out_tasks": list(HELD_OUT_TASKS), "cells": cells})


if __name__ == "__main__":
    main()
