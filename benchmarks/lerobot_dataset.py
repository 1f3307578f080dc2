"""LeRobotDatasets out and in: a session's steps exported and read back by LeRobot, trained on by
LeRobot's own ``lerobot-train``, and a base pretrained from a LeRobotDataset of scripted demos.

    python benchmarks/lerobot_dataset.py            # ~15-20 min on 2 shared cores (not resumable: one pass)
    python benchmarks/lerobot_dataset.py --smoke    # a few minutes, under runs/smoke/

Runs in the ``[lerobot]`` environment (Python 3.12, ``lerobot[dataset]``). Three parts:

1. **out**: a FlowDAgger session on MetaWorld ``hammer-v3`` with one 64x64 camera (a small pixel base,
   random-step takeovers), exported with :func:`fdtorchrl.data.lerobot.export_lerobot`; every frame of
   ``LeRobotDataset(repo_id, root=...)`` compared with the session's recorded stream: actions, state and
   intervention flags must be bit-identical, images are compared as LeRobot returns them (float32 in
   [0, 1]) against the stored uint8 / 255. Bytes per episode: the recorder's rows (logical bytes of
   ``steps/``), the blocks its files occupy, and the exported dataset.
2. **LeRobot trains on it**: ``lerobot-train`` (LeRobot's own script, its dataloader and diffusion
   policy, CPU, no hub) for 2 optimiser steps on the exported dataset; the steps it logs are counted.
3. **in**: the same base settings pretrained (a) from scripted demos directly and (b) from a
   LeRobotDataset holding those demos (:func:`~fdtorchrl.data.lerobot.rollout_frames` ->
   :func:`~fdtorchrl.data.lerobot.write_lerobot`, then ``PretrainConfig(demos_from=...)``), each
   evaluated on the same 25 initial states.

Writes benchmarks/results/lerobot_dataset.{md,json}.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

import harness

TASK, STATE_TASK = "hammer-v3", "assembly-v3"  # the camera session; the state base (the main job's task: its base is far from SR 1)


def nbytes(td) -> int:
    return sum(t.numel() * t.element_size() for t in td.values(True, True)) if td is not None else 0


def du(path: Path) -> int:
    return sum(p.stat().st_blocks * 512 for p in path.rglob("*") if p.is_file())


def size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def part_out(work: Path, episodes: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from fdtorchrl import keys
    from fdtorchrl.data.lerobot import export_lerobot, session_steps
    from fdtorchrl.data.steps import IMAGE_ROW
    from fdtorchrl.experiment import ExperimentConfig
    from fdtorchrl.pretrain import PretrainConfig
    from fdtorchrl.session import Session

    base = PretrainConfig(task=TASK, cameras="corner", image_size=64, num_demos=6, train_steps=300, hidden=64, depth=2, batch_size=64, max_episode_steps=200)
    cfg = ExperimentConfig(
        task=TASK, episodes=episodes, eval_every=episodes, eval_episodes=2, max_episode_steps=200, gate="random", random_takeover=(10, 100), takeover_steps=40,
        base=base, algo={"updates_per_episode": 20, "batch_size": 32}, run_dir=str(work / "run"), cache_dir=str(work / "cache"), progress=False, eval_in_background=False,
    )
    t0 = time.perf_counter()
    Session.create(cfg).run()
    session_s = time.perf_counter() - t0
    frames, images, _ = session_steps(work / "run")
    export_lerobot(work / "run", work / "warmup")  # the first export imports LeRobot: timed apart
    t0 = time.perf_counter()
    export_lerobot(work / "run", work / "ds", task="hammer the nail")
    export_s = time.perf_counter() - t0
    ds = LeRobotDataset("local/fdtorchrl", root=work / "ds")
    items = [ds[i] for i in range(len(ds))]
    stack = {k: torch.stack([it[k] for it in items]) for k in ("action", "observation.state", "is_intervention", "observation.images.corner", "episode_index")}
    pixels = images.get((keys.IMAGES, "corner"))[frames.get(IMAGE_ROW)].float() / 255
    diff = (stack["observation.images.corner"] - pixels).abs()
    mse = float(diff.pow(2).mean())
    return {
        "episodes": ds.meta.total_episodes,
        "frames": len(ds),
        "recorded_frames": frames.batch_size[0],
        "recorded_images": images.batch_size[0],
        "intervened_frames": int(frames.get(keys.INTERVENED).sum()),
        "actions_equal": bool(torch.equal(stack["action"], frames.get(keys.ACTION))),
        "state_equal": bool(torch.equal(stack["observation.state"], frames.get((keys.OBS, keys.STATE)))),
        "flags_equal": bool(torch.equal(stack["is_intervention"], frames.get(keys.INTERVENED).reshape(-1))),
        "episodes_equal": bool(torch.equal(stack["episode_index"] + 1, frames.get(keys.EPISODE))),
        "image_max_abs_diff": float(diff.max()),
        "image_psnr": None if mse == 0 else 10 * math.log10(1 / mse),
        "export_s_per_episode": export_s / episodes,
        "bytes_per_episode": (nbytes(frames) + nbytes(images)) / episodes,
        "frame_row_bytes": nbytes(frames) / frames.batch_size[0],
        "image_row_bytes": nbytes(images) / images.batch_size[0],
        "steps_dir_allocated_bytes_per_episode": du(work / "run" / "steps") / episodes,
        "dataset_bytes_per_episode": size(work / "ds") / episodes,
        "session_s": session_s,
        "settings": {"task": TASK, "camera": "corner", "image_size": 64, "episodes": episodes, "max_episode_steps": cfg.max_episode_steps, "execute_steps": cfg.execute_steps},
    }


def part_train(work: Path, steps: int = 2) -> dict:
    trainer = Path(sys.executable).with_name("lerobot-train")
    cmd = [
        str(trainer), "--dataset.repo_id=local/fdtorchrl", f"--dataset.root={work / 'ds'}", "--policy.type=diffusion", "--policy.push_to_hub=false", "--policy.device=cpu",
        "--policy.pretrained_backbone_weights=null", "--policy.crop_shape=null", "--policy.down_dims=[64,128]", "--policy.n_obs_steps=2", "--policy.horizon=8",
        "--policy.n_action_steps=4", f"--steps={steps}", "--batch_size=8", "--num_workers=0", f"--output_dir={work / 'train'}", "--env_eval_freq=0",
        "--save_checkpoint=false", "--log_freq=1", "--trackio.enable=false",
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"})
    log = proc.stdout + proc.stderr
    losses = [float(m) for m in re.findall(r"step:\d+ .*?loss:([0-9.]+)", log)]
    if proc.returncode != 0:
        print(log[-3000:], file=sys.stderr)
    return {
        "lerobot_train_steps": len(losses),
        "lerobot_train_losses": losses,
        "lerobot_train_rc": proc.returncode,
        "lerobot_train_s": time.perf_counter() - t0,
        "lerobot_train_command": "lerobot-train " + " ".join(a for a in cmd[1:] if not a.startswith(("--dataset.root", "--output_dir"))) + " --dataset.root=DATASET --output_dir=OUT",
    }


def part_in(work: Path, demos: int, train_steps: int, eval_episodes: int) -> dict:
    from fdtorchrl.data.lerobot import rollout_frames, write_lerobot
    from fdtorchrl.envs import TaskEnv, make_env
    from fdtorchrl.evaluation import Evaluation
    from fdtorchrl.modules.noise_policy import StandardNormalNoise
    from fdtorchrl.operators.scripted import scripted_expert
    from fdtorchrl.policies.steered import SteeredPolicy
    from fdtorchrl.pretrain import PretrainConfig, collect_demos, pretrain_base

    direct = PretrainConfig(task=STATE_TASK, num_demos=demos, train_steps=train_steps)
    env = make_env(direct.task, num_envs=direct.num_demos, max_episode_steps=direct.max_episode_steps)
    rollout = collect_demos(scripted_expert(direct.task), env, max_steps=direct.max_episode_steps, noise_std=direct.action_noise, seed=direct.seed)
    env.close()
    frames, images = rollout_frames(rollout)
    write_lerobot(frames, images, work / "demos", fps=80, task=STATE_TASK)
    bases, times = {}, {}
    for name, cfg in (("direct", direct), ("dataset", dataclasses.replace(direct, demos_from=str(work / "demos")))):
        t0 = time.perf_counter()
        bases[name] = pretrain_base(cfg, progress=False)
        times[name] = time.perf_counter() - t0
    srs = {}
    for name, base in bases.items():
        evaluation = Evaluation(TaskEnv(STATE_TASK, max_episode_steps=300), base, episodes=eval_episodes, seed=10_000, execute_steps=4, max_steps=300)
        try:
            srs[name] = evaluation.run(SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(10_000)))).success_rate
        finally:
            evaluation.close()
    a, b = bases["direct"].state_dict(), bases["dataset"].state_dict()
    return {
        "pretrained_from_dataset_sr": srs["dataset"],
        "pretrained_direct_sr": srs["direct"],
        "pretrained_weights_max_abs_diff": max(float((a[k].float() - b[k].float()).abs().max()) for k in a),
        "pretrain_s": times,
        "demo_episodes": frames.get("episode").unique().numel(),
        "demo_frames": frames.batch_size[0],
        "in_settings": {"task": STATE_TASK, "num_demos": demos, "train_steps": train_steps, "eval_episodes": eval_episodes, "eval_seed": 10_000},
    }


KEYS = ("episodes", "frames", "actions_equal", "state_equal", "flags_equal", "image_max_abs_diff", "image_psnr", "export_s_per_episode", "bytes_per_episode",
        "lerobot_train_steps", "pretrained_from_dataset_sr", "pretrained_direct_sr")


def table(payload: dict) -> str:
    """The md of ``results/lerobot_dataset.json``."""
    return report({**payload["details"], **{k: payload[k] for k in KEYS}})


def report(r: dict) -> str:
    psnr = "inf (identical)" if r["image_psnr"] is None else f"{r['image_psnr']:.1f} dB"
    s = r["settings"]
    lines = [
        f"A FlowDAgger session on MetaWorld `{s['task']}` with one {s['image_size']}x{s['image_size']} camera (`{s['camera']}`), {s['episodes']} episodes of "
        f"{s['max_episode_steps']} steps (random-step takeovers), exported with `export_lerobot` and read back with LeRobot's `LeRobotDataset(repo_id, root=...)` "
        "(lerobot 0.7.1, format v3.0, image mode). Command: `python benchmarks/lerobot_dataset.py` (in the `[lerobot]` environment). Timings taken on 2 cores shared with other processes.",
        "",
        "| what | value |",
        "|---|---|",
        f"| episodes / frames exported | {r['episodes']} / {r['frames']} (recorded: {r['recorded_frames']} frames, {r['recorded_images']} rendered images, {r['intervened_frames']} intervened frames) |",
        f"| actions / state / intervention flags bit-identical | {r['actions_equal']} / {r['state_equal']} / {r['flags_equal']} |",
        f"| images: max abs diff (LeRobot's float vs uint8 / 255), PSNR | {r['image_max_abs_diff']:.3g}, {psnr} |",
        f"| export, s per episode (LeRobot already imported) | {r['export_s_per_episode']:.2f} |",
        f"| recorder bytes per episode (rows of `steps/`) | {r['bytes_per_episode']:,.0f} ({r['frame_row_bytes']:.0f} B per frame, {r['image_row_bytes']:,.0f} B per rendered image) |",
        f"| `steps/` blocks on disk per episode (sparse files) | {r['steps_dir_allocated_bytes_per_episode']:,.0f} |",
        f"| exported dataset bytes per episode (PNG in parquet) | {r['dataset_bytes_per_episode']:,.0f} |",
        f"| `lerobot-train` optimiser steps on the export (diffusion policy, CPU) | {r['lerobot_train_steps']} (losses {', '.join(f'{x:.3f}' for x in r['lerobot_train_losses'])}; exit code {r['lerobot_train_rc']}) |",
        "",
        f"Pretraining from a LeRobotDataset: the state base of `{r['in_settings']['task']}` ({r['in_settings']['num_demos']} scripted demos, "
        f"{r['in_settings']['train_steps']} training steps), once from the demos directly and once from a LeRobotDataset holding them "
        f"(`PretrainConfig(demos_from=...)`, {r['demo_episodes']} episodes, {r['demo_frames']} frames); SR on {r['in_settings']['eval_episodes']} fixed initial states:",
        "",
        "| base | SR | pretraining (s; direct: collecting the demos in the simulator included, dataset: reading them) |",
        "|---|---|---|",
        f"| pretrained from the demos directly | {r['pretrained_direct_sr']:.2f} | {r['pretrain_s']['direct']:.0f} |",
        f"| pretrained from the LeRobotDataset | {r['pretrained_from_dataset_sr']:.2f} | {r['pretrain_s']['dataset']:.0f} |",
        "",
        f"Largest weight difference between the two bases: {r['pretrained_weights_max_abs_diff']:.3g} (the dataset holds the demos' float32 "
        "observations and actions exactly, so the same chunks in the same order train the same base).",
        "",
        "A frame between two decision points carries the last image the policy saw (rendered at the decision point); only rendered images are stored in `steps/`. "
        "The JSON's `image_psnr` is null where the images are identical (infinite PSNR).",
        "",
        f"LeRobot's training command: `{r['lerobot_train_command']}`.",
    ]
    return "\n".join(lines)


def main() -> None:
    p = harness.parser(__doc__, "lerobot-dataset")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--train_steps", type=int, default=3000)
    p.add_argument("--eval_episodes", type=int, default=25)
    args = harness.parse(p, smoke={"episodes": 1, "demos": 3, "train_steps": 20, "eval_episodes": 2})
    work = Path(args.runs)  # one pass: what an earlier pass left there is started over
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    out = part_out(work, args.episodes)
    out.update(part_train(work))
    out.update(part_in(work, args.demos, args.train_steps, args.eval_episodes))
    payload = {**{k: out[k] for k in KEYS}, "details": {k: v for k, v in out.items() if k not in KEYS}}
    harness.write("lerobot_dataset", payload, threads=1)


if __name__ == "__main__":
    main()
