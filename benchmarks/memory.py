"""Peak memory of adapting the base with each method, against deploying the same base (paper Fig. 4).

    python benchmarks/memory.py [--task assembly-v3] [--batch 256]

Each measurement runs in a fresh process (so allocator caches do not leak
between methods) and reports the growth of the process's peak resident memory
(Linux ``VmHWM``, reset through ``/proc/self/clear_refs``) over its memory once
the base is loaded:

* deployment: the frozen base steered by N(0, I), sampling chunks for a batch
  of ``--batch`` observations, ``--calls`` times;
* adaptation: the method's ``observe`` of ``--episodes`` synthetic 300-step
  rollouts (an operator takeover of 16 steps every 60; inversion included) and
  one round of ``update()`` (its default optimiser steps at its default batch).

No simulator runs, so env memory does not enter either figure. Writes
benchmarks/results/memory.{md,json}.
"""
from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

import harness

METHODS = ["flowdagger", "sft", "lora_dagger", "residual_dagger", "dsrl"]


def _rss_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")


def synthetic_rollout(obs_mean, obs_std, action_dim: int, noise_shape, *, steps: int = 300, seed: int = 0):
    import torch
    from tensordict import TensorDict

    from fdtorchrl import keys

    g = torch.Generator().manual_seed(seed)
    obs = obs_mean + obs_std * torch.randn(1, steps + 1, obs_mean.numel(), generator=g)
    t = torch.arange(steps)
    intervened = ((t % 60) < 16)[None, :, None]
    done = torch.zeros(1, steps, 1, dtype=torch.bool)
    done[0, -1] = True
    return TensorDict(
        {
            keys.OBS: obs[:, :-1], keys.ACTION: torch.rand(1, steps, action_dim, generator=g) * 2 - 1,
            keys.PROPOSED_ACTION: torch.rand(1, steps, action_dim, generator=g) * 2 - 1,
            keys.INTERVENED: intervened, keys.CHUNK_START: ((t % 4) == 0)[None, :, None],
            keys.NOISE: torch.randn(1, steps, *noise_shape, generator=g), keys.STEP_COUNT: t[None, :, None],
            keys.NEXT: TensorDict(
                {keys.OBS: obs[:, 1:], keys.DONE: done, keys.TERMINATED: done, keys.TRUNCATED: torch.zeros_like(done),
                 keys.SUCCESS: done, keys.REWARD: torch.zeros(1, steps, 1)}, [1, steps]),
        },
        batch_size=[1, steps],
    )


def _measure(method: str, task: str, batch: int, calls: int, episodes: int, smoke: bool, queue) -> None:
    import torch
    from tensordict import TensorDict

    import fdtorchrl.algorithms  # noqa: F401
    from fdtorchrl import keys
    from fdtorchrl.algorithms.base import build
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import SteeredPolicy
    from fdtorchrl.pretrain import load_or_pretrain

    torch.set_num_threads(1)
    base = load_or_pretrain(harness.smoke_base(harness.task_base(task)) if smoke else harness.task_base(task), progress=False, cache_dir="runs/smoke/cache" if smoke else None)
    mean, std = base.obs_norm.mean, base.obs_norm.std
    obs = mean + std * torch.randn(batch, mean.numel())
    if method == "deployment":
        actor = SteeredPolicy(base, StandardNormalNoise(base.noise_shape))
        _reset_peak()
        before = _rss_kb("VmRSS")
        for _ in range(calls):
            actor(TensorDict({keys.OBS: obs}, [batch]))
        peak = _rss_kb("VmHWM")
        queue.put({"method": method, "rss_before_mb": before / 1024, "total_peak_mb": peak / 1024, "store_growth_mb": 0.0, "step_growth_mb": (peak - before) / 1024})
    else:
        adapter = build(method, base, obs_dim=mean.numel())
        if method == "flowdagger":
            adapter.config.max_recon_error = None  # synthetic chunks: keep every one, as a worst case
            adapter.inversion.max_recon_error, adapter.inversion.max_noise_sq_norm = None, None
        if method == "dsrl":
            adapter.config.learning_starts = 1
        rollouts = [synthetic_rollout(mean, std, base.noise_shape[1], base.noise_shape, seed=i) for i in range(episodes)]
        if method == "sft":  # demonstrations: every step is the operator's, the episode succeeded
            for r in rollouts:
                r.set(keys.INTERVENED, torch.ones_like(r.get(keys.INTERVENED)))
        _reset_peak()
        before = _rss_kb("VmRSS")
        for r in rollouts:
            adapter.observe(r)
        store_peak = _rss_kb("VmHWM")
        _reset_peak()
        stored = _rss_kb("VmRSS")
        adapter.update()
        step_peak = _rss_kb("VmHWM")
        queue.put({"method": method, "rss_before_mb": before / 1024, "total_peak_mb": max(store_peak, step_peak) / 1024,
                   "store_growth_mb": (store_peak - before) / 1024, "step_growth_mb": (step_peak - stored) / 1024})


def table(d: dict) -> str:
    a, rows = d["args"], d["rows"]
    dep = rows["deployment"]
    return "\n".join([
        f"Peak resident memory on `{a['task']}`'s base, a fresh process per row (libraries imported and base loaded first: "
        f"{dep['rss_before_mb']:.0f} MB). Deployment: chunk sampling for {a['batch']} observations x {a['calls']}. "
        f"Adaptation: `observe` {a['episodes']} synthetic 300-step rollouts (storing: buffers, inversion), then one `update()` round at the method's defaults (training step).",
        "",
        "| phase | total peak (MB) | ÷ deployment | growth while storing (MB) | growth during the training step (MB) | training-step growth ÷ deployment growth |",
        "|---|---|---|---|---|---|",
        *(f"| {m} | {r['total_peak_mb']:.0f} | {r['total_peak_mb'] / dep['total_peak_mb']:.3f} | {r['store_growth_mb']:.1f} | {r['step_growth_mb']:.1f} | {r['step_growth_mb'] / max(dep['step_growth_mb'], 1e-9):.2f} |"
          for m, r in rows.items()),
    ])


def main() -> None:
    p = harness.parser(__doc__, "memory")
    p.add_argument("--task", default="assembly-v3")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--calls", type=int, default=20)
    p.add_argument("--episodes", type=int, default=10)
    args = harness.parse(p, smoke={"calls": 2, "episodes": 1})
    ctx = mp.get_context("spawn")
    rows = {}
    for method in ["deployment", *METHODS]:
        q = ctx.Queue()
        proc = ctx.Process(target=_measure, args=(method, args.task, args.batch, args.calls, args.episodes, args.smoke, q))
        proc.start()
        proc.join(timeout=1800)
        if proc.exitcode != 0:
            proc.kill()
            raise RuntimeError(f"the {method} measurement failed (exit code {proc.exitcode}); see its traceback above")
        rows[method] = q.get(timeout=60)
    harness.write("memory", {"args": {k: v for k, v in vars(args).items() if k not in ("runs", "smoke")}, "rows": rows})


if __name__ == "__main__":
    main()
