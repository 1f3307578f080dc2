"""DDIM inversion on MetaWorld and robosuite Lift: per-step solvers against the one-step-lag inverse.

    python benchmarks/ddim_inversion.py                  # assembly, hammer, dial-turn, Lift (~8 min on 2 busy cores)

For each task a DDIM (epsilon-prediction, cosine schedule, K = 10, eta = 0) base
is pretrained on the same demos as the task's flow-matching base (cached under
``base-ddim-*``). 256 scripted-expert chunks are inverted with the one-step-lag
inverse of diffusers' ``DDIMInverseScheduler`` (epsilon evaluated at the step's
known end: ``euler_reverse`` in the step form), per-step fixed point (M = 5, 10)
with and without the safeguard that keeps each step's lowest-residual update (for
steps whose map does not contract), Anderson, and damped Newton (exact per-chunk Jacobians; alone, with
Levenberg-Marquardt refinement of the chunks whose per-step solve stalled, and with the constrained
typical target ``||w||^2/d <= 3``), all in the same run; each is scored by the action MSE of
``sample(s, w*)`` against the expert chunk, at its cost in velocity evaluations and ``[d, d]`` velocity
Jacobians per chunk. Writes benchmarks/results/ddim_inversion.{md,json}.
"""
from __future__ import annotations

import time

import harness
import torch

from fdtorchrl.inversion.solvers import anderson, euler_reverse, fixed_point, newton

METHODS = {
    "one-step-lag inverse (DDIMInverseScheduler form)": lambda p, c, a: euler_reverse(p, c, a),
    "per-step FP M5": lambda p, c, a: fixed_point(p, c, a, num_iters=5),
    "per-step FP M10": lambda p, c, a: fixed_point(p, c, a, num_iters=10),
    "per-step FP M5, safeguarded": lambda p, c, a: fixed_point(p, c, a, num_iters=5, safeguard=True),
    "per-step FP M10, safeguarded": lambda p, c, a: fixed_point(p, c, a, num_iters=10, safeguard=True),
    "Anderson tol 1e-5": lambda p, c, a: anderson(p, c, a, tol=1e-5, num_iters=20),
    "Newton tol 1e-5": lambda p, c, a: newton(p, c, a, tol=1e-5),
    "Newton tol 1e-5, stalled chunks LM-refined (20)": lambda p, c, a: newton(p, c, a, tol=1e-5, refine_iters=20),
    "Newton tol 1e-5, typical target (‖w‖²/d ≤ 3)": lambda p, c, a: newton(p, c, a, tol=1e-5, max_noise_sq_norm=3.0),
}
WHOLE_SAMPLER = ("Newton tol 1e-5, stalled chunks LM-refined (20)", "Newton tol 1e-5, typical target (‖w‖²/d ≤ 3)")  # rows that also solve on the whole sampler
BAR = 5.0  # the bar: the best per-step solver's action MSE at least 5x below the one-step-lag inverse's


def _fraction(mask) -> float | None:
    return None if mask is None else mask.double().mean().item()


def summary(rows: dict) -> dict:
    """The one-step-lag inverse's MSE, the best inverter and the best per-step-only one, with their ratios."""
    lag = rows[next(iter(METHODS))]["action_mse"]
    best = min(rows, key=lambda k: rows[k]["action_mse"])
    step = min((k for k in list(rows)[1:] if k not in WHOLE_SAMPLER), key=lambda k: rows[k]["action_mse"])
    return {"one_step_lag_mse": lag, "best": best, "best_mse": rows[best]["action_mse"], "ratio": lag / rows[best]["action_mse"], "meets_bar": lag / rows[best]["action_mse"] >= BAR,
            "best_per_step_only": step, "best_per_step_only_ratio": lag / rows[step]["action_mse"]}


def table(d: dict) -> str:
    fmt = lambda v, spec: "—" if v is None else format(v, spec)  # noqa: E731
    lines = []
    for task, rows in d["tasks"].items():
        b, lag = d["bases"][task], summary(rows)["one_step_lag_mse"]
        lines += [
            f"### `{task}`: {d['args']['chunks']} scripted-expert chunks, DDIM base from {b['demos']} demos (H={b['H']}, A={b['A']}, K={b['K']})",
            "",
            "| inverter | action MSE | one-step-lag MSE ÷ this | velocity evals / chunk | Jacobians / chunk | ms / chunk (batched) | mean ‖w‖²/d | median ‖w‖²/d | max contraction | converged | atypical (of which converged) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
            *[
                f"| {k} | {r['action_mse']:.2e} | {lag / r['action_mse']:.3g}x | {r['nfe_per_chunk']:.1f} | {fmt(r['jacobian_evals_per_chunk'], '.1f')} | {r['ms_per_chunk']:.3f} "
                f"| {r['noise_sq_norm_mean']:.2f} | {r['noise_sq_norm_median']:.2f} | {r['max_contraction']:.2f} | {fmt(r['converged_fraction'], '.0%')} "
                f"| {fmt(r['atypical_fraction'], '.0%')}{'' if r['atypical_fraction'] is None else ' (' + fmt(r['converged_atypical_fraction'], '.0%') + ')'} |"
                for k, r in rows.items()
            ],
            "",
        ]
    lines += [
        f"### Best inverter per task against the one-step-lag inverse (bar: {BAR:g}x)",
        "",
        "| task | one-step-lag MSE | best inverter | its MSE | ratio | meets the bar | best without a whole-sampler solve | its ratio |",
        "|---|---|---|---|---|---|---|---|",
        *[
            f"| `{t}` | {s['one_step_lag_mse']:.2e} | {s['best']} | {s['best_mse']:.2e} | {s['ratio']:.3g}x | {'yes' if s['meets_bar'] else 'no'} | {s['best_per_step_only']} | {s['best_per_step_only_ratio']:.3g}x |"
            for t, s in ((t, summary(rows)) for t, rows in d["tasks"].items())
        ],
        "",
        "Velocity evals count every forward pass (one inside each Jacobian); a Jacobian is one `[H·A, H·A]` reverse-mode",
        "Jacobian of the velocity (`torch.func.vmap(torch.func.jacrev)`), about H·A vector-Jacobian products. `converged`:",
        "every step met the tolerance (for the fixed point run without one: no step flagged non-contracting).",
        "`atypical`: the solve's ‖w‖²/d exceeded 3 and the target is the best typical one instead; in parentheses, those whose",
        "per-step solve had converged (the chunk inverts, but only from noise the base never sees).",
    ]
    return "\n".join(lines)


def main() -> None:
    from fdtorchrl.policies.diffusion import DDIMPolicy
    from fdtorchrl.pretrain import load_or_pretrain

    p = harness.parser(__doc__, "ddim-inversion")
    p.add_argument("--tasks", nargs="+", default=["assembly-v3", "hammer-v3", "dial-turn-v3", "Lift"])
    p.add_argument("--chunks", type=int, default=256)
    p.add_argument("--seed", type=int, default=123)
    args = harness.parse(p, smoke={"tasks": ["assembly-v3"], "chunks": 8})
    tasks, bases = {}, {}
    for task in args.tasks:
        base_cfg = harness.smoke_base(harness.task_base(task)) if args.smoke else harness.task_base(task)
        base = load_or_pretrain(base_cfg, progress=False, family=DDIMPolicy, cache_dir="runs/smoke/cache" if args.smoke else None)
        obs, actions = harness.expert_chunk_set(task, base.noise_shape[0], chunks=args.chunks, seed=args.seed, demos=1 if args.smoke else 8)
        bases[task] = {"demos": base_cfg.num_demos, "H": base.noise_shape[0], "A": base.noise_shape[1], "K": base.num_steps}
        rows = tasks[task] = {}
        with torch.no_grad():
            cond = base.encode(obs)
            for name, fn in METHODS.items():
                t0 = time.perf_counter()
                res = fn(base, cond, actions)
                ms = (time.perf_counter() - t0) * 1e3 / obs.shape[0]
                sq = res.noise.flatten(1).pow(2).mean(1)
                rows[name] = {
                    "action_mse": (base.sample_from_cond(cond, res.noise) - actions).pow(2).mean().item(), "nfe_per_chunk": res.mean_nfe, "ms_per_chunk": ms,
                    "noise_sq_norm_mean": sq.mean().item(), "max_contraction": res.contraction.nan_to_num(0).max().item(), "noise_sq_norm_median": sq.median().item(),
                    "jacobian_evals_per_chunk": None if res.jacobian_evals is None else res.jacobian_evals.double().mean().item(),
                    "converged_fraction": _fraction(res.converged), "atypical_fraction": _fraction(res.atypical),
                    "converged_atypical_fraction": None if res.atypical is None else _fraction(res.converged & res.atypical),
                }
    harness.write("ddim_inversion", {"args": vars(args), "tasks": tasks, "summary": {t: summary(r) for t, r in tasks.items()}, "bases": bases})


if __name__ == "__main__":
    main()
