"""Shared by the benchmarks: where a result ran, and how it is written."""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).parent / "results"
NOT_RESULT_SETTINGS = ("run_dir", "progress", "logger", "persist")  # settings a finished run may differ in and still count


def machine(threads: int | None = None) -> dict:
    """Where a result ran; ``threads``: the torch threads its runs used, when not this process's."""
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads() if threads is None else threads,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def write(name: str, payload: dict, markdown: str, *, threads: int | None = None) -> None:
    """``benchmarks/results/{name}.{json,md}``; ``threads`` as :func:`machine` takes it (a table read back from run directories)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    m = machine(threads)
    (RESULTS / f"{name}.json").write_text(json.dumps({"machine": m, **payload}, indent=2, default=str))
    header = f"Machine: {m['cores']} cores ({m['cpu']}), torch {m['torch']} ({m['torch_threads']} threads), Python {m['python']}, {m['date']}.\n\n"
    (RESULTS / f"{name}.md").write_text(header + markdown + "\n")
    print(header + markdown)


def quiet() -> None:
    import warnings

    from fdtorchrl.logs import quiet_logs

    quiet_logs()
    warnings.filterwarnings("ignore")  # benchmark tables only


def cell_threads(runs) -> int | None:
    """The torch threads every one of ``runs`` (their metrics, or cells that record ``torch_threads``) ran with, ``None`` if they differ or none is given."""
    threads = {m["torch_threads"] if "torch_threads" in m else m["settings"].get("torch_threads") for m in runs}
    return threads.pop() if len(threads) == 1 else None


def finished_run(cfg) -> dict | None:
    """The metrics in ``cfg.run_dir`` if that run finished with the same settings (``NOT_RESULT_SETTINGS`` aside)."""
    done = Path(cfg.run_dir) / "metrics.json"
    if not done.is_file():
        return None
    from fdtorchrl.experiment import ExperimentConfig

    saved = json.loads(done.read_text())
    current = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    defaults = json.loads(json.dumps(dataclasses.asdict(ExperimentConfig()), default=str))
    # a setting added after the run was made counts as its default
    settings = dict(saved["settings"])
    if settings.get("base_path") == "base.pt" and current.get("base_path") is None:
        settings["base_path"] = None  # a session records its own copy of the base it pretrained or loaded
    # runs since 2026-12-15 record the resolved algorithm config: it is compared instead of the raw
    # overrides (``algo``), so a changed default counts and overrides that resolve alike are the same run
    # (the budget, updates_per_episode and batch_size, is part of the resolved config as well)
    skip = NOT_RESULT_SETTINGS + (("algo", "updates_per_episode", "batch_size") if "algo_config" in saved else ())
    same = all(settings.get(k, defaults[k]) == v for k, v in current.items() if k not in skip)
    if same and "algo_config" in saved:
        from fdtorchrl.algorithms import make_config

        resolved = json.loads(json.dumps(dataclasses.asdict(cfg.algo_config()), default=str))
        fresh = json.loads(json.dumps(dataclasses.asdict(make_config(cfg.algorithm)), default=str))
        # a field added after the run was made counts as its default, as for the settings
        same = all(saved["algo_config"].get(k, fresh[k]) == v for k, v in resolved.items())
    return saved if same else None


def run_cell(cfg, *, log_line: str = "") -> dict:
    """``fdtorchrl.run(cfg)``, or the metrics of a finished run with the same settings (see :func:`finished_run`).

    Lets a benchmark made of many runs resume where it was interrupted: a finished cell is
    read back, a cell killed mid-way continues from its last checkpoint, a cell with other
    settings is run again from scratch.
    """
    import shutil

    from fdtorchrl.session import CHECKPOINT, CONFIG, Session, config_from_dict

    saved = finished_run(cfg)
    if saved is not None:
        return saved
    run_dir = Path(cfg.run_dir)
    started = run_dir / CONFIG
    if (run_dir / CHECKPOINT).exists() and started.is_file() and config_from_dict(json.loads(started.read_text())) == dataclasses.replace(cfg, run_dir=str(run_dir)):
        m = Session.open(run_dir).run()
    else:
        shutil.rmtree(run_dir, ignore_errors=True)
        m = Session.create(cfg).run()
    print(f"{log_line}base {m['base_sr']:.2f} -> adapted {m['adapted_sr']:.2f} ({m['gain']:+.2f}) in {m['wall_time_s']:.0f} s", flush=True)
    return m


# Demos of the shared base per task, chosen so the frozen base leaves room to adapt (issue: SR roughly 30-70%).
# Seed-0 base SR over the 25 evaluation episodes (20 demos / 5 demos): assembly 0.20 / -, hammer 0.96 / 0.64,
# dial-turn 0.88 / 0.68, lever-pull 0.92 / 0.56, box-close 0.68 / 0.28, stick-push 0.76 / 0.24.
TASK_DEMOS = {"hammer-v3": 5, "dial-turn-v3": 5, "lever-pull-v3": 5, "stick-push-v3": 5}


# gym-hil's pick-cube task and its state base (benchmarks/hil.py), checked by benchmarks/hil_bases.py on 25 held-out
# initial states (seed 20000) to leave room (SR 0.15-0.85): 10 demos at action noise 0.3 read 0.68 (2026-12-23; the one
# setting measured: 453 s pretraining and 369 s evaluating on 2 cores shared by about ten processes).
HIL_TASK = "gym_hil/PandaPickCubeBase-v0"
HIL_BASE = {"task": HIL_TASK, "max_episode_steps": 100, "num_demos": 10, "action_noise": 0.3}


def task_base(task: str):
    """The shared base every benchmark uses on ``task``: the default 20-demo base unless it leaves no room
    (robosuite's Lift: :func:`fdtorchrl.experiment.lift_config`'s DDIM base)."""
    from fdtorchrl.pretrain import PretrainConfig

    if task == HIL_TASK:
        return PretrainConfig(**HIL_BASE)
    if task == "Lift":
        from fdtorchrl.experiment import lift_config

        return lift_config().base
    return PretrainConfig(task=task, num_demos=TASK_DEMOS.get(task, 20))


def expert_chunk_set(task: str, horizon: int, *, chunks: int, seed: int):
    """``(obs, chunks)``: ``chunks`` scripted-expert chunks of ``horizon`` steps from 8 noiseless demos of ``task``."""
    from fdtorchrl import keys
    from fdtorchrl.envs import make_env
    from fdtorchrl.operators.scripted import scripted_expert
    from fdtorchrl.pretrain import collect_demos, demo_chunks

    steps = task_base(task).max_episode_steps
    env = make_env(task, num_envs=8, max_episode_steps=steps)
    data = demo_chunks(collect_demos(scripted_expert(task), env, max_steps=steps, noise_std=0.0, seed=seed), horizon, labels="expert")
    env.close()
    idx = torch.randperm(data.batch_size[0], generator=torch.Generator().manual_seed(seed))[:chunks]
    return data[idx].get(keys.OBS), data[idx].get(keys.EXPERT_CHUNK)


class ZeroNoise(torch.nn.Module):
    """``w = 0`` for every observation: what a noise policy that regresses to the mean of symmetric targets deploys."""

    def __init__(self, noise_shape):
        from fdtorchrl import keys

        super().__init__()
        self.noise_shape = tuple(noise_shape)
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td):
        from fdtorchrl import keys

        obs = td.get(keys.OBS)
        td.set(keys.NOISE, obs.new_zeros(*obs.shape[:-1], *self.noise_shape))
        return td


# The pixel base of each task (camera "corner" at 64x64, plus proprioception), chosen so the frozen base leaves
# room to adapt (issue 28: SR 0.15-0.85). Chosen by benchmarks/pixel_bases.py on 25 held-out initial states (seed 20000, not the evaluation
# episodes' 10000), 20 demos each: hammer 0.40 (3000 steps); dial-turn 0.28, lever-pull 0.36 (2000 steps);
# no room: assembly 0.00, button-press-topdown 1.00 (and 0.96 from 4 demos), all at 3000 steps.
PIXEL_BASES: dict[str, dict] = {
    "hammer-v3": {"batch_size": 128},
    "dial-turn-v3": {"batch_size": 128, "train_steps": 2000},
    "lever-pull-v3": {"batch_size": 128, "train_steps": 2000},
}


def pixel_base(task: str, *, cameras: str = "corner", image_size: int = 64):
    """The image-conditioned base every pixel benchmark uses on ``task`` (:data:`PIXEL_BASES`' settings)."""
    from fdtorchrl.pretrain import PretrainConfig

    return PretrainConfig(task=task, family="pixel_flow_matching", cameras=cameras, image_size=image_size, **PIXEL_BASES.get(task, {}))
