"""Evaluation env steps per second on every collector backend, beside the raw simulator's, in one run.

    python benchmarks/scaling.py [--task assembly-v3] [--episodes 24] [--steps 300] [--repeats 3] [--backends ROW:WORKERS ...]

Raw: MetaWorld's env stepped directly with random actions, one env, no TorchRL, no
policy. Every row runs the session's evaluation policy (the default base steered by
N(0, I), ``execute_steps`` 4, one deployed-policy call per chunk for each worker's batch
of env copies) and times ``--repeats`` whole evaluations of ``--episodes`` copies after a
warm-up one; a row reports the median. In-process rows (see :func:`in_process`):
``evaluation`` (``Evaluation.run``, TorchRL's ``Evaluator``: each copy's first episode),
``rollout`` (the same without the ``Evaluator``), ``collector`` (the in-process path before:
every copy ``--steps`` steps), ``replay`` (the simulator alone on the evaluation's episodes); their
timed runs are interleaved, each after a raw measurement it is compared with.
Worker rows run a TorchRL collector built once, every copy ``--steps`` steps:
``process``: worker processes; ``ray``: Ray actors on a local Ray instance
(``direct``: the same collector in this process). ``--backends replay:1 evaluation:1 rollout:1 collector:1``
runs the in-process rows only. The weight-sync payloads of the
default FlowDAgger session (what one update sends each worker) are measured on the
same policy objects. Writes ``benchmarks/results/scaling.{md,json}``.
"""
from __future__ import annotations

import argparse
import statistics
import time

import harness
import torch
from eval_throughput import raw_steps_per_second
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fdtorchrl.algorithms import build
from fdtorchrl.collection import make_collector
from fdtorchrl.envs import TaskEnv
from fdtorchrl.envs.common import seed_episodes
from fdtorchrl.envs.deployment import DeploymentEnv
from fdtorchrl.envs.metaworld import MetaWorldTask
from fdtorchrl.evaluation import Evaluation
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

IN_PROCESS = ("replay", "evaluation", "rollout", "collector")


def in_process(base, task: str, how: str, episodes: int, steps: int):
    """``(run, close)``: ``run()`` times one in-process evaluation, returning ``(env steps, seconds)``.

    ``evaluation``: the session's (``Evaluation.run``: TorchRL's ``Evaluator``, each copy's first
    episode); ``rollout``: the same episodes through ``env.rollout(break_when_all_done=True)`` without
    the ``Evaluator``; ``collector``: the path before, a collector running every copy ``steps`` steps
    and resetting finished copies (every step counts); ``replay``: the simulator alone on the
    evaluation's episodes, their initial states and actions (recorded from one rollout) replayed
    on ``MetaWorldTask`` copies stepped directly as the raw rate steps one (resets not timed).
    """
    policy = lambda: SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0)))
    evaluation = Evaluation(TaskEnv(task, max_episode_steps=steps), base, episodes=episodes, seed=10_000, execute_steps=4, max_steps=steps)
    env = evaluation.env

    def first_episodes() -> tuple[TensorDict, torch.Tensor]:
        seed_episodes(env, 10_000)  # as Evaluation.run seeds it
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = env.rollout(steps, ChunkExecutor(policy(), execute_steps=4), break_when_all_done=True)
        done = td.get(("next", "done")).squeeze(-1).long()
        return td, done.cumsum(1) - done == 0  # the steps of each copy's first episode

    if how == "replay":
        td, mask = first_episodes()
        mask, actions = mask.numpy(), td.get("action").numpy()

    def run() -> tuple[int, float]:
        if how == "replay":
            copies = [MetaWorldTask(task, max_episode_steps=steps) for _ in range(episodes)]
            for i, copy in enumerate(copies):  # the evaluation's episode: the one after the seeding reset's
                copy.reset(seed=10_000 + i)
                copy.reset()
            t0 = time.perf_counter()
            for t in range(mask.shape[1]):
                for i, copy in enumerate(copies):
                    if mask[i, t]:
                        copy._env.step(actions[i, t])
            return int(mask.sum()), time.perf_counter() - t0
        t0 = time.perf_counter()
        if how == "evaluation":
            n = evaluation.run(policy()).env_steps
        elif how == "rollout":
            n = int(first_episodes()[1].sum())
        else:
            env.set_seed(10_000)  # as the evaluation before seeded it (a reset)
            collector = make_collector(env, ChunkExecutor(policy(), execute_steps=4), backend="direct", frames_per_batch=episodes * steps,
                                       trajs_per_batch=None, total_frames=-1, exploration_type=ExplorationType.DETERMINISTIC)
            n = next(iter(collector)).numel()
            collector.shutdown(close_env=False)
        return n, time.perf_counter() - t0

    return run, evaluation.close


def in_process_rows(base, task: str, hows: list[str], episodes: int, steps: int, repeats: int) -> list[dict]:
    """The in-process rows, their timed runs interleaved (round ``r`` runs every row once, after a warm-up
    round), each run right after a raw measurement it is compared with: the machine is shared with other
    jobs, so each rate is set against the raw rate of its own moment."""
    runners = {how: in_process(base, task, how, episodes, steps) for how in hows}
    out = {how: {"rates": [], "seconds": [], "raws": []} for how in hows}
    try:
        for r in range(repeats + 1):
            for how, (run, _) in runners.items():
                raw = raw_steps_per_second(task, 3000) if r else None
                n, secs = run()
                if r:
                    o = out[how]
                    o["raws"].append(raw), o["seconds"].append(secs), o["rates"].append(n / secs)
    finally:
        for _, close in runners.values():
            close()
    return [
        {"backend": how, "workers": 1, "env_steps_per_s": statistics.median(o["rates"]), "repeats": [round(x) for x in o["rates"]],
         "seconds_per_evaluation": statistics.median(o["seconds"]), "raw_beside": [round(x) for x in o["raws"]],
         "ratio_to_raw_beside": statistics.median(x / w for x, w in zip(o["rates"], o["raws"]))}
        for how, o in out.items()
    ]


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


def table(d: dict) -> str:
    a, raw, raw_after, rows, sizes = argparse.Namespace(**d["args"]), d["raw_steps_per_s"], d["raw_steps_per_s_after"], d["rows"], d["sync_bytes"]
    one = next((r["env_steps_per_s"] for r in rows if r["backend"] == "process" and r["workers"] == 1), None)
    lines = [
        f"`{a.task}`: evaluation of {a.episodes} episodes x {a.steps} steps, default base, 4 actions per chunk; median of {a.repeats} timed evaluations after a warm-up one, one torch thread per process.",
        "",
        "| backend | workers | env steps / s | ratio to raw | ratio to raw beside (paired) | s / evaluation | ratio to 1 process worker |",
        "|---|---|---|---|---|---|---|",
        f"| raw MetaWorld step (1 env, no TorchRL, no policy) | - | {raw:.0f} | 1.00 | | | |",
    ]
    for r in rows:
        rel = f"{r['env_steps_per_s'] / one:.2f}" if one else ""
        beside = f"{r['ratio_to_raw_beside']:.2f} (raw {min(r['raw_beside'])}-{max(r['raw_beside'])})" if "raw_beside" in r else ""
        secs = f"{r['seconds_per_evaluation']:.1f}" if "seconds_per_evaluation" in r else ""
        lines.append(f"| {r['backend']} | {r['workers']} | {r['env_steps_per_s']:.0f} | {r['env_steps_per_s'] / raw:.2f} | {beside} | {secs} | {rel} |")
    by = {r["backend"]: r for r in rows}
    lines += [
        "",
        "In-process rows: `evaluation` is the session's (`Evaluation.run`: TorchRL's `Evaluator`, `episode_sampling=\"per_env\"`: each copy plays its "
        "first episode, then is left alone until all have finished; env steps are those episodes' steps); `rollout` the same episodes through "
        "`env.rollout(break_when_all_done=True)` without the `Evaluator`; `collector` the path before this one (a collector runs every copy "
        f"{a.steps} steps and resets finished ones; every step counts). The other rows: a collector built once, every copy {a.steps} steps. "
        "Ratio to raw beside: the median over the timed evaluations of each one's rate over a raw measurement taken just before it; "
        "the in-process rows' runs are interleaved, one of each per round (the machine is shared with other jobs, so raw rates move; their range in brackets).",
    ]
    if "replay" in by:
        lines.append("`replay`: the simulator alone on the evaluation's own episodes (its initial states and actions, recorded once, "
                     "stepped on MetaWorld copies directly as raw steps one; resets not timed): what these episodes cost the physics.")
        if "evaluation" in by:
            lines.append(f"`evaluation` / `replay`, each against its raw: {by['evaluation']['ratio_to_raw_beside'] / by['replay']['ratio_to_raw_beside']:.2f}.")
    if "evaluation" in by and "rollout" in by:
        e, ro = by["evaluation"], by["rollout"]
        lines.append(f"`Evaluator` / plain rollout: {e['seconds_per_evaluation'] / ro['seconds_per_evaluation']:.2f}x the seconds per evaluation.")
    if "evaluation" in by and "collector" in by:
        lines.append(f"Seconds per evaluation, `evaluation` / `collector` (before): {by['evaluation']['seconds_per_evaluation'] / by['collector']['seconds_per_evaluation']:.2f}.")
    lines += [
        "",
        f"Raw rate measured again after the rows: {raw_after:.0f} steps/s. Rows run: {', '.join(a.backends)}.",
        "",
        "Weight sync per update and worker (FlowDAgger, default settings):",
        f"noise policy {sizes['noise_policy'] / 1e3:.0f} kB (what worker processes receive), whole collection policy {sizes['whole_policy'] / 1e3:.0f} kB (what Ray actors receive), of which the frozen base {sizes['base'] / 1e3:.0f} kB.",
    ]
    return "\n".join(lines)


def main() -> None:
    p = harness.parser(__doc__, "scaling")
    p.add_argument("--task", default="assembly-v3")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--backends", nargs="+", default=["replay:1", "evaluation:1", "rollout:1", "collector:1", "process:1", "process:2", "ray:2"],
                   help="rows: replay (the simulator alone on the evaluation's episodes), evaluation, rollout, collector (in-process, "
                        "see in_process), direct/process/ray:WORKERS (a collector built once)")
    args = harness.parse(p, smoke={"episodes": 2, "steps": 20, "repeats": 1, "backends": ["evaluation:1", "process:1"]})
    base = load_or_pretrain(PretrainConfig(task=args.task), progress=False).freeze()
    raw = statistics.median(raw_steps_per_second(args.task, 3000) for _ in range(3))
    hows = [spec.split(":")[0] for spec in args.backends if spec.split(":")[0] in IN_PROCESS]
    rows = in_process_rows(base, args.task, hows, args.episodes, args.steps, args.repeats) if hows else []
    for r in rows:
        print(r, flush=True)
    for spec in args.backends:
        backend, workers = spec.split(":")
        if backend in IN_PROCESS:
            continue
        rates = steps_per_second(base, args.task, backend, int(workers), args.episodes, args.steps, args.repeats)
        rows.append({"backend": backend, "workers": int(workers), "env_steps_per_s": statistics.median(rates), "repeats": [round(r) for r in rates]})
        print(rows[-1], flush=True)
    raw_after = statistics.median(raw_steps_per_second(args.task, 3000) for _ in range(3))  # the machine's load may have changed
    sizes = sync_sizes(base)
    payload = {"args": {k: v for k, v in vars(args).items() if k not in ("runs", "smoke")}, "raw_steps_per_s": raw, "raw_steps_per_s_after": raw_after, "rows": rows, "sync_bytes": sizes}
    harness.write("scaling", payload)


if __name__ == "__main__":
    main()
