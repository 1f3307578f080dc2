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

    python benchmarks/lift_ddim.py --diagnose RUN_DIR [RUN_DIR ...] [--fixed-noise]

prints, per finished cell, what its takeovers, corrections, targets and noise policy look like (:func:`diagnose`;
``--fixed-noise``: also the frozen base's SR with w = 0).
"""
from __future__ import annotations

import json
from pathlib import Path
from statistics import mean

import harness
import torch
from tensordict import TensorDict

from fdtorchrl import keys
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


def q(x: torch.Tensor) -> str:
    x = x.double().flatten()
    if x.numel() == 0:
        return "-"
    qs = torch.quantile(x, torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)).tolist()
    return f"p10 {qs[0]:.3g} / p50 {qs[1]:.3g} / p90 {qs[2]:.3g}"


@torch.no_grad()
def diagnose(run_dir: Path, *, fixed_noise: bool) -> dict:
    """What a finished session's takeovers, corrections, targets and noise policy look like (``--diagnose``; reads, writes nothing).

    Where the takeovers start (episode step, which action dimension made the gap); how the stored corrections invert
    (reconstruction error, ``||w*||^2 / d``, which the filters drop, by phase and step); per action dimension how far
    the projected typical target lands from the expert chunk; what the noise policy outputs on the states the policy
    visited by itself, against N(0, I) draws. Training episodes only, never evaluation seeds.
    """
    from fdtorchrl.operators.scripted import LiftExpert
    from fdtorchrl.session import Session

    session = Session.open(run_dir, progress=False)
    try:
        ad, base = session.adapter, session.base
        out: dict = {"run": run_dir.name}
        raw = ad.corrections[:]
        obs, chunks, proposed = raw.get(keys.OBS), raw.get(keys.EXPERT_CHUNK), raw.get(keys.PROPOSED_ACTION)
        ep, step = raw.get(keys.EPISODE), raw.get(keys.STEP)
        n = chunks.shape[0]
        out["corrections"] = n
        # takeover starts: the first chunk of each episode starts at the gate's step
        first = torch.tensor([int((ep == e).nonzero()[0]) for e in ep.unique()])
        gap = (proposed[first, 0] - chunks[first, 0]).abs()
        out["takeover_step"] = q(step[first].float())
        out["takeover_gap_arm_l2"] = q(gap[:, :3].norm(dim=-1))
        out["takeover_gap_gripper"] = q(gap[:, 3])
        out["takeover_gripper_share"] = float((gap[:, 3] ** 2 / gap.pow(2).sum(-1).clamp_min(1e-12)).mean())
        out["takeover_gripper_flip"] = float((gap[:, 3] > 1.0).float().mean())
        # invert every correction with the run's inversion, nothing dropped
        td = raw.clone()
        ad.inversion.invert(td)
        err, sq, conv = td.get(keys.RECON_ERROR), td.get(keys.NOISE_SQ_NORM), td.get(keys.INV_CONVERGED)
        cfg = ad.config
        drop_sq = sq > cfg.max_noise_sq_norm if cfg.max_noise_sq_norm is not None else torch.zeros(n, dtype=torch.bool)
        drop_err = err > cfg.max_recon_error if cfg.max_recon_error is not None else torch.zeros(n, dtype=torch.bool)
        out["recon_error"] = q(err)
        out["noise_sq_norm"] = q(sq)
        out["converged"] = float(conv.float().mean())
        out["atypical_frac"] = float((sq > 3).float().mean())
        out["dropped_frac"] = float((drop_sq | drop_err).float().mean())
        out["dropped_recon_only_frac"] = float((drop_err & ~drop_sq).float().mean())
        grip = chunks[..., 3]
        phases = {"gripper open (approach)": (grip < 0).all(-1), "gripper switches": (grip < 0).any(-1) & (grip > 0).any(-1), "gripper closed (grasp/lift)": (grip > 0).all(-1)}
        out["by_phase"] = {k: {"n": int(m.sum()), "atypical": float((sq[m] > 3).float().mean()) if m.any() else None, "sq_norm_p50": float(sq[m].median()) if m.any() else None} for k, m in phases.items()}
        edges = [0, 10, 20, 30, 40, 60, 80]
        out["by_step"] = {f"{a}-{b}": {"n": int(((step >= a) & (step < b)).sum()), "atypical": float((sq[(step >= a) & (step < b)] > 3).float().mean()) if ((step >= a) & (step < b)).any() else None} for a, b in zip(edges[:-1], edges[1:])}
        # per dimension: where the typical (radially projected to ||w||^2/d = 3) target lands
        w = td.get(keys.NOISE_TARGET)
        proj = w * (3.0 / sq.clamp_min(1e-30)).clamp(max=1.0).sqrt()[:, None, None]
        recon = base.sample(obs, proj.float())
        dim_err = (recon - chunks).pow(2).mean(1)  # [N, A]
        out["projected_dim_mse"] = {name: float(dim_err[sq > 3, i].mean()) if (sq > 3).any() else None for i, name in enumerate(["x", "y", "z", "gripper"])}
        # what the base proposes from N(0, I) at the correction states, per dimension
        g = torch.Generator().manual_seed(123)
        rand = base.sample(obs, torch.randn(chunks.shape, generator=g))
        out["random_noise_dim_mse_at_corrections"] = {name: float((rand - chunks)[..., i].pow(2).mean()) for i, name in enumerate(["x", "y", "z", "gripper"])}
        # the noise policy on the states the policy visited by itself
        auto = ad.buffers.autonomous[: len(ad.buffers.autonomous)] if len(ad.buffers.autonomous) else None
        expert = LiftExpert()
        for name, states in (("autonomous states", None if auto is None else auto.get(keys.OBS)), ("correction states", obs)):
            if states is None:
                continue
            pi = ad.deployed(TensorDict({keys.OBS: states}, batch_size=[states.shape[0]])).get(keys.NOISE)
            d = pi[0].numel()
            a_pi = base.sample(states, pi)
            a_rand = base.sample(states, torch.randn(pi.shape, generator=g))
            e = expert.act(states)
            out[f"pi_on_{name}"] = {
                "n": int(states.shape[0]),
                "pi_sq_norm": q(pi.flatten(1).pow(2).sum(1) / d),
                "gap_to_expert_first_action_pi": q((a_pi[:, 0] - e).norm(dim=-1)),
                "gap_to_expert_first_action_randn": q((a_rand[:, 0] - e).norm(dim=-1)),
                "gripper_wrong_sign_pi": float(((a_pi[:, 0, 3] > 0) != (e[:, 3] > 0)).float().mean()),
                "gripper_wrong_sign_randn": float(((a_rand[:, 0, 3] > 0) != (e[:, 3] > 0)).float().mean()),
            }
        if fixed_noise:
            from fdtorchrl.evaluation import Evaluation
            from fdtorchrl.experiment import task_env
            from fdtorchrl.policies.steered import SteeredPolicy

            c = session.cfg  # the session's own evaluation episodes, in this process
            evaluation = Evaluation(task_env(c), base, episodes=c.eval_episodes, seed=c.eval_seed, execute_steps=c.execute_steps, max_steps=c.max_episode_steps)
            try:
                out["base_sr_zero_noise"] = evaluation.run(SteeredPolicy(base, harness.ZeroNoise(base.noise_shape))).success_rate
            finally:
                evaluation.close()
        episodes = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
        out["kept_dropped_per_episode"] = [(e.get("kept"), e.get("dropped")) for e in episodes[:10]]
        return out
    finally:
        session.close()


def main() -> None:
    p = harness.parser(__doc__, "lift")
    p.add_argument("--quick", action="store_true", help="10 episodes, 10 evaluation rollouts, seed 0")
    p.add_argument("--methods", nargs="+", default=["flowdagger", "dsrl"], choices=list(METHODS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--finished-only", action="store_true", help="tabulate the finished cells, run none (a partial table)")
    p.add_argument("--keep-committed", action="store_true", help="also tabulate the committed json's runs of the seeds not run here")
    p.add_argument("--diagnose", nargs="+", metavar="RUN_DIR", help="print what these finished cells' corrections and noise policies look like; run nothing")
    p.add_argument("--fixed-noise", action="store_true", help="with --diagnose: also the frozen base's SR with w = 0")
    args = harness.parse(p, smoke={"quick": True, "methods": ["flowdagger"]})
    if args.diagnose:
        for r in args.diagnose:
            print(json.dumps(diagnose(Path(r), fixed_noise=args.fixed_noise), indent=1, default=str), flush=True)
        return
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
