"""The adaptation experiment, top to bottom: base, operator, deploy / correct / invert / train, evaluate.

``run(ExperimentConfig())`` is the main job: it pretrains (or loads) the base,
evaluates it, adapts it with the chosen algorithm for ``episodes`` episodes
with the operator in the loop, evaluates every ``eval_every`` episodes on the
same fixed initial states, and writes a run directory.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

import fdtorchrl.algorithms  # noqa: F401  (registers every algorithm)
from fdtorchrl import keys
from fdtorchrl.algorithms.base import build, make_config
from fdtorchrl.envs.metaworld import make_metaworld_env
from fdtorchrl.evaluation import evaluate
from fdtorchrl.io import atomic_json_dump, atomic_torch_save
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.operators.base import Gate
from fdtorchrl.operators.gating import AnyGate, DisagreementGate, RandomStepGate
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.operators.scripted import MetaWorldExpert
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.pretrain import NoisyExpertPolicy, PretrainConfig, load_or_pretrain

log = logging.getLogger(__name__)


_LOGGER_PACKAGES = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb"}


@dataclass
class ExperimentConfig:
    """The main job's settings; every field can be overridden from the command line.

    Attributes:
        task: MetaWorld v3 task.
        algorithm: registered algorithm name (``fdtorchrl.algorithms.ALGORITHMS``).
        seed: seeds the adaptation episodes, the noise policy and (unless ``base_seed``) the base.
        base_seed: seed of the base policy (``None``: ``seed``).
        episodes: adaptation episodes.
        eval_every: evaluate after every this many episodes.
        eval_episodes: evaluation episodes (one batched env each).
        eval_seed: initial states of the evaluation episodes (the same at every evaluation).
        max_episode_steps: episode horizon.
        execute_steps: actions played per chunk before resampling (receding horizon).
        gate: ``"disagreement"``, ``"random"`` or ``"both"``.
        disagreement_threshold: L2 action gap above which the operator takes over.
        random_takeover: ``(low, high)`` step range of the random gate.
        takeover_steps: steps the operator keeps control (``None``: rest of the episode).
        base: how the base policy is made (see :class:`PretrainConfig`).
        algo: overrides of the algorithm's config dataclass.
        run_dir: output directory (default ``runs/<task>-<algorithm>-s<seed>-<time>``).
        cache_dir: where pretrained bases are cached (default ``$FDTORCHRL_CACHE`` or ``~/.cache/fdtorchrl``).
        progress: show progress bars.
        torch_threads: intra-op threads of torch (1 is fastest for these small networks on 2 cores).
        logger: TorchRL logger for per-episode and evaluation metrics under ``<run_dir>/logs``:
            ``"csv"``, ``"tensorboard"`` or ``"wandb"`` (when installed), ``""`` for none.
    """

    task: str = "assembly-v3"
    algorithm: str = "flowdagger"
    seed: int = 0
    base_seed: int | None = None
    episodes: int = 50
    eval_every: int = 10
    eval_episodes: int = 25
    eval_seed: int = 10_000
    max_episode_steps: int = 300
    execute_steps: int = 4
    gate: str = "disagreement"
    disagreement_threshold: float = 0.5
    random_takeover: tuple[int, int] = (20, 120)
    takeover_steps: int | None = 16
    base: PretrainConfig = field(default_factory=PretrainConfig)
    algo: dict[str, Any] = field(default_factory=dict)
    run_dir: str | None = None
    cache_dir: str | None = None
    progress: bool = True
    torch_threads: int = 1
    logger: str = "csv"

    def __post_init__(self):
        if self.logger and self.logger not in _LOGGER_PACKAGES:
            raise ValueError(f"logger must be one of {sorted(_LOGGER_PACKAGES)} or '', got {self.logger!r}")
        if self.gate not in ("disagreement", "random", "both"):
            raise ValueError(f"gate must be 'disagreement', 'random' or 'both', got {self.gate!r}")
        if self.episodes < 0 or self.eval_every < 1 or self.eval_episodes < 1:
            raise ValueError(f"need episodes >= 0, eval_every >= 1, eval_episodes >= 1; got {self.episodes}, {self.eval_every}, {self.eval_episodes}")

    def base_config(self) -> PretrainConfig:
        seed = self.seed if self.base_seed is None else self.base_seed
        return dataclasses.replace(self.base, task=self.task, seed=seed)


def make_logger(cfg: ExperimentConfig, run_dir: Path):
    """TorchRL's logger named by ``cfg.logger`` (``None`` for ``""``); a missing package is named."""
    if not cfg.logger:
        return None
    from torchrl.record.loggers import get_logger

    try:
        return get_logger(cfg.logger, logger_name=str(run_dir / "logs"), experiment_name=f"{cfg.task}-{cfg.algorithm}-s{cfg.seed}")
    except ImportError as err:
        pkg = _LOGGER_PACKAGES[cfg.logger]
        raise ImportError(f"logger {cfg.logger!r} needs the {pkg!r} package (pip install {pkg}), or pick --logger csv") from err


def make_gate(cfg: ExperimentConfig) -> Gate:
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    disagreement = DisagreementGate(threshold=cfg.disagreement_threshold)
    random = RandomStepGate(low=cfg.random_takeover[0], high=cfg.random_takeover[1], generator=gen)
    return {"disagreement": disagreement, "random": random, "both": AnyGate(disagreement, random)}[cfg.gate]


def make_behaviour(cfg: ExperimentConfig, adapter, executor: ChunkExecutor):
    """What runs the adaptation episodes, as the adapter asks (see ``Adapter.collects``)."""
    if adapter.collects == "intervention":
        return InterventionPolicy(executor, MetaWorldExpert(cfg.task), make_gate(cfg), takeover_steps=cfg.takeover_steps)
    if adapter.collects == "demonstration":  # demos collected like the base's own (same noise, same labels)
        return NoisyExpertPolicy(MetaWorldExpert(cfg.task), noise_std=cfg.base.action_noise, generator=torch.Generator().manual_seed(cfg.seed + 2))
    return executor


def run(cfg: ExperimentConfig) -> dict[str, Any]:
    """Run the experiment; returns (and writes to ``<run_dir>/metrics.json``) its metrics."""
    t_start = time.perf_counter()
    torch.set_num_threads(cfg.torch_threads)
    run_dir = Path(cfg.run_dir or f"runs/{cfg.task}-{cfg.algorithm}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)

    # --- the frozen base -------------------------------------------------
    base = load_or_pretrain(cfg.base_config(), cache_dir=cfg.cache_dir, progress=cfg.progress)
    eval_env = make_metaworld_env(cfg.task, num_envs=cfg.eval_episodes, max_episode_steps=cfg.max_episode_steps)
    train_env = make_metaworld_env(cfg.task, num_envs=1, seed=cfg.seed, max_episode_steps=cfg.max_episode_steps)
    obs_dim = train_env.observation_spec[keys.OBS].shape[-1]

    def eval_point(actor, episode: int) -> dict[str, Any]:
        res = evaluate(actor, eval_env, seed=cfg.eval_seed, execute_steps=cfg.execute_steps, max_steps=cfg.max_episode_steps)
        return {"episode": episode, "success_rate": res.success_rate, "successes": res.successes, "env_steps": res.env_steps, "steps_per_second": res.steps_per_second}

    base_actor = SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(cfg.eval_seed)))
    base_eval = eval_point(base_actor, 0)

    # --- the algorithm and the operator ----------------------------------
    torch.manual_seed(cfg.seed)  # after the base: a cached and a fresh base give the same run
    adapter = build(cfg.algorithm, base, obs_dim=obs_dim, config=make_config(cfg.algorithm, **cfg.algo))
    executor = ChunkExecutor(adapter.actor, execute_steps=cfg.execute_steps)
    behaviour = make_behaviour(cfg, adapter, executor)

    # --- adaptation: deploy, correct, invert, train ----------------------
    logger = make_logger(cfg, run_dir)
    if logger is not None:
        logger.log_scalar("eval/success_rate", base_eval["success_rate"], step=0)
    evals = [dict(base_eval)]
    totals = {"intervened_episodes": 0, "intervened_steps": 0, "successful_episodes": 0, "updates": 0, "kept": 0, "dropped": 0, "corrections": 0, "autonomous": 0, "env_steps": 0}
    bar = tqdm(range(1, cfg.episodes + 1), desc=f"{cfg.algorithm} on {cfg.task}", disable=not cfg.progress)
    for episode in bar:
        behaviour.reset_state()
        rollout = train_env.rollout(cfg.max_episode_steps, behaviour, break_when_any_done=True)
        totals["env_steps"] += rollout.numel()
        if keys.INTERVENED in rollout.keys():
            steps = int(rollout.get(keys.INTERVENED).sum())
            totals["intervened_steps"] += steps
            totals["intervened_episodes"] += int(steps > 0)
        totals["successful_episodes"] += int(rollout.get((keys.NEXT, keys.SUCCESS)).any())
        step_metrics = {**adapter.observe(rollout), **adapter.update()}
        for k, v in step_metrics.items():
            if k in totals:
                totals[k] += v
        if episode % cfg.eval_every == 0 or episode == cfg.episodes:
            evals.append(eval_point(adapter.actor, episode))
            if logger is not None:
                logger.log_scalar("eval/success_rate", evals[-1]["success_rate"], step=episode)
        if logger is not None:
            for k, v in step_metrics.items():
                logger.log_scalar(f"train/{k}", float(v), step=episode)
        bar.set_postfix(sr=evals[-1]["success_rate"], interventions=totals["intervened_episodes"])

    # --- outputs -----------------------------------------------------------
    final = evals[-1]
    metrics = {
        "task": cfg.task,
        "algorithm": cfg.algorithm,
        "seed": cfg.seed,
        "base_sr": base_eval["success_rate"],
        "adapted_sr": final["success_rate"],
        "gain": final["success_rate"] - base_eval["success_rate"],
        "evaluations": evals,
        "eval_initial_state_seeds": [cfg.eval_seed + i for i in range(cfg.eval_episodes)],
        "totals": totals,
        "wall_time_s": time.perf_counter() - t_start,
        "settings": dataclasses.asdict(cfg),
        "run_dir": str(run_dir),
    }
    atomic_json_dump(metrics, run_dir / "metrics.json")
    atomic_torch_save(base.checkpoint(), run_dir / "base.pt")
    for name, ckpt in adapter.checkpoints().items():
        atomic_torch_save(ckpt, run_dir / f"{name}.pt")
    plot_success(evals, base_eval["success_rate"], run_dir / "success_rate.png", title=f"{cfg.algorithm} on {cfg.task} (seed {cfg.seed})")
    eval_env.close()
    train_env.close()
    return metrics


def plot_success(evals: list[dict], base_sr: float, path: Path, *, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([e["episode"] for e in evals], [e["success_rate"] for e in evals], marker="o", color="tab:green", label="adapted")
    ax.axhline(base_sr, ls="--", color="gray", label="frozen base")
    ax.set_xlabel("adaptation episodes")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_summary(m: dict[str, Any]) -> str:
    t = m["totals"]
    rows = [
        ("base SR", f"{m['base_sr']:.2f}"),
        ("adapted SR", f"{m['adapted_sr']:.2f}"),
        ("gain", f"{m['gain']:+.2f}"),
        ("interventions (episodes / steps)", f"{t['intervened_episodes']} / {t['intervened_steps']}"),
        ("inverted chunks kept / dropped", f"{t['kept']} / {t['dropped']}"),
        ("autonomous chunks stored", f"{t['autonomous']}"),
        ("optimiser steps", f"{t['updates']}"),
        ("wall time", f"{m['wall_time_s']:.0f} s"),
        ("run directory", m["run_dir"]),
    ]
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
