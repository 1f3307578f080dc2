"""Pretraining steps per second with 1 and 2 intra-op torch threads, on the machine as it is and beside busy processes.

    python benchmarks/pretrain_threads.py                  # 300 steps per setting, 3 busy processes
    python benchmarks/pretrain_threads.py --steps 200 --busy 2

The main job's base (``PretrainConfig()``: hidden 256, depth 3, H=4, K=10, batch 256) trained by
:func:`~fdtorchrl.pretrain.train_flow_matching` on random data of the main job's shapes (a step's cost
does not depend on the values), so no demos are collected. Each setting runs ``--steps`` steps (at most
``--seconds``) after 10 warm-up steps; with ``--busy N``, N processes spinning ``while True: pass`` (bounded by ``timeout``,
killed at the end) share the cores. Ratios are against 1 thread under the same load.
Writes ``results/pretrain_threads.{md,json}``.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import harness
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.policies.flow_matching import FlowMatchingPolicy
from fdtorchrl.pretrain import PretrainConfig, torch_threads, train_flow_matching


def steps_per_second(policy: FlowMatchingPolicy, data: TensorDict, cfg: PretrainConfig, steps: int, threads: int, seconds: float) -> tuple[float, int]:
    """Steps per second over ``steps`` steps (in rounds of 10), or the rounds done in ``seconds``; and the steps timed."""
    def train(n):
        train_flow_matching(policy, data, steps=n, batch_size=cfg.batch_size, lr=cfg.lr, seed=0, progress=False)

    with torch_threads(threads):
        train(10)
        done, start = 0, time.perf_counter()
        while done < steps and time.perf_counter() - start < seconds:
            train(10)
            done += 10
        return done / (time.perf_counter() - start), done


def table(d: dict) -> str:
    a, cfg = d["args"], PretrainConfig()
    lines = [
        f"Main-job base (hidden {cfg.hidden}, depth {cfg.depth}, batch {cfg.batch_size}), up to {a['steps']} training steps or {a['seconds']:.0f} s per setting after 10 warm-up steps; "
        f"'busy' processes spin `while True: pass` beside it. Ratio: against 1 thread under the same load.",
        "",
        "| busy processes | load (1 min) before | torch threads | steps timed | steps/s | ratio to 1 thread | time for 3000 steps |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in d["cells"]:
        lines.append(f"| {c['busy']} | {c['load_1min_before']:.2f} | {c['threads']} | {c['steps']} | {c['steps_per_s']:.1f} | {c['ratio_to_1_thread']:.2f} | {3000 / c['steps_per_s']:.0f} s |")
    return "\n".join(lines)


def main() -> None:
    p = harness.parser(__doc__, "pretrain-threads")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--busy", type=int, default=3, help="busy processes of the loaded setting")
    p.add_argument("--seconds", type=float, default=20, help="at most this long per setting (fewer steps where it is slow)")
    args = harness.parse(p, smoke={"steps": 10, "busy": 1, "seconds": 2})
    cfg = PretrainConfig()
    g = torch.Generator().manual_seed(0)
    data = TensorDict({keys.OBS: torch.randn(5000, 39, generator=g), keys.EXPERT_CHUNK: torch.rand(5000, cfg.horizon, 4, generator=g) * 2 - 1}, [5000])
    policy = FlowMatchingPolicy.build(obs_dim=39, action_dim=4, horizon=cfg.horizon, num_steps=cfg.num_steps, hidden=cfg.hidden, depth=cfg.depth)
    policy.obs_norm.fit(data.get(keys.OBS))
    cells = []
    for busy in (0, args.busy):
        procs = [subprocess.Popen(["timeout", "300", sys.executable, "-c", "while True: pass"], start_new_session=True) for _ in range(busy)]
        try:
            time.sleep(2 if busy else 0)
            for threads in (1, 2):
                load = os.getloadavg()[0]
                rate, done = steps_per_second(policy, data, cfg, args.steps, threads, args.seconds)
                cells.append({"busy": busy, "threads": threads, "load_1min_before": round(load, 2), "steps": done, "steps_per_s": round(rate, 1)})
                print(cells[-1], flush=True)
        finally:
            for proc in procs:  # timeout and its child: one process group each
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    for c in cells:
        c["ratio_to_1_thread"] = round(c["steps_per_s"] / next(x for x in cells if x["busy"] == c["busy"] and x["threads"] == 1)["steps_per_s"], 2)
    harness.write("pretrain_threads", {"args": {k: v for k, v in vars(args).items() if k not in ("runs", "smoke")}, "cells": cells}, threads="1 and 2")


if __name__ == "__main__":
    main()
