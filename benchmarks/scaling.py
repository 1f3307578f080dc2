"""Evaluation env steps per second on every collector backend, beside the raw simulator's, in one run.

    python benchmarks/scaling.py [--task assembly-v3] [--episodes 24] [--steps 300] [--repeats 3]

Raw: MetaWorld's env stepped directly with random actions, one env, no TorchRL, no
policy. Each backend row runs the session's evaluation (``fdtorchrl.evaluation``: the
default base steered by N(0, I), ``execute_steps`` 4, one deployed-policy call per chunk
for each worker's batch of env copies) through a TorchRL collector built once, then
times ``--repeats`` whole evaluations (``--episodes`` copies x ``--steps`` steps) after a
warm-up one; a row reports the median. ``direct``: in this process; ``process``: worker
processes; ``ray``: Ray actors on a local Ray instance. The weight-sync payloads of the
default FlowDAgger session (what one update sends each worker) are measured on the
same policy objects. Writes ``benchmarks/results/scaling.{md,json}``.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from _common import quiet, write
from eval_throughput import raw_steps_per_second
from fdtorchrl.algorithms import build
from fdtorchrl.collection import make_collector
from fdtorchrl.envs import TaskEnv
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain
from torchrl.envs.utils import ExplorationType


def steps_per_second(base, task: str, backend: str, workers: int, episodes: int, steps: int, repeats: int) -> list[float]:
    per_worker = -(-episodes // workers)
    fns = [DeploymentEnv(TaskEnv(task, max_episode_steps=steps), base, num_envs=per_worker, seed=10_000 + i * per_worker) for i in range(workers)]
    policy = ChunkExecutor(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0))), execute_steps=4)
    frames = per_worker * workers * steps
    collector = make_collector(
        fns[0] if backend == "direct" else fns, policy, backend=backend, frames_per_batch=frames, trajs_per_batch=None,
        exploration_type=ExplorationType.DETERMINISTIC,
    )
    rates = []
    try:
        batches = iter(collector)
        next(batches)  # warm-up: workers started, envs built
        for _ in range(repeats):
            t0 = time.perf_counter()
            batch = next(batches)
            rates.append(batch.numel() / (time.perf_counter() - t0))
    finally:
        collector.shutdown()
    return rates


def sync_sizes(base) -> dict[str, int]:
    """Bytes one update sends each worker: FlowDAgger's noise policy (processes) vs the whole policy (Ray) vs the base."""
    adapter = build("flowdagger", base, obs_dim=39)
    policy = ChunkExecutor(adapter.actor, execute_steps=4)
    return {
        "noise_policy": TensorDict.from_module(adapter.actor.noise_source).bytes(),
        "whole_policy": TensorDict.from_module(policy).bytes(),
        "base": TensorDict.from_module(base).bytes(),
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="assembly-v3")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--backends", nargs="+", default=["direct:1", "process:1", "process:2", "ray:2"])
    args = p.parse_args()
    quiet()
    torch.set_num_threads(1)
    base = load_or_pretrain(PretrainConfig(task=args.task), progress=False).freeze()
    raw = statistics.median(raw_steps_per_second(args.task, 3000) for _ in range(3))
    rows = []
    for spec in args.backends:
        backend, workers = spec.split(":")
        rates = steps_per_second(base, args.task, backend, int(workers), args.episodes, args.steps, args.repeats)
        rows.append({"backend": backend, "workers": int(workers), "env_steps_per_s": statistics.median(rates), "repeats": [round(r) for r in rates]})
        print(rows[-1], flush=True)
    raw_after = statistics.median(raw_steps_per_second(args.task, 3000) for _ in range(3))  # the machine's load may have changed
    sizes = sync_sizes(base)
    one = next((r["env_steps_per_s"] for r in rows if r["backend"] == "process" and r["workers"] == 1), None)
    lines = [
        f"`{args.task}`: evaluation of {args.episodes} episodes x {args.steps} steps, default base, 4 actions per chunk; median of {args.repeats} timed evaluations after a warm-up one, one torch thread per process.",
        "",
        "| backend | workers | env steps / s | ratio to raw | ratio to 1 process worker |",
        "|---|---|---|---|---|",
        f"| raw MetaWorld step (1 env, no TorchRL, no policy) | - | {raw:.0f} | 1.00 | |",
    ]
    for r in rows:
        rel = f"{r['env_steps_per_s'] / one:.2f}" if one else ""
        lines.append(f"| {r['backend']} | {r['workers']} | {r['env_steps_per_s']:.0f} | {r['env_steps_per_s'] / raw:.2f} | {rel} |")
    lines += [
        "",
        f"Raw rate measured again after the rows: {raw_after:.0f} steps/s.",
        "",
        "Weight sync per update and worker (FlowDAgger, default settings):",
        f"noise policy {sizes['noise_policy'] / 1e3:.0f} kB (what worker processes receive), whole collection policy {sizes['whole_policy'] / 1e3:.0f} kB (what Ray actors receive), of which the frozen base {sizes['base'] / 1e3:.0f} kB.",
    ]
    payload = {"args": vars(args), "raw_steps_per_s": raw, "raw_steps_per_s_after": raw_after, "rows": rows, "sync_bytes": sizes}
    write("scaling", payload, "\n".join(lines))


if __name__ == "__main__":
    main()
