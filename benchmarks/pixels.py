"""FlowDAgger on an image-conditioned base: cameras plus proprioception, no object state.

    python benchmarks/pixels.py                                  # every task x encoder x seed below
    python benchmarks/pixels.py --tasks hammer-v3 --seeds 0 --encoders base_features
    python benchmarks/pixels.py --finished-only                  # the table of the cells run so far

Each cell is a whole session: the task's pixel base (pretrained once from scripted demos rendered at
chunk boundaries, cached; the same base for every seed), 50 adaptation episodes with the scripted
teacher reading the privileged state, 25 fixed evaluation episodes before and after. The noise
policy's observation encoder is the cell's: ``base_features`` (the default for a dict observation),
``own_conv``, or ``state_mlp`` on the state-only base of the same task (the reference). Evaluation
runs in the session's process, so its timers see every simulator step and every render: ``simulate_s``
is every ``MetaWorldTask.step``, ``render_s`` every render of ``RenderCameras``, ``session_s`` the
sessions' wall time. ``bytes_per_chunk``: the bytes every buffer of a session spends on one stored
correction chunk; ``raw_bytes_per_chunk``: its images (uint8) plus its state. A finished cell is
read back from its run directory (with its timers, ``<run>.timing.json`` beside it), so an interrupted run resumes.
Writes benchmarks/results/pixels.{md,json}.

    python benchmarks/pixels.py --held-out hammer-v3 '{"batch_size": 128}'

chooses a task's pixel base (:data:`harness.PIXEL_BASES`): pretrains (or loads) it with those ``PretrainConfig``
settings and prints the frozen base's SR on 25 initial states of seed 20000, apart from the sessions' evaluation
episodes (seed 10000), so choosing a base never looks at the episodes a result is measured on.

    python benchmarks/pixels.py --probe

asks what the ``base_features`` encoder can see: on each task, the frozen pixel base (N(0, I) noise) plays 12
episodes of 300 steps (seed 777); at every decision, the object's position (privileged state, entries 4:7) is
regressed (ridge, standardised inputs) from the hand alone (position and gripper), from the base's features, and
from the features of an untrained base of the same architecture (torch seed 0); fit on 8 episodes, R² on the other 4.
Writes benchmarks/results/pixels_probe.{md,json}.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import harness
import torch

ENCODERS = ("base_features", "own_conv", "state_mlp")
DEFAULT_TASKS = ("hammer-v3", "dial-turn-v3", "lever-pull-v3")  # the tasks whose pixel base leaves room (harness.PIXEL_BASES)


class Timers:
    """Seconds in the simulator and the renderer, and renders, while a cell runs in this process."""

    def __init__(self):
        from fdtorchrl.envs.cameras import RenderCameras
        from fdtorchrl.envs.metaworld import MetaWorldTask

        self.simulate_s = self.render_s = 0.0
        self.renders = 0
        step, render = MetaWorldTask.step, RenderCameras._render
        timers = self

        def timed_step(task, action):
            t0 = time.perf_counter()
            try:
                return step(task, action)
            finally:
                timers.simulate_s += time.perf_counter() - t0

        def timed_render(transform, mask):
            t0 = time.perf_counter()
            try:
                return render(transform, mask)
            finally:
                timers.render_s += time.perf_counter() - t0
                timers.renders += int(mask.sum())

        MetaWorldTask.step, RenderCameras._render = timed_step, timed_render

    def read(self) -> dict:
        return {"simulate_s": self.simulate_s, "render_s": self.render_s, "renders": self.renders}


def buffer_bytes(run_dir: Path) -> dict:
    """Bytes per row of each buffer of a finished session, and a correction's raw bytes (its observation)."""
    from fdtorchrl.data.memmap import read_layout

    rows = {}
    for directory in sorted((run_dir / "buffers").iterdir()):
        _, layout = read_layout(directory)
        rows[directory.name.split("_x")[0]] = {key: dtype.itemsize * _numel(shape[1:]) for key, (dtype, shape) in layout.items() if key != "index"}
    corrections = rows.get("corrections", {})
    raw = sum(v for k, v in corrections.items() if k.startswith("observation"))
    per_chunk = sum(sum(rows.get(name, {}).values()) for name in ("corrections", "interventions"))
    return {"bytes_per_chunk": per_chunk, "raw_bytes_per_chunk": raw, "autonomous_bytes_per_row": sum(rows.get("autonomous", {}).values()), "rows": rows}


def _numel(shape) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


HELD_OUT_SEED = 20_000


def held_out(task: str, settings: dict) -> dict:
    """The frozen pixel base's SR on 25 held-out initial states (``--held-out``), with its pretraining and evaluation seconds."""
    import torch

    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.experiment import ExperimentConfig, task_env
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import SteeredPolicy
    from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

    base_cfg = PretrainConfig(task=task, **{"cameras": "corner", **settings})
    t0 = time.perf_counter()
    base = load_or_pretrain(base_cfg, threads=1)
    t1 = time.perf_counter()
    cfg = ExperimentConfig(task=task, base=base_cfg)
    evaluation = Evaluation(task_env(cfg), base, episodes=25, seed=HELD_OUT_SEED, execute_steps=base_cfg.horizon, max_steps=cfg.max_episode_steps)
    result = evaluation.run(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(HELD_OUT_SEED))))
    return {"task": task, "settings": settings, "held_out_sr": result.success_rate, "pretrain_s": t1 - t0, "eval_s": time.perf_counter() - t1}


def ridge_r2(x: torch.Tensor, y: torch.Tensor, train: torch.Tensor, lam: float = 1e-2) -> float:
    """R² on the rows not in ``train`` of a ridge regression of ``y`` on ``x`` fit on ``train``, averaged over the varying columns of ``y``."""
    mu, sd = x[train].mean(0), x[train].std(0).clamp_min(1e-6)
    x = torch.cat([(x - mu) / sd, torch.ones(len(x), 1)], 1).double()
    a, b, y = x[train], x[~train], y.double()
    w = torch.linalg.solve(a.T @ a + lam * len(a) * torch.eye(a.shape[1], dtype=a.dtype), a.T @ y[train])
    residual, total = ((b @ w - y[~train]) ** 2).sum(0), ((y[~train] - y[~train].mean(0)) ** 2).sum(0)
    return float((1 - residual / total)[y[~train].std(0) > 1e-4].mean())


def probe(task: str) -> dict:
    """What a linear read-out recovers of the object's position at the base's decisions (see the module's docstring)."""
    from fdtorchrl import keys
    from fdtorchrl.envs.deployment import DeploymentEnv
    from fdtorchrl.experiment import ExperimentConfig, task_env
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
    from fdtorchrl.pretrain import load_or_pretrain

    cfg = harness.pixel_base(task)
    base = load_or_pretrain(cfg, threads=1)
    env = DeploymentEnv(task_env(ExperimentConfig(task=task, base=cfg)), base, num_envs=12, seed=777)()
    actor = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():
        td = env.rollout(300, ChunkExecutor(actor, execute_steps=cfg.horizon), break_when_any_done=False, auto_reset=True)
        env.close()
        rows = td.get(keys.CHUNK_START).squeeze(-1).nonzero()
        obs, state = td.get(keys.OBS)[rows[:, 0], rows[:, 1]], td.get(keys.PRIVILEGED)[rows[:, 0], rows[:, 1]]
        torch.manual_seed(0)  # the untrained base's draws
        untrained = type(base)(base.config)
        inputs = {"hand": state[:, :4], "base_features": base.features(base.encode(obs)), "untrained_base_features": untrained.features(untrained.encode(obs))}
    train = rows[:, 0] < 8
    return {"task": task, "decisions": len(rows), "r2": {name: ridge_r2(x.float(), state[:, 4:7], train) for name, x in inputs.items()}}


def probe_table(d: dict) -> str:
    lines = ["What the default encoder (`base_features`) can see: R² of a ridge read-out of the object's position at the frozen pixel base's decisions "
             "(12 episodes of 300 steps, seed 777, fit on 8, scored on 4), from the hand alone (position, gripper), from the base's features, and from an "
             "untrained base's features (same architecture). Command: `python benchmarks/pixels.py --probe`.", "",
             "| task | decisions | hand | base features | untrained base's features | base_features gain (pixels.md) |", "|---|---|---|---|---|---|"]
    for c in d["cells"]:
        r = c["r2"]
        lines.append(f"| {c['task']} | {c['decisions']} | {r['hand']:.2f} | {r['base_features']:.2f} | {r['untrained_base_features']:.2f} | {c['gain']} |")
    return "\n".join(lines)


TABLES = {"pixels_probe": probe_table}


def cell_config(task: str, encoder: str, seed: int, args):
    from fdtorchrl.experiment import ExperimentConfig

    base = harness.task_base(task) if encoder == "state_mlp" else harness.pixel_base(task, cameras=args.cameras, image_size=args.image_size)
    run_dir = Path(args.runs) / f"{task}-{encoder}-s{seed}"
    return ExperimentConfig(task=task, seed=seed, base_seed=0, episodes=args.episodes, eval_every=args.episodes, eval_episodes=args.eval_episodes,
                            base=base, algo={"encoder": encoder}, eval_in_background=False, run_dir=str(run_dir), progress=False, logger="")


def main() -> None:
    p = harness.parser(__doc__, "pixels")
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    p.add_argument("--encoders", nargs="+", default=list(ENCODERS), choices=ENCODERS)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--eval-episodes", type=int, default=25)
    p.add_argument("--cameras", default="corner")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--finished-only", action="store_true", help="write the table of the cells that have finished; run none")
    p.add_argument("--probe", action="store_true", help="what the base's features say of the object (pixels_probe.md); runs no session")
    p.add_argument("--held-out", nargs="+", metavar=("TASK", "SETTINGS"), help="a pixel base's SR on held-out initial states (TASK, its PretrainConfig settings as json); runs no cell")
    args = harness.parse(p, smoke={"tasks": ["hammer-v3"], "encoders": ["base_features"], "seeds": [0]})
    if args.held_out:
        if len(args.held_out) > 2:
            p.error(f"--held-out takes TASK and at most one json of settings, got {args.held_out}")
        return print(json.dumps(held_out(args.held_out[0], json.loads(args.held_out[1]) if len(args.held_out) == 2 else {})))
    if args.probe:
        committed = json.loads((harness.RESULTS / "pixels.json").read_text())["cells"] if (harness.RESULTS / "pixels.json").is_file() else []
        gains = {t: [c["gain"] for c in committed if c["task"] == t and c["encoder"] == "base_features"] for t in args.tasks}
        cells = [probe(t) | {"gain": f"{statistics.mean(gains[t]):+.2f}" if gains[t] else "-"} for t in args.tasks]
        return harness.write("pixels_probe", {"cells": cells})
    timers = Timers()
    cells, timing = [], []
    for task in args.tasks:
        for encoder in args.encoders:
            for seed in args.seeds:
                cfg = cell_config(task, encoder, seed, args)
                side = Path(cfg.run_dir).with_suffix(".timing.json")  # beside the run directory, which holds the session's files alone
                if args.finished_only and (harness.finished_run(cfg) is None or not side.is_file()):
                    continue  # a table of what has run: its coverage line counts the cells left out
                before = timers.read()
                m = harness.session(cfg, log_line=f"{task} {encoder} seed {seed}: ")
                if not side.is_file():  # a cell run now: its timers (a finished cell read back keeps the ones it saved)
                    after = timers.read()
                    side.write_text(json.dumps({k: after[k] - before[k] for k in after} | {"session_s": m["wall_time_s"]}))
                t = json.loads(side.read_text())
                cell = {"task": task, "encoder": encoder, "seed": seed, "base_sr": m["base_sr"], "adapted_sr": m["adapted_sr"], "gain": m["gain"],
                        "session_s": t["session_s"], "simulate_s": t["simulate_s"], "render_s": t["render_s"], "renders": t["renders"],
                        "kept": m["totals"].get("kept", 0), "intervened_steps": m["totals"].get("intervened_steps", 0)}
                if encoder != "state_mlp":
                    cell.update({k: v for k, v in buffer_bytes(Path(cfg.run_dir)).items() if k != "rows"})
                cells.append(cell)
                timing.append(t)
                report(cells, args)


def report(cells: list[dict], args) -> None:
    default = "base_features"
    pixel = [c for c in cells if c["encoder"] == default]  # the timing fields: the default encoder's sessions (own_conv's apart, below)
    session_s, simulate_s, render_s = (sum(c[k] for c in pixel) for k in ("session_s", "simulate_s", "render_s"))
    renders = sum(c["renders"] for c in pixel)
    first = next((c for c in cells if c["encoder"] == default and "bytes_per_chunk" in c), None)
    payload = {
        "cells": [{k: c[k] for k in ("task", "encoder", "seed", "base_sr", "adapted_sr", "gain")} for c in cells],
        "default_encoder": default,
        "renders_per_s": renders / render_s if render_s else None,
        "session_s": session_s, "simulate_s": simulate_s, "render_s": render_s,
        "bytes_per_chunk": first["bytes_per_chunk"] if first else None, "raw_bytes_per_chunk": first["raw_bytes_per_chunk"] if first else None,
        "cells_detail": cells, "args": {k: v for k, v in vars(args).items() if k != "runs"},  # where the runs lie is this machine's business
    }
    harness.write("pixels", payload)


def table(d: dict) -> str:
    args, cells, default = argparse.Namespace(**d["args"]), d["cells_detail"], d["default_encoder"]
    pixel = [c for c in cells if c["encoder"] == default]
    session_s, simulate_s, render_s, renders = d["session_s"], d["simulate_s"], d["render_s"], sum(c["renders"] for c in pixel)
    first, payload = next((c for c in cells if c["encoder"] == default and "bytes_per_chunk" in c), None), d
    lines = [
        f"FlowDAgger on the image-conditioned base: camera(s) `{args.cameras}` at {args.image_size}x{args.image_size} plus proprioception (hand position, gripper), "
        f"no object state; {args.episodes} adaptation episodes, {args.eval_episodes} fixed evaluation episodes per point; one pixel base per task (base seed 0), "
        "adaptation seeds as listed. `state_mlp` runs on the state-only base of the same task (the reference). Command: `python benchmarks/pixels.py`.",
        "",
        f"{harness.coverage(len(cells), len(args.tasks) * len(args.encoders) * len(args.seeds))}.",
        "",
        "| task | encoder | seed | base SR | adapted SR | gain | session (s) | simulate (s) | render (s) | renders |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        lines.append(f"| {c['task']} | {c['encoder']} | {c['seed']} | {c['base_sr']:.2f} | {c['adapted_sr']:.2f} | {c['gain']:+.2f} | {c['session_s']:.0f} | {c['simulate_s']:.1f} | {c['render_s']:.1f} | {c['renders']} |")
    lines += ["", "| encoder | cells | mean gain | spread (sd) |", "|---|---|---|---|"]
    for enc in args.encoders:
        gains = [c["gain"] for c in cells if c["encoder"] == enc]
        if gains:
            sd = statistics.stdev(gains) if len(gains) > 1 else 0.0
            lines.append(f"| {enc}{' (default)' if enc == default else ''} | {len(gains)} | **{statistics.mean(gains):+.2f}** | {sd:.2f} |")
    tasks = list(dict.fromkeys(c["task"] for c in cells))
    lines += ["", "Mean gain per task (cells):", "", "| task | " + " | ".join(args.encoders) + " |", "|---|" + "---|" * len(args.encoders)]
    for task in tasks:
        row = []
        for enc in args.encoders:
            mine = [c for c in cells if c["task"] == task and c["encoder"] == enc]
            row.append(f"{statistics.mean(c['gain'] for c in mine):+.2f} ({len(mine)}; base {mine[0]['base_sr']:.2f})" if mine else "-")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    if pixel and simulate_s + render_s:
        lines += ["", f"Pixel sessions of the default encoder: {session_s:.0f} s wall ÷ ({simulate_s:.0f} s physics + {render_s:.0f} s rendering) = **{session_s / (simulate_s + render_s):.2f}** (bar ≤ 2.0); "
                  f"{renders} renders, {payload['renders_per_s']:.0f} renders/s."]
        own = [c for c in cells if c["encoder"] == "own_conv"]
        if own:
            wall, busy = sum(c["session_s"] for c in own), sum(c["simulate_s"] + c["render_s"] for c in own)
            lines.append(f"`own_conv` sessions (its conv trained at every update): {wall:.0f} s wall ÷ {busy:.0f} s physics + rendering = {wall / busy:.2f}.")
    if first:
        lines.append(f"Bytes per stored correction chunk (every buffer holding it): {first['bytes_per_chunk']}; its images plus state: {first['raw_bytes_per_chunk']} "
                     f"(ratio **{first['bytes_per_chunk'] / first['raw_bytes_per_chunk']:.3f}**, bar ≤ 1.1); an autonomous chunk: {first['autonomous_bytes_per_row']} bytes (the base's features, no images).")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
