"""An adaptation session that survives crashes: everything needed to resume lives in its run directory.

``Session.create(cfg).run()`` is the main job; ``Session.open(run_dir).run()``
continues a killed one. After every episode the session writes, in this order:

1. the episode's data into the adapter's replay buffers, memory-mapped under
   ``buffers/`` (TorchRL :class:`~torchrl.data.LazyMemmapStorage`), including the
   raw corrections, independent of their inverted targets;
2. one line of metrics to ``episodes.jsonl``;
3. ``session.pt``, atomically (temporary file, fsync, rename): the adapter's
   weights, optimiser and generator states and buffer lengths, the counters,
   every random generator of the loop (torch's, the gate's, the env's episode
   generator), the evaluations so far and the base's fingerprint.

A kill at any moment leaves the previous ``session.pt`` loadable; data written
after it lies past the buffer lengths it records and is overwritten on resume,
so at most the episode in progress is lost. A resumed session replays that
episode from the same generator states, so on one CPU thread it reaches the
same numbers, bit for bit, as a session that was never killed (tested).
``config.json`` (written once) holds the settings.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

import fdtorchrl.algorithms  # noqa: F401  (registers every algorithm)
from fdtorchrl import keys
from fdtorchrl.algorithms.base import Adapter, build, make_config
from fdtorchrl.envs import make_env
from fdtorchrl.envs.common import episode_rng_state, set_episode_rng_state
from fdtorchrl.evaluation import evaluate
from fdtorchrl.experiment import ExperimentConfig, make_behaviour, make_logger, plot_success
from fdtorchrl.io import CHECKPOINT, CONFIG, atomic_json_dump, atomic_torch_save, atomic_write, safe_torch_load
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.pretrain import PretrainConfig, load_or_pretrain

log = logging.getLogger(__name__)

EPISODES = "episodes.jsonl"
FORMAT = 1
_TOTALS = ("intervened_episodes", "intervened_steps", "successful_episodes", "updates", "kept", "dropped", "rejected", "corrections", "autonomous", "env_steps")


def config_from_dict(d: dict[str, Any]) -> ExperimentConfig:
    """The :class:`ExperimentConfig` that ``dataclasses.asdict`` (or ``config.json``) describes."""
    d = dict(d)
    d["base"] = PretrainConfig(**d["base"])
    d["random_takeover"] = tuple(d["random_takeover"])
    return ExperimentConfig(**d)


class Session:
    """One adaptation session in ``run_dir``: build with :meth:`create` or :meth:`open`, then :meth:`run`."""

    def __init__(self, cfg: ExperimentConfig, run_dir: Path, state: dict[str, Any] | None = None):
        self.cfg, self.run_dir = cfg, run_dir
        torch.set_num_threads(cfg.torch_threads)
        self.base = load_or_pretrain(cfg.base_config(), cache_dir=cfg.cache_dir, progress=cfg.progress)
        self.base_fingerprint = self.base.fingerprint()  # the base is frozen: hashed once
        if state is not None and state["base_fingerprint"] != self.base_fingerprint:
            raise ValueError(
                f"{run_dir / CHECKPOINT} was written for base {state['base_fingerprint']} (noise shape {state['noise_shape']}), "
                f"but this session's base is {self.base_fingerprint} (noise shape {list(self.base.noise_shape)}): resume with the settings in {run_dir / CONFIG}"
            )
        self.eval_env = make_env(cfg.task, num_envs=cfg.eval_episodes, max_episode_steps=cfg.max_episode_steps)
        self.train_env = make_env(cfg.task, num_envs=1, seed=cfg.seed, max_episode_steps=cfg.max_episode_steps)
        obs_dim = self.train_env.observation_spec[keys.OBS].shape[-1]
        if state is None:
            base_actor = SteeredPolicy(self.base, StandardNormalNoise(self.base.noise_shape, generator=torch.Generator().manual_seed(cfg.eval_seed)))
            self.evals = [self._evaluate(base_actor, 0)]
        torch.manual_seed(cfg.seed)  # after the base: a cached and a fresh base give the same run
        storage = run_dir / "buffers" if cfg.persist else None
        self.adapter: Adapter = build(cfg.algorithm, self.base, obs_dim=obs_dim, config=make_config(cfg.algorithm, **cfg.algo), storage_dir=storage)
        self.rngs = {"gate": torch.Generator().manual_seed(cfg.seed + 1), "demos": torch.Generator().manual_seed(cfg.seed + 2)}
        self.behaviour = make_behaviour(cfg, self.adapter, ChunkExecutor(self.adapter.actor, execute_steps=cfg.execute_steps), self.rngs)
        self.episode = 0
        self.wall_time_s = 0.0  # summed over every process that ran the session
        self.totals = dict.fromkeys(_TOTALS, 0)
        if state is not None:
            self._restore(state)
        else:  # a process killed before its first checkpoint may have logged an episode
            (run_dir / EPISODES).unlink(missing_ok=True)

    # --- building ------------------------------------------------------------
    @classmethod
    def create(cls, cfg: ExperimentConfig) -> "Session":
        """A new session; its directory must not hold another session's checkpoint."""
        run_dir = Path(cfg.run_dir or f"runs/{cfg.task}-{cfg.algorithm}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
        if (run_dir / CHECKPOINT).exists():
            raise FileExistsError(f"{run_dir} already holds a session ({CHECKPOINT}); continue it with Session.open({str(run_dir)!r}) or pick another run_dir")
        run_dir.mkdir(parents=True, exist_ok=True)
        cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
        atomic_json_dump(dataclasses.asdict(cfg), run_dir / CONFIG)
        return cls(cfg, run_dir)

    @classmethod
    def open(cls, run_dir: str | Path, *, algo: dict[str, Any] | None = None, progress: bool | None = None) -> "Session":
        """Continue the session in ``run_dir`` from its last checkpoint (from the start if it has none).

        ``algo`` overrides algorithm settings that do not change what is stored (e.g. the
        inverter or its filters, then :meth:`reinvert`).
        """
        run_dir = Path(run_dir)
        if not (run_dir / CONFIG).is_file():
            raise FileNotFoundError(f"{run_dir} holds no session: {CONFIG} is missing")
        cfg = config_from_dict(json.loads((run_dir / CONFIG).read_text()))
        cfg = dataclasses.replace(cfg, run_dir=str(run_dir), algo={**cfg.algo, **(algo or {})}, progress=cfg.progress if progress is None else progress)
        state = safe_torch_load(run_dir / CHECKPOINT) if (run_dir / CHECKPOINT).exists() else None
        if state is not None and state.get("format") != FORMAT:
            raise ValueError(f"{run_dir / CHECKPOINT} has format {state.get('format')!r}, expected {FORMAT}")
        return cls(cfg, run_dir, state)

    # --- the loop ------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Adapt until ``cfg.episodes``, checkpointing after every episode; returns the run's metrics."""
        cfg, t_start, wall_before = self.cfg, time.perf_counter(), self.wall_time_s
        logger = make_logger(cfg, self.run_dir)
        if logger is not None and self.episode == 0:
            logger.log_scalar("eval/success_rate", self.evals[0]["success_rate"], step=0)
        bar = tqdm(range(self.episode + 1, cfg.episodes + 1), desc=f"{cfg.algorithm} on {cfg.task}", disable=not cfg.progress, initial=self.episode, total=cfg.episodes)
        for episode in bar:
            step_metrics = self._episode()
            self.episode = episode
            if episode % cfg.eval_every == 0 or episode == cfg.episodes:
                self.evals.append(self._evaluate(self.adapter.actor, episode))
                if logger is not None:
                    logger.log_scalar("eval/success_rate", self.evals[-1]["success_rate"], step=episode)
            if logger is not None:
                for k, v in step_metrics.items():
                    logger.log_scalar(f"train/{k}", float(v), step=episode)
            self.wall_time_s = wall_before + time.perf_counter() - t_start
            if cfg.persist:
                with open(self.run_dir / EPISODES, "a") as f:
                    f.write(json.dumps({"episode": episode, **step_metrics, "totals": self.totals}) + "\n")
                self.save()
            bar.set_postfix(sr=self.evals[-1]["success_rate"], interventions=self.totals["intervened_episodes"])
        self.wall_time_s = wall_before + time.perf_counter() - t_start
        return self._finish()

    def _episode(self) -> dict[str, float]:
        self.behaviour.reset_state()
        with set_exploration_type(ExplorationType.RANDOM):  # training data explores (rollout sets no type); evaluation stays DETERMINISTIC
            rollout = self.train_env.rollout(self.cfg.max_episode_steps, self.behaviour, break_when_any_done=True)
        self.totals["env_steps"] += rollout.numel()
        if keys.INTERVENED in rollout.keys():
            steps = int(rollout.get(keys.INTERVENED).sum())
            self.totals["intervened_steps"] += steps
            self.totals["intervened_episodes"] += int(steps > 0)
        self.totals["successful_episodes"] += int(rollout.get((keys.NEXT, keys.SUCCESS)).any())
        step_metrics = {**self.adapter.observe(rollout), **self.adapter.update()}
        for k, v in step_metrics.items():
            if k in self.totals:
                self.totals[k] += v
        return step_metrics

    def _evaluate(self, actor, episode: int) -> dict[str, Any]:
        cfg = self.cfg
        res = evaluate(actor, self.eval_env, seed=cfg.eval_seed, execute_steps=cfg.execute_steps, max_steps=cfg.max_episode_steps)
        return {"episode": episode, "success_rate": res.success_rate, "successes": res.successes, "env_steps": res.env_steps, "steps_per_second": res.steps_per_second}

    # --- checkpoints ---------------------------------------------------------
    def save(self) -> None:
        """Write ``session.pt`` atomically: a crash mid-write leaves the previous one intact."""
        state = {
            "format": FORMAT,
            "episode": self.episode,
            "wall_time_s": self.wall_time_s,
            "totals": dict(self.totals),
            "evals": self.evals,
            "base_fingerprint": self.base_fingerprint,
            "noise_shape": list(self.base.noise_shape),
            "algorithm": self.cfg.algorithm,
            "rng": {"torch": torch.get_rng_state(), **{k: g.get_state() for k, g in self.rngs.items()}, "train_env": episode_rng_state(self.train_env)},
            "adapter": self.adapter.state_dict(),
        }
        atomic_torch_save(state, self.run_dir / CHECKPOINT)

    def _restore(self, state: dict[str, Any]) -> None:
        if state["algorithm"] != self.cfg.algorithm:
            raise ValueError(f"{self.run_dir / CHECKPOINT} holds a {state['algorithm']!r} session, the config says {self.cfg.algorithm!r}")
        self.adapter.load_state_dict(state["adapter"])
        self.episode, self.totals, self.evals = state["episode"], {**self.totals, **state["totals"]}, state["evals"]
        self.wall_time_s = state["wall_time_s"]
        torch.set_rng_state(state["rng"]["torch"])
        for k, g in self.rngs.items():
            g.set_state(state["rng"][k])
        set_episode_rng_state(self.train_env, state["rng"]["train_env"])
        path = self.run_dir / EPISODES
        if path.exists():  # drop the lines of the episode that was in progress
            lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
            kept = [ln for ln in lines if _episode_of(ln) is not None and _episode_of(ln) <= self.episode]
            atomic_write(path, lambda f: f.write("".join(ln + "\n" for ln in kept).encode()))

    def reinvert(self) -> dict[str, int]:
        """Recompute the stored intervention targets from the raw corrections, then checkpoint."""
        if not hasattr(self.adapter, "reinvert"):
            raise TypeError(f"algorithm {self.cfg.algorithm!r} stores no inverted targets to recompute")
        out = self.adapter.reinvert()
        atomic_json_dump(dataclasses.asdict(self.cfg), self.run_dir / CONFIG)  # later corrections use the new settings too
        self.save()
        return out

    # --- outputs -------------------------------------------------------------
    def _finish(self) -> dict[str, Any]:
        cfg, base_eval, final = self.cfg, self.evals[0], self.evals[-1]
        metrics = {
            "task": cfg.task,
            "algorithm": cfg.algorithm,
            "seed": cfg.seed,
            "base_sr": base_eval["success_rate"],
            "adapted_sr": final["success_rate"],
            "gain": final["success_rate"] - base_eval["success_rate"],
            "evaluations": self.evals,
            "eval_initial_state_seeds": [cfg.eval_seed + i for i in range(cfg.eval_episodes)],
            "totals": dict(self.totals),
            "wall_time_s": self.wall_time_s,
            "settings": dataclasses.asdict(cfg),
            "algo_config": dataclasses.asdict(make_config(cfg.algorithm, **cfg.algo)),  # resolved: defaults included
            "run_dir": str(self.run_dir),
        }
        atomic_json_dump(metrics, self.run_dir / "metrics.json")
        atomic_torch_save(self.base.checkpoint(), self.run_dir / "base.pt")
        for name, ckpt in self.adapter.checkpoints().items():
            atomic_torch_save(ckpt, self.run_dir / f"{name}.pt")
        plot_success(self.evals, base_eval["success_rate"], self.run_dir / "success_rate.png", title=f"{cfg.algorithm} on {cfg.task} (seed {cfg.seed})")
        self.close()
        return metrics

    def close(self) -> None:
        self.eval_env.close()
        self.train_env.close()


def _episode_of(line: str) -> int | None:
    try:
        return int(json.loads(line)["episode"])
    except (ValueError, KeyError, TypeError):
        return None  # a line cut by the crash


def main(argv: list[str]) -> None:
    """``python -m fdtorchrl.session resume RUN_DIR``: continue a session (the crash-test entry point)."""
    if len(argv) != 2 or argv[0] != "resume":
        raise SystemExit("usage: python -m fdtorchrl.session resume RUN_DIR")
    from fdtorchrl.logs import quiet_logs

    quiet_logs()
    Session.open(argv[1]).run()


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
