"""Every inverter on the same scripted-expert chunks (paper Tables 3-4, on our bases).

    python benchmarks/inversion_methods.py                          # assembly, hammer, dial-turn; 256 chunks each
    python benchmarks/inversion_methods.py --tasks assembly-v3 --chunks 64

For each task: invert the same expert chunks (clean scripted-expert rollouts,
a chunk at every step, a fixed random subset) through the task's benchmark
base with every inverter and setting, reconstruct them with the base's K-step
sampler, and report action MSE, velocity evaluations per chunk, median wall
time per chunk (the whole set batched, and one chunk at a time), noise
typicality, and ratios to per-step fixed point M = 5, all in the same process
with torch on one thread. Anderson's tolerances are chosen in the same run:
the loosest tolerance of a sweep whose MSE is at most FP M = 5's (resp. M = 10's).
A second table inverts correction chunks from the frozen base's own
interventions (the states FlowDAgger actually inverts). Writes
benchmarks/results/inversion_methods.{md,json}.
"""
from __future__ import annotations

import statistics
import time
from typing import Callable

import harness
import torch

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.data.chunks import correction_chunks
from fdtorchrl.envs import TaskEnv
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.inversion.solvers import INVERTERS, anderson, euler_reverse, fixed_point, optimize, trajectory_fixed_point
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.operators.gating import DisagreementGate
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.operators.scripted import MetaWorldExpert
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy

TOLERANCES = (3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7)


def methods() -> dict[str, Callable]:
    return {
        "euler_reverse": euler_reverse,
        "fixed_point_M3": lambda p, c, a: fixed_point(p, c, a, num_iters=3),
        "fixed_point_M5": lambda p, c, a: fixed_point(p, c, a, num_iters=5),
        "fixed_point_M10": lambda p, c, a: fixed_point(p, c, a, num_iters=10),
        "trajectory_fp_k5": lambda p, c, a: trajectory_fixed_point(p, c, a, num_iters=5),
        "trajectory_fp_k20": lambda p, c, a: trajectory_fixed_point(p, c, a, num_iters=20),
        "adam_20_lr1e-2": lambda p, c, a: optimize(p, c, a, num_iters=20, lr=1e-2),
        "map_prior": INVERTERS["map"],
    }


def measure(fn, base, cond, actions, *, repeats: int, singles: int) -> dict:
    fn(base, cond[:4], actions[:4])  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fn(base, cond, actions)
        times.append((time.perf_counter() - t0) / actions.shape[0])
    single = []
    for i in range(singles):
        t0 = time.perf_counter()
        fn(base, cond[i : i + 1], actions[i : i + 1])
        single.append(time.perf_counter() - t0)
    with torch.no_grad():
        recon = base.sample_from_cond(cond, res.noise)
    sq = res.noise.flatten(1).pow(2).mean(1)
    return {
        "action_mse": (recon - actions).pow(2).mean().item(),
        "nfe_per_chunk": res.mean_nfe,
        "ms_per_chunk_batched": 1e3 * statistics.median(times),
        "ms_per_chunk_single": 1e3 * statistics.median(single),
        "noise_sq_norm_mean": sq.mean().item(),
        "noise_sq_norm_p90": sq.quantile(0.9).item(),
        "frac_sq_norm_above_3": (sq > 3).double().mean().item(),
        "converged": res.converged.double().mean().item(),
        "max_contraction": res.contraction.nan_to_num(0).amax().item(),
    }


def correction_set(task, base, *, episodes: int, seed: int):
    env = DeploymentEnv(TaskEnv(task), base, num_envs=episodes, seed=seed)()  # carries the deployed policy's per-env state
    actor = ChunkExecutor(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(seed))), execute_steps=4)
    behaviour = InterventionPolicy(actor, MetaWorldExpert(task), DisagreementGate(threshold=0.5), takeover_steps=16, bounds=ActionBounds.of_env(env))
    with torch.no_grad():
        rollout = env.rollout(300, behaviour, break_when_any_done=False)
    env.close()
    return correction_chunks(rollout, base.noise_shape[0])


HEADER = ("Same chunks for every method, torch on 1 thread; wall time is the median over repeats (batched: per chunk of the whole set; single: one chunk at a time). "
          "Velocity evals count forward passes; Adam and MAP spend as many backward passes again.\n")


def table(d: dict) -> str:
    lines = []
    for task, t in d["tasks"].items():
        rows, b, ref = t["expert_chunks"], d["bases"][task], t["expert_chunks"]["fixed_point_M5"]
        lines += [
            f"### `{task}`: {d['args']['chunks']} scripted-expert chunks (H={b['H']}, A={b['A']}, K={b['K']}), base from {b['demos']} demos",
            "",
            "| method | action MSE | ÷ FP M5 | velocity evals / chunk | ÷ FP M5 | ms / chunk batched | ÷ FP M5 | ms / chunk single | ÷ FP M5 | mean ‖w‖²/d (p90) | converged | max contraction |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, r in rows.items():
            lines.append(
                f"| {name} | {r['action_mse']:.2e} | {r['action_mse'] / ref['action_mse']:.2g} | {r['nfe_per_chunk']:.1f} | {r['nfe_per_chunk'] / ref['nfe_per_chunk']:.2f} | "
                f"{r['ms_per_chunk_batched']:.3f} | {r['ms_per_chunk_batched'] / ref['ms_per_chunk_batched']:.2f} | {r['ms_per_chunk_single']:.2f} | {r['ms_per_chunk_single'] / ref['ms_per_chunk_single']:.2f} | "
                f"{r['noise_sq_norm_mean']:.2f} ({r['noise_sq_norm_p90']:.2f}) | {r['converged']:.2f} | {r['max_contraction']:.2f} |"
            )
        fast, m10, tfp, adam = next(k for k in rows if k.startswith("anderson") and k.endswith("M10)")), rows["fixed_point_M10"], rows["trajectory_fp_k5"], rows["adam_20_lr1e-2"]
        f = rows[fast]
        lines += [
            "",
            f"FP M5 MSE is **{rows['euler_reverse']['action_mse'] / ref['action_mse']:.3g}x** below Euler reverse and **{tfp['action_mse'] / ref['action_mse']:.3g}x** below trajectory FP k=5; "
            f"per chunk (batched / single) it takes {ref['ms_per_chunk_batched'] / tfp['ms_per_chunk_batched']:.2f}x / {ref['ms_per_chunk_single'] / tfp['ms_per_chunk_single']:.2f}x the time of trajectory FP k=5 "
            f"and {ref['ms_per_chunk_batched'] / adam['ms_per_chunk_batched']:.2f}x / {ref['ms_per_chunk_single'] / adam['ms_per_chunk_single']:.2f}x that of Adam-20. "
            f"`{fast}` reaches MSE {f['action_mse']:.2e} (FP M10: {m10['action_mse']:.2e}) with **{f['nfe_per_chunk'] / m10['nfe_per_chunk']:.0%}** of FP M10's velocity evaluations "
            f"and {f['ms_per_chunk_batched'] / m10['ms_per_chunk_batched']:.2f}x / {f['ms_per_chunk_single'] / m10['ms_per_chunk_single']:.2f}x its time (batched / single).",
            "",
            f"Correction chunks from the frozen base's own interventions ({t['num_corrections']} chunks, {d['args']['correction_episodes']} episodes, disagreement gate 0.5, 16-step takeovers):",
            "",
            "| method | action MSE | mean ‖w‖²/d (p90) | share with ‖w‖²/d > 3 (dropped by the default filter) |",
            "|---|---|---|---|",
            *(f"| {name} | {r['action_mse']:.2e} | {r['noise_sq_norm_mean']:.2f} ({r['noise_sq_norm_p90']:.2f}) | {r['frac_sq_norm_above_3']:.2f} |" for name, r in t["correction_chunks"].items()),
            "",
        ]
    return HEADER + "\n" + "\n".join(lines)


def main() -> None:
    from fdtorchrl.pretrain import load_or_pretrain

    p = harness.parser(__doc__, "inversion-methods")
    p.add_argument("--tasks", nargs="+", default=["assembly-v3", "hammer-v3", "dial-turn-v3"])
    p.add_argument("--chunks", type=int, default=256)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--singles", type=int, default=32)
    p.add_argument("--correction-episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=123)
    args = harness.parse(p, smoke={"tasks": ["assembly-v3"], "chunks": 8, "repeats": 1, "singles": 1, "correction_episodes": 2})
    out, bases = {}, {}
    for task in args.tasks:
        base_cfg = harness.smoke_base(harness.task_base(task)) if args.smoke else harness.task_base(task)
        base = load_or_pretrain(base_cfg, progress=False, cache_dir="runs/smoke/cache" if args.smoke else None)
        bases[task] = {"demos": base_cfg.num_demos, "H": base.noise_shape[0], "A": base.noise_shape[1], "K": base.num_steps}
        obs, actions = harness.expert_chunk_set(task, base.noise_shape[0], chunks=args.chunks, seed=args.seed, demos=1 if args.smoke else 8)
        with torch.no_grad():
            cond = base.encode(obs)
        kw = {"repeats": args.repeats, "singles": args.singles}
        rows = {name: measure(fn, base, cond, actions, **kw) for name, fn in methods().items()}
        anderson_at = lambda tol: lambda p_, c, a: anderson(p_, c, a, tol=tol, num_iters=20)  # noqa: E731
        sweep = {tol: measure(anderson_at(tol), base, cond, actions, repeats=1, singles=1) for tol in TOLERANCES}
        for ref in ("fixed_point_M5", "fixed_point_M10"):  # the loosest tolerance whose MSE is at most the reference's
            tol = max((tol for tol in TOLERANCES if sweep[tol]["action_mse"] <= rows[ref]["action_mse"]), default=min(TOLERANCES))
            rows[f"anderson_tol{tol:.0e} (~{ref[-3:]})"] = measure(anderson_at(tol), base, cond, actions, **kw)
        corr = correction_set(task, base, episodes=args.correction_episodes, seed=args.seed)
        c_obs, c_act = corr.get(keys.OBS), corr.get(keys.EXPERT_CHUNK)
        with torch.no_grad():
            c_cond = base.encode(c_obs)
        c_rows = {name: measure(fn, base, c_cond, c_act, repeats=1, singles=1) for name, fn in methods().items() if not name.startswith("trajectory_fp_k20")}
        out[task] = {"expert_chunks": rows, "anderson_sweep": {str(k): v for k, v in sweep.items()}, "correction_chunks": c_rows, "num_corrections": c_obs.shape[0]}
    harness.write("inversion_methods", {"args": vars(args), "tasks": out, "bases": bases})


if __name__ == "__main__":
    main()
