"""An adaptation session that survives crashes: everything needed to resume lives in its run directory.

``Session.create(cfg).run()`` is the main job; ``Session.open(run_dir).run()``
continues a killed one. After every episode the session writes, in this order:

1. the episode's data into the adapter's replay buffers, memory-mapped under
   ``buffers/`` (TorchRL :class:`~torchrl.data.LazyMemmapStorage`), including the
   raw corrections, independent of their inverted targets, and its every step
   (observation, executed action, ``intervened``, reward, success) under ``steps/``
   (:mod:`fdtorchrl.data.steps`, what :func:`~fdtorchrl.data.lerobot.export_lerobot` exports);
2. one line of metrics to ``episodes.jsonl``;
3. ``session.pt``, atomically (temporary file, fsync, rename): the adapter's
   weights, optimiser and generator states and buffer lengths (the step stream's too), the counters,
   every random generator of the loop (torch's, the gate's, the env's episode
   generator), the evaluations so far (and the snapshots of those still running
   in the background evaluator) and the base's fingerprint.

A new session writes a first ``session.pt`` at episode 0, so a kill at any moment,
the first episode included, leaves a previous ``session.pt`` loadable; data written
after it lies past the buffer lengths it records and is overwritten on resume,
so at most the episode in progress is lost. A resumed session replays that
episode from the same generator states, so on one CPU thread it reaches the
same numbers, bit for bit, as a session that was never killed (tested).
``config.json`` (written once) holds the settings.

A session adapts any base on any TorchRL env: ``Session.create(cfg, base=..., env_fn=...)``
takes a user's :class:`~fdtorchrl.policies.base.GenerativePolicy` (or the path of a saved
one) and env factory; by default the base is pretrained (or loaded from cache) and the env
is the task's (:func:`~fdtorchrl.experiment.task_env`: for a generalist base, with the task's one-hot). Rollouts and evaluations run through
TorchRL collectors on the backend ``cfg.backend`` names (:mod:`fdtorchrl.collection`); the
bit-for-bit resume above holds on the in-process backend with the built-in envs.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import secrets
import shutil
import time
from contextlib import closing
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from fdtorchrl import keys
from fdtorchrl.algorithms.base import Adapter, build, check_base
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.checkpoints import check_session
from fdtorchrl.collection import episodes, generators, generators_kept, make_collector, model_path, sync_weights
from fdtorchrl.data.steps import STEPS, StepRecorder, check_steps
from fdtorchrl.data.storage import check_buffers, prune_buffers
from fdtorchrl.devices import check_device, on_device, to_cpu
from fdtorchrl.envs.common import episode_rng_state
from fdtorchrl.envs.deployment import DeploymentEnv, EnvFn, build_env, check_env, check_env_keys, check_env_step, env_bounds
from fdtorchrl.evaluation import BackgroundEvaluation, Evaluation
from fdtorchrl.experiment import OPERATORS, ExperimentConfig, check_parts, load_config_json, make_base, make_behaviour, make_logger, plot_success, task_env
from fdtorchrl.io import (
    CHECKPOINT,
    CONFIG,
    RunDirError,
    RunLock,
    append_line,
    atomic_json_dump,
    atomic_torch_save,
    atomic_write,
    refuse_links,
    safe_torch_load,
)
from fdtorchrl.limits import cut
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.operators.base import Operator
from fdtorchrl.operators.env_reported import FLAG_KEY, EnvInterventionPolicy, EnvOperator
from fdtorchrl.policies import load_policy, own_family
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.randomness import warn_undeclared
from fdtorchrl.workers import GUARD_HINT, WorkerDied, unguarded_main

log = logging.getLogger(__name__)

EPISODES = "episodes.jsonl"
BASE = "base.pt"
FORMAT = 1
_TOTALS = ("intervened_episodes", "intervened_steps", "successful_episodes", "updates", "kept", "dropped", "off_support", "rejected", "corrections", "autonomous", "env_steps", "sync_bytes")


def config_from_dict(d: dict[str, Any]) -> ExperimentConfig:
    """The :class:`ExperimentConfig` that ``dataclasses.asdict`` (or ``config.json``) describes."""
    d = dict(d)
    if isinstance(d.get("base"), dict) and "task" in d:  # the base was pretrained on ``task``, whatever an older file's base.task says
        d["base"] = {**d["base"], "task": d["task"]}
    d["random_takeover"] = tuple(d["random_takeover"])
    return ExperimentConfig(**d)


class Session:
    """One adaptation session in ``run_dir``: build with :meth:`create` or :meth:`open`, then :meth:`run`."""

    def __init__(
        self,
        cfg: ExperimentConfig,
        run_dir: Path,
        state: dict[str, Any] | None = None,
        *,
        base: GenerativePolicy | None = None,
        env_fn: EnvFn | None = None,
        operator: Operator | None = None,
        lock: RunLock | None = None,
        pretrain: dict[str, Any] | None = None,
        eval_env_fn: EnvFn | None = None,
    ):
        self.cfg, self.run_dir, self.lock = cfg, run_dir, lock
        self.pretrain = pretrain  # where the base came from and the seconds spent making it ({"origin", "s"}; None: not recorded)
        self._caller_threads = torch.get_num_threads()  # given back by close()
        torch.set_num_threads(cfg.torch_threads)
        self.device = check_device(cfg.device)
        self.base = make_base(cfg, base)[0].to(self.device)
        self.base_fingerprint = self.base.fingerprint()  # the base is frozen: hashed once
        warn_undeclared(operator, self.base)  # a user's generator that would be neither reseeded per worker nor restored
        if state is not None and state["base_fingerprint"] != self.base_fingerprint:
            raise ValueError(
                f"{run_dir / CHECKPOINT} was written for base {state['base_fingerprint']} (noise shape {state['noise_shape']}), "
                f"but this session's base is {self.base_fingerprint} (noise shape {list(self.base.noise_shape)}): resume with the settings in {run_dir / CONFIG}"
            )
        self.env_fn = env_fn if env_fn is not None else task_env(cfg)
        with closing(self.env_fn()) as probe:
            obs_dim = check_env(probe, self.base)
            self.bounds = env_bounds(probe)  # the env's action bounds: every part that checks, clamps or scales an action gets them
        self.eval_env_fn = self.env_fn if eval_env_fn is None else eval_env_fn  # checked by create / open, before the lock
        # an env whose person can take over reports it; in an evaluation, their episodes are counted apart
        self.intervention_key = operator.flag_key if isinstance(operator, EnvOperator) else FLAG_KEY
        self.evaluation = self._evaluation()
        self.evals: list[dict[str, Any]] = []  # finished evaluations, by episode
        self.pending_evals: dict[int, dict[str, Any]] = {}  # submitted, not finished: what resume needs to run them again
        if state is None:
            self._submit_eval(self._base_actor(), 0)
        torch.manual_seed(cfg.seed)  # after the base: a cached and a fresh base give the same run
        storage = run_dir / "buffers" if cfg.persist else None
        self.steps = StepRecorder(run_dir / STEPS) if cfg.persist else None  # the per-step stream (a LeRobotDataset's frames)
        self.adapter: Adapter = build(cfg.algorithm, self.base, obs_dim=obs_dim, config=cfg.algo_config(), storage_dir=storage, bounds=self.bounds)
        self.adapter.to(self.device)
        self.start_eval: dict[str, Any] | None = None  # the untrained actor's evaluation (an adapter that does not start from the base)
        self.rngs = {"gate": torch.Generator().manual_seed(cfg.seed + 1), "demos": torch.Generator().manual_seed(cfg.seed + 2)}
        executor = ChunkExecutor(on_device(self.adapter.actor, self.device), execute_steps=cfg.execute_steps)
        self.behaviour = make_behaviour(cfg, self.adapter, executor, self.rngs, operator=operator, bounds=self.bounds)
        self.sync_model_id = model_path(self.behaviour, self.adapter.actor, self.adapter.trained_part)
        self.episode = 0
        self.run_id = secrets.token_hex(8) if state is None else state.get("run_id")  # this run's files carry it (None: a run from before run ids)
        self.wall_time_s = 0.0  # summed over every process that ran the session
        self.totals = dict.fromkeys(_TOTALS, 0)
        self.not_updated = 0  # episodes collected since the last update (cfg.update_every)
        self._env_rng: list | None = None  # the train env's episode generators where the next episode starts
        if state is None and not self.adapter.starts_from_base:
            self.start_eval = self._evaluate_start()
        if state is not None:
            self._restore(state)
            for episode, snapshot in sorted(self.pending_evals.items()):  # evaluations the killed process had not finished
                self._submit_eval(self._snapshot_actor(episode, snapshot), episode)
        else:  # a new session's episode log starts empty
            (run_dir / EPISODES).unlink(missing_ok=True)
            if cfg.persist:  # a checkpoint at episode 0: a kill during the first episode resumes like any other
                self.save()

    # --- building ------------------------------------------------------------
    @classmethod
    def create(
        cls,
        cfg: ExperimentConfig,
        *,
        base: GenerativePolicy | str | Path | None = None,
        env_fn: EnvFn | None = None,
        operator: Operator | None = None,
        eval_env_fn: EnvFn | None = None,
    ) -> Session:
        """A new session; its directory must not hold another session's checkpoint, but for one that ran no
        episode (a start killed before its first, e.g. a console whose page never connected): it starts over there.

        Every setting is checked before anything is pretrained, evaluated or written, each
        failure a one-line error naming the value: the algorithm and its settings, the task
        or the env's specs (``"observation"``, an ``"action"`` of the base's action size, a
        ``"success"`` flag) and one real reset and step against them, what the algorithm calls on
        the base (:func:`~fdtorchrl.algorithms.base.check_base`), the operator (its action size).

        The env's action bounds are read from its ``"action"`` spec (:func:`~fdtorchrl.envs.deployment.env_bounds`:
        ``Bounded`` per dim, ``Unbounded`` none) and handed to every part that checks, clamps or scales an
        action: the adapter (:attr:`Adapter.bounds <fdtorchrl.algorithms.base.Adapter.bounds>`), the operator
        (:meth:`~fdtorchrl.operators.base.Operator.set_bounds`) and the intervention wrapper.

        Args:
            cfg: the settings.

        Keyword Args:
            base: the policy to adapt, or the path of a saved one (default: ``cfg.base_path``,
                else the base :attr:`ExperimentConfig.base` describes, pretrained or cached).
                It is frozen (eval mode, no gradients) and never trained.
            env_fn: returns one unbatched TorchRL env (a callable or an ``EnvCreator``; picklable
                for the ``"process"`` and ``"ray"`` backends). Default: the task's env.
            operator: who corrects (default: the one ``cfg.operator`` names); an
                :class:`~fdtorchrl.operators.base.Operator` under ``cfg.gate``, one that is
                also a :class:`~fdtorchrl.operators.base.Gate`, or an
                :class:`~fdtorchrl.operators.env_reported.EnvOperator` (the env reports its interventions:
                its specs must declare the report, checked here).
            eval_env_fn: the env the evaluations run on (default: ``env_fn``). Where a person inside the env can
                take over (``operator="env"``), an env without them: evaluation episodes the env reports
                interventions in are counted (``"intervened_episodes"`` of each evaluation), and the summary says so.
        """
        if isinstance(base, (str, Path)):
            cfg, base = dataclasses.replace(cfg, base_path=str(base)), None
        if base is not None and not isinstance(base, GenerativePolicy):
            raise TypeError(f"base must be a GenerativePolicy or the path of a saved one, got {type(base).__name__}")
        if cfg.base_path is not None and not Path(cfg.base_path).is_file():
            raise FileNotFoundError(f"base_path {cfg.base_path!r} is not a file")
        check_parts(cfg, env_fn=env_fn, operator=operator)  # every setting, before any work
        cfg = cfg.resolved()  # config.json records what "auto" chose, so the run reloads as it ran
        with closing(build_env(env_fn or task_env(cfg))) as probe:
            env_name = "the env of env_fn" if env_fn is not None else f"the env of task {cfg.task!r}"
            check_env_keys(probe, name=env_name)
            bounds = env_bounds(probe, name=env_name)
            if operator is not None:
                operator.set_bounds(bounds)  # an operator of another action size is refused here, before anything is written
            check_env_step(probe, name=env_name)  # one real reset and step: what the collectors will read
            env_operator = operator if isinstance(operator, EnvOperator) else OPERATORS[cfg.operator](cfg) if operator is None and cfg.operator == "env" else None
            if env_operator is not None:
                env_operator.check_env(probe, name=env_name)  # an env that is the operator reports its interventions
            run_dir = Path(cfg.run_dir or f"runs/{cfg.task.replace('/', '_')}-{cfg.algorithm}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
            leftovers = []
            if (run_dir / CHECKPOINT).exists():
                refuse_links(run_dir)
                refuse_if_in_use(run_dir)  # a session still at its start (a console waiting for its page) is in use too
                leftovers = _unstarted(run_dir)
                if leftovers is None:
                    raise FileExistsError(f"{run_dir} already holds a session ({CHECKPOINT}); continue it with Session.open({str(run_dir)!r}) or pick another run_dir")
            if run_dir.is_dir():
                refuse_links(run_dir)  # nothing is written through a link out of the run directory
            base, pretrain = make_base(cfg, base)  # pretrains (or loads from cache) when no base is given
            obs_dim = check_env(probe, base, name=env_name)
            if eval_env_fn is not None:
                check_eval_env(eval_env_fn, base, bounds)
            check_base(cfg.algorithm, base)  # what the algorithm calls on the base, before its first update
            _check_demos(cfg, obs_dim, base, env_name)
        cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
        run_dir.mkdir(parents=True, exist_ok=True)
        if own_family(base.family):  # resume loads the very same base back from the run directory, wherever it moves
            atomic_torch_save(to_cpu(base.checkpoint()), run_dir / BASE)
            cfg = dataclasses.replace(cfg, base_path=BASE)
        lock = RunLock(run_dir).acquire()
        try:
            for p in leftovers:  # of a start killed before its first episode: this session starts over in its place
                shutil.rmtree(p) if p.is_dir() else p.unlink()
            atomic_json_dump(dataclasses.asdict(cfg), run_dir / CONFIG)
            return cls(cfg, run_dir, base=base, env_fn=env_fn, operator=operator, lock=lock, pretrain=pretrain, eval_env_fn=eval_env_fn)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def open(
        cls,
        run_dir: str | Path,
        *,
        algo: dict[str, Any] | None = None,
        progress: bool | None = None,
        base: GenerativePolicy | None = None,
        env_fn: EnvFn | None = None,
        operator: Operator | None = None,
        eval_env_fn: EnvFn | None = None,
        restart: bool = False,
        device: str | None = None,
        logger: str | None = None,
    ) -> Session:
        """Continue the session in ``run_dir`` from its last checkpoint (from the start if it has none).

        ``algo`` overrides algorithm settings that do not change what is stored (e.g. the
        inverter or its filters, then :meth:`reinvert`); ``device`` moves the networks elsewhere
        (a session started on a GPU continues on the CPU, or the other way round); ``progress`` and
        ``logger`` replace the stored ones (they change nothing that is stored). A session created with a user's env
        or operator needs them again (``env_fn``, ``operator``, ``eval_env_fn``); its base is read back from
        ``config.json``'s ``base_path`` unless ``base`` is given.

        One process at a time: the run directory is locked (:class:`~fdtorchrl.io.RunLock`)
        until :meth:`close`, and a second process is refused, naming the holder. A session
        checkpoints at episode 0, so only a kill before that leaves none: it starts from
        episode 0, discarding what it left. Episodes or buffer data without a checkpoint
        are refused (a deleted ``session.pt`` must not silently start over; see
        :func:`_uncheckpointed`); ``restart=True`` deletes them and starts from episode 0 on purpose.

        ``config.json`` is not trusted (docs/operations/trust.md, "Which files of a run directory are trusted"):
        no link may lie inside ``run_dir``, every setting is type- and range-checked, and the base
        is read back only from the run directory's own file that ``base_path`` names (a relative
        path inside it, its ``base.pt``), never pretrained into ``cache_dir``, unless ``base`` is given.
        """
        if not isinstance(run_dir, (str, Path)):
            raise TypeError(f"run_dir must be a path, got {type(run_dir).__name__}")
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise FileNotFoundError(f"{run_dir} holds no session: no such directory")
        refuse_links(run_dir)  # reads only, before anything is read through a link or written through one
        if not (run_dir / CONFIG).is_file():
            raise FileNotFoundError(f"{run_dir} holds no session: {CONFIG} is missing")
        refuse_if_in_use(run_dir)  # reads only: a refused command changes no byte
        checkpointed = (run_dir / CHECKPOINT).exists()
        leftovers = [] if checkpointed else [p for p in (run_dir / EPISODES, run_dir / "buffers", run_dir / STEPS) if p.exists()]
        covered = [] if checkpointed or restart else _uncheckpointed(run_dir, leftovers)
        if covered:
            raise RunDirError(run_dir / CHECKPOINT, f"missing, beside {', '.join(covered)}: refusing to start over (restart on purpose with --restart)")
        settings = load_config_json(run_dir / CONFIG)
        cfg = config_from_dict({**settings, "device": settings.get("device", "cpu") if device is None else device})
        cfg = dataclasses.replace(
            cfg, run_dir=str(run_dir), algo={**cfg.algo, **(algo or {})}, progress=cfg.progress if progress is None else progress, logger=cfg.logger if logger is None else logger
        )
        cfg.algo_config()  # every algorithm setting checked, before anything is written
        state = safe_torch_load(run_dir / CHECKPOINT) if checkpointed else None
        check_session(run_dir / CHECKPOINT, state, FORMAT, cfg.episodes)  # its keys, types and counters, before anything is built from it
        if base is None:
            loaded: GenerativePolicy = load_policy(own_base(run_dir, cfg.base_path))
            base = loaded
        if state is not None and state.get("format") != FORMAT:
            raise ValueError(f"{run_dir / CHECKPOINT} has format {state.get('format')!r}, expected {FORMAT}")
        if state is not None and cfg.persist:
            check_buffers(run_dir / "buffers", state["adapter"])  # reads only: nothing is written for a damaged run
            if "steps" in state:  # a checkpoint from before the step stream holds none
                check_steps(run_dir / STEPS, state["steps"])
        if state is not None and state.get("eval_env") and eval_env_fn is None:
            raise ValueError(f"{run_dir} was created with an eval_env_fn (its evaluations run without the person in the env): pass it again, Session.open(..., eval_env_fn=...)")
        if eval_env_fn is not None:
            with closing(build_env(env_fn or task_env(cfg))) as probe:
                check_eval_env(eval_env_fn, base, env_bounds(probe))
        lock = RunLock(run_dir).acquire()  # everything checked: from here on this process writes
        try:
            for p in leftovers:  # restart=True, or what a kill inside create() left before the first checkpoint
                shutil.rmtree(p) if p.is_dir() else p.unlink()
            return cls(cfg, run_dir, state, base=base, env_fn=env_fn, operator=operator, lock=lock, eval_env_fn=eval_env_fn)
        except BaseException:
            lock.release()
            raise

    @property
    def finished(self) -> bool:
        """Whether every episode ran and every evaluation is in (:meth:`run` then only writes the outputs again)."""
        return self.episode >= self.cfg.episodes and not self.pending_evals

    # --- the loop ------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Adapt until ``cfg.episodes``, checkpointing after every episode; returns the run's metrics."""
        cfg, t_start, wall_before = self.cfg, time.perf_counter(), self.wall_time_s
        logger = make_logger(cfg, self.run_dir)
        bar = tqdm(range(self.episode + 1, cfg.episodes + 1), desc=f"{cfg.algorithm} on {cfg.task}", disable=not cfg.progress, initial=self.episode, total=cfg.episodes)
        collector = self._collector() if self.episode < cfg.episodes else None
        try:
            stream = episodes(collector) if collector is not None else iter(())
            for episode in bar:
                self.adapter.check_room(cfg.max_episode_steps)  # a full buffer stops the session before an episode, never after
                step_metrics = self._episode(next(stream), last=episode == cfg.episodes)
                self.totals["sync_bytes"] += sync_weights(collector, self.behaviour, self.sync_model_id)
                self.episode = episode
                if cfg.backend == "direct":  # where the next episode's initial state was drawn from
                    self._env_rng = _episode_rng_state(collector.env)
                if episode % cfg.eval_every == 0 or episode == cfg.episodes:
                    self._submit_eval(self.adapter.actor, episode)
                died = self._harvest_evals(logger)
                if logger is not None:
                    for k, v in step_metrics.items():
                        logger.log_scalar(f"train/{k}", float(v), step=episode)
                self.wall_time_s = wall_before + time.perf_counter() - t_start
                if cfg.persist:
                    append_line(self.run_dir / EPISODES, json.dumps({"episode": episode, **step_metrics, "totals": self.totals}))
                    self.save()
                if died is not None:  # this episode is checkpointed first: the evaluation runs again on resume
                    raise died
                bar.set_postfix(sr=self.evals[-1]["success_rate"] if self.evals else None, interventions=self.totals["intervened_episodes"])
            died = self._harvest_evals(logger, wait=True)
            if died is not None:
                raise died
        except BaseException:
            self.close()  # a crashed session lets the next process in
            raise
        finally:
            if collector is not None:
                collector.shutdown()
        self.wall_time_s = wall_before + time.perf_counter() - t_start
        return self._finish()

    def _collector(self):
        """The TorchRL collector of the adaptation episodes on ``cfg.backend``."""
        cfg = self.cfg
        workers = cfg.workers if cfg.backend != "direct" else 1
        env_reported = self.behaviour if isinstance(self.behaviour, EnvInterventionPolicy) else None  # the env is the operator: its report is checked and mapped
        extra = env_reported.operator.env_transforms if env_reported is not None else None  # new ones in each env (each worker's)
        fns = [
            DeploymentEnv(
                self.env_fn,
                self.base,
                num_envs=1,
                seed=cfg.seed + 1000 * i,
                episode_rng_state=self._env_rng if i == 0 else None,
                transforms=extra,
                # worker 0 continues the caller's draws, as make_collector's policies do; apart from the policy's own seed
                transforms_seed=None if i == 0 else cfg.seed + 1000 * i + 500,
            )
            for i in range(workers)
        ]
        frames = cfg.frames_per_batch or (1 if cfg.backend == "direct" else 32 * workers)
        return make_collector(
            fns[0] if cfg.backend == "direct" else fns,
            self.behaviour,
            backend=cfg.backend,
            frames_per_batch=frames,
            # in this process, episodes() joins the env's steps at each episode's end (TorchRL's assembly re-sorts
            # every one-step poll); workers assemble their episodes in their own processes
            trajs_per_batch=None if cfg.backend == "direct" else 1,
            sync_model_id=self.sync_model_id,
            ray_address=cfg.ray_address,
            worker_seed=cfg.seed,
            postproc=env_reported.operator.report() if env_reported is not None else None,
        )

    def _episode(self, rollout: TensorDictBase, *, last: bool = False) -> dict[str, float]:
        self.totals["env_steps"] += rollout.numel()
        if keys.INTERVENED in rollout.keys():
            steps = int(rollout.get(keys.INTERVENED).sum())
            self.totals["intervened_steps"] += steps
            self.totals["intervened_episodes"] += int(steps > 0)
        self.totals["successful_episodes"] += int(rollout.get((keys.NEXT, keys.SUCCESS)).any())
        if self.steps is not None:
            self.steps.record(rollout, episode=self.episode + 1)
        step_metrics = {**self.adapter.observe(rollout), **self._update(last)}
        for k, v in step_metrics.items():
            if k in self.totals:
                self.totals[k] += v
        return step_metrics

    def _update(self, last: bool) -> dict[str, float]:
        """Train after every ``cfg.update_every`` episodes and after the last, for every episode collected since."""
        self.not_updated += 1
        if self.not_updated < self.cfg.update_every and not last:
            return {"updates": 0}
        episodes, self.not_updated = self.not_updated, 0
        return self.adapter.update() if episodes == 1 else self.adapter.update(episodes=episodes)

    # --- evaluations ---------------------------------------------------------
    def _evaluation(self) -> Evaluation | BackgroundEvaluation:
        """In a worker process beside the loop when ``cfg.eval_in_background`` allows it, else in this process."""
        cfg, settings = self.cfg, self._eval_settings()
        script = unguarded_main() if cfg.eval_in_background else None
        if script is not None:
            log.warning(
                'evaluating in this process: %s starts the session outside `if __name__ == "__main__":`, so a worker process would run it again (%s to evaluate in the background)', script, GUARD_HINT
            )
        elif cfg.eval_in_background and cfg.backend == "direct" and self.device.type == "cpu":
            try:
                return BackgroundEvaluation(self.eval_env_fn, self.base, **settings)  # pickles what the worker will build from
            except Exception as err:  # a lambda env factory, a class defined in a notebook, ...
                log.info("evaluating in this process: the env factory or the base cannot be sent to a worker (%s)", err)
        return Evaluation(self.eval_env_fn, self.base, **settings, backend=cfg.backend, workers=cfg.workers, ray_address=cfg.ray_address)

    def _eval_settings(self) -> dict[str, Any]:
        """What every evaluation of this session runs: its episodes, their initial states, the chunking and the horizon."""
        cfg = self.cfg
        return dict(episodes=cfg.eval_episodes, seed=cfg.eval_seed, execute_steps=cfg.execute_steps, max_steps=cfg.max_episode_steps, intervention_key=self.intervention_key)

    def _evaluate_start(self) -> dict[str, Any]:
        """The untrained actor's success on the evaluation episodes, in this process, before any update
        (its generators and torch's global one put back afterwards)."""
        actor = self.adapter.actor
        evaluation = Evaluation(self.eval_env_fn, self.base, **self._eval_settings())
        try:
            with generators_kept(actor):
                res = evaluation.run(on_device(actor, self.device))
        finally:
            evaluation.close()
        return {"success_rate": res.success_rate, "successes": res.successes, **_intervened(res)}

    def _base_actor(self) -> SteeredPolicy:
        """The frozen base as evaluated at episode 0: N(0, I) noise from the evaluation seed."""
        return SteeredPolicy(self.base, StandardNormalNoise(self.base.noise_shape, generator=torch.Generator().manual_seed(self.cfg.eval_seed)))

    def _submit_eval(self, actor, episode: int) -> None:
        """Evaluate ``actor`` as it is now (in the background when the evaluation runs there).

        Its generators (and torch's global one) are put back afterwards: an evaluation never
        moves the draws of the adaptation episodes, wherever it runs. Until it finishes, its weights and generator
        states are part of every checkpoint (:attr:`pending_evals`).
        """
        with generators_kept(actor) as states:  # and torch's global generator
            self.evaluation.submit(on_device(actor, self.device), episode)
        if episode in self.evaluation.pending:  # in-process it is already done: nothing to keep
            # a copy (training goes on) of every tensor but the frozen base's: the checkpoint holds the base once, by its fingerprint
            weights = {k: v.detach().to("cpu", copy=True) for k, v in self._trained_tensors(actor).items()}
            self.pending_evals[episode] = {"state": weights, "generators": states}

    def _snapshot_actor(self, episode: int, snapshot: dict[str, Any]):
        """The actor a pending evaluation was submitted with, rebuilt from its checkpointed snapshot."""
        actor = self._base_actor() if episode == 0 else copy.deepcopy(self.adapter.actor, {id(self.base): self.base})
        tensors, own = actor.state_dict(keep_vars=True), set(self._trained_tensors(actor))
        saved = snapshot["state"]
        if not own <= set(saved) <= set(tensors):  # the base's tensors are the session's own (its fingerprint is checked on open)
            raise RunDirError(
                self.run_dir / CHECKPOINT,
                f"the pending evaluation of episode {episode} does not match the actor: missing {sorted(own - set(saved))[:3]}, unknown {sorted(set(saved) - set(tensors))[:3]}",
            )
        actor.load_state_dict({k: saved[k] for k in own}, strict=False)  # checkpoints before 2026-12-17 also hold the base's: skipped
        for g, st in zip(generators(actor), snapshot["generators"]):
            g.set_state(st)
        return actor

    def _trained_tensors(self, actor) -> dict[str, torch.Tensor]:
        """``actor``'s state-dict entries (the tensors themselves) that are not the frozen base's."""
        frozen = {id(t) for t in self.base.state_dict(keep_vars=True).values()}
        return {k: v for k, v in actor.state_dict(keep_vars=True).items() if id(v) not in frozen}

    def _harvest_evals(self, logger=None, *, wait: bool = False) -> WorkerDied | None:
        """Move finished evaluations into :attr:`evals` (all of them with ``wait``) and log them.

        Returns (does not raise) the error of a dead evaluation worker, naming this run and how
        to go on: the caller checkpoints first, so the unfinished evaluations run again on resume.
        """
        try:
            finished = self.evaluation.results(wait=wait)
        except WorkerDied as err:
            how = f"resume with `python recipes/session.py resume {self.run_dir}`" if self.cfg.persist else "run it again"
            return WorkerDied(f"{err}; every episode up to {self.episode} is kept and the unfinished evaluations run again: {how} (with --eval_in_background false to evaluate in this process)")
        for episode, res in finished:
            self.pending_evals.pop(episode, None)
            self.evals.append(
                {"episode": episode, "success_rate": res.success_rate, "successes": res.successes, "returns": res.returns, "env_steps": res.env_steps, "steps_per_second": res.steps_per_second}
                | _intervened(res)
            )
            self.evals.sort(key=lambda e: e["episode"])
            if logger is not None:
                logger.log_scalar("eval/success_rate", res.success_rate, step=episode)

    # --- checkpoints ---------------------------------------------------------
    def save(self) -> None:
        """Write ``session.pt`` atomically: a crash mid-write leaves the previous one intact."""
        state = {
            "format": FORMAT,
            "run_id": self.run_id,
            "episode": self.episode,
            "wall_time_s": self.wall_time_s,
            "pretrain": self.pretrain,
            "totals": dict(self.totals),
            "not_updated": self.not_updated,
            "evals": self.evals,
            "pending_evals": self.pending_evals,
            "base_fingerprint": self.base_fingerprint,
            "noise_shape": list(self.base.noise_shape),
            "algorithm": self.cfg.algorithm,
            "rng": {"torch": torch.get_rng_state(), **{k: g.get_state() for k, g in self.rngs.items()}, "train_env": self._env_rng, "operator": [g.get_state() for g in generators(self._operator())]},
            "adapter": to_cpu(self.adapter.state_dict()),
            "start": self.start_eval,
            "eval_env": self.eval_env_fn is not self.env_fn,  # created with an eval_env_fn: a resume needs it again
            **({} if self.steps is None else {"steps": self.steps.state_dict()}),
        }
        atomic_torch_save(state, self.run_dir / CHECKPOINT)
        prune_buffers(self.run_dir / "buffers", state["adapter"])  # a buffer that grew: its old directory is no longer named
        if self.steps is not None:
            self.steps.prune(state["steps"])

    def _restore(self, state: dict[str, Any]) -> None:
        if state["algorithm"] != self.cfg.algorithm:
            raise ValueError(f"{self.run_dir / CHECKPOINT} holds a {state['algorithm']!r} session, the config says {self.cfg.algorithm!r}")
        try:
            self.adapter.load_state_dict(state["adapter"])
        except RunDirError:
            raise
        except ValueError as err:  # a state that does not fit this adapter's networks
            raise RunDirError(self.run_dir / CHECKPOINT, str(err)) from None
        self.episode, self.totals, self.evals = state["episode"], {**self.totals, **state["totals"]}, state["evals"]
        self.pending_evals = state.get("pending_evals", {})
        self.not_updated = state.get("not_updated", 0)
        self.wall_time_s = state["wall_time_s"]
        self.pretrain = state.get("pretrain")  # the first process's: a resumed one reads its base back
        self.start_eval = state.get("start")
        if self.steps is not None and "steps" in state:  # rows past it (the episode in progress) are overwritten
            self.steps.load_state_dict(state["steps"])
        torch.set_rng_state(state["rng"]["torch"])
        for k, g in self.rngs.items():
            g.set_state(state["rng"][k])
        self._env_rng = state["rng"]["train_env"]
        saved, declared = state["rng"].get("operator", []), generators(self._operator())  # a checkpoint from before this: none saved
        if saved and len(saved) != len(declared):
            raise ValueError(
                f"{self.run_dir / CHECKPOINT} holds {len(saved)} generator state(s) of the operator, but this operator declares {len(declared)}: resume with the operator the session ran with"
            )
        for g, st in zip(declared, saved):
            g.set_state(st)
        path = self.run_dir / EPISODES
        if not path.exists() and self.episode > 0:
            log.warning("%s is missing: the log of episodes 1-%d is lost; continuing from %s", path, self.episode, self.run_dir / CHECKPOINT)
        if path.exists():  # drop the lines of the episode that was in progress (and any line that does not parse)
            lines = [ln for ln in path.read_bytes().decode("utf-8", errors="replace").splitlines() if ln.strip()]
            kept = [ln for ln in lines if _episode_of(ln) is not None and _episode_of(ln) <= self.episode]
            atomic_write(path, lambda f: f.write("".join(ln + "\n" for ln in kept).encode()))

    def _operator(self) -> Any:
        """Who corrects in the adaptation episodes (``None`` for an algorithm that collects without one)."""
        return getattr(self.behaviour, "operator", None)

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
        self._harvest_evals(wait=True)
        cfg, base_eval, final = self.cfg, self.evals[0], self.evals[-1]
        metrics = {
            "task": cfg.task,
            "algorithm": cfg.algorithm,
            "seed": cfg.seed,
            "base_sr": base_eval["success_rate"],
            "adapted_sr": final["success_rate"],
            "gain": final["success_rate"] - base_eval["success_rate"],
            **({} if self.start_eval is None else {"start_sr": self.start_eval["success_rate"], "gain_over_start": final["success_rate"] - self.start_eval["success_rate"]}),
            "evaluations": self.evals,
            "eval_initial_state_seeds": [cfg.eval_seed + i for i in range(cfg.eval_episodes)],
            "totals": dict(self.totals),
            "reported": list(self.adapter.reports),
            "wall_time_s": self.wall_time_s,
            "pretrain_s": None if self.pretrain is None else self.pretrain["s"],
            "base_origin": None if self.pretrain is None else self.pretrain["origin"],
            # the base this run adapted, read from it (with a base given, ``settings["base"]`` describes none that ran)
            "base": {"class": type(self.base).__qualname__, "family": self.base.family, "fingerprint": self.base_fingerprint, "noise_shape": list(self.base.noise_shape)},
            "settings": dataclasses.asdict(cfg),
            "algo_config": dataclasses.asdict(cfg.algo_config()),  # resolved: defaults included
            "run_dir": str(self.run_dir),
            "run_id": self.run_id,
        }
        atomic_json_dump(metrics, self.run_dir / "metrics.json")
        if own_family(self.base.family):
            atomic_torch_save(to_cpu(self.base.checkpoint()), self.run_dir / BASE)
        for name, ckpt in self.adapter.checkpoints().items():
            atomic_torch_save({**to_cpu(ckpt), "run_id": self.run_id}, self.run_dir / f"{name}.pt")  # load_run checks it against session.pt
        plot_success(self.evals, base_eval["success_rate"], self.run_dir / "success_rate.png", title=f"{cfg.algorithm} on {cfg.task} (seed {cfg.seed})")
        self.close()
        return metrics

    def close(self) -> None:
        """Close the evaluation envs, release the run directory's lock and give torch back the caller's thread count."""
        self.evaluation.close()
        if self.lock is not None:
            self.lock.release()
        torch.set_num_threads(self._caller_threads)


def run(cfg: ExperimentConfig) -> dict[str, Any]:
    """Run the experiment as a new :class:`Session`; returns (and writes to ``<run_dir>/metrics.json``)
    its metrics. A killed run continues with :func:`resume`."""
    return Session.create(cfg).run()


def check_eval_env(eval_env_fn: EnvFn, base: GenerativePolicy, bounds: ActionBounds) -> None:
    """Raise one ``ValueError`` unless ``eval_env_fn``'s env is one ``base`` acts in (as :func:`check_env` checks
    ``env_fn``'s, and one real reset and step) with the training env's action ``bounds``."""
    name = "the env of eval_env_fn"
    with closing(build_env(eval_env_fn, name="eval_env_fn")) as probe:
        check_env(probe, base, name=name)
        check_env_step(probe, name=name)
        theirs = env_bounds(probe, name=name)
    if theirs != bounds:
        raise ValueError(f"{name} has action bounds {theirs}, the training env {bounds}: the evaluations would act in another action space")


def _intervened(res) -> dict[str, int]:
    """``{"intervened_episodes": n}`` for an evaluation env that reports a person taking over, else nothing."""
    return {"intervened_episodes": sum(res.intervened)} if res.intervened else {}


def resume(run_dir: str | Path) -> dict[str, Any]:
    """Continue the session in ``run_dir`` from its last checkpoint."""
    return Session.open(run_dir).run()


def refuse_if_in_use(run_dir: Path) -> None:
    """Raise :class:`~fdtorchrl.io.RunDirError` naming the process that holds ``run_dir``'s lock; writes nothing."""
    import fcntl
    import os

    path = run_dir / RunLock.FILE
    if not path.is_file():
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
        raise RunDirError(path, f"the run directory is in use by process {holder}; wait for it to finish or stop it") from None
    finally:
        os.close(fd)


def _uncheckpointed(run_dir: Path, leftovers: list[Path]) -> list[str]:
    """What ``run_dir``, which has no ``session.pt``, holds that a checkpoint covered (starting over would lose it).

    A session writes ``session.pt`` at episode 0, before any episode runs: without one, a complete
    line in ``episodes.jsonl``, a file under ``buffers/`` or a ``metrics.json`` means a checkpoint
    existed and was deleted (or the run predates the episode-0 checkpoint). What a kill before
    that first checkpoint leaves (empty buffer folders, no complete episode line) is no such data.
    """

    def holds_data(p: Path) -> bool:
        if p.is_dir():
            return any(q.is_file() for q in p.rglob("*"))
        return any(_episode_of(ln) is not None for ln in p.read_bytes().decode("utf-8", "replace").splitlines())

    return [p.name for p in leftovers if holds_data(p)] or (["metrics.json"] if (run_dir / "metrics.json").exists() else [])


def _unstarted(run_dir: Path) -> list[Path] | None:
    """The files to clear when ``run_dir`` holds a session that ran no episode (``session.pt`` at episode 0, no
    ``metrics.json``: a start killed before its first episode, e.g. a console never opened), else ``None``."""
    try:
        state = check_session(run_dir / CHECKPOINT, safe_torch_load(run_dir / CHECKPOINT), FORMAT)
    except (OSError, ValueError):  # RunDirError included: a damaged checkpoint is not taken for an empty one
        return None
    if state["episode"] != 0 or (run_dir / "metrics.json").exists():
        return None
    return [p for p in (run_dir / CHECKPOINT, run_dir / EPISODES, run_dir / "buffers", run_dir / STEPS) if p.exists()]


def _check_demos(cfg: ExperimentConfig, obs_dim: int | None, base: GenerativePolicy, env_name: str) -> None:
    """Refuse, before anything is written, a LeRobotDataset of demos (an algorithm's ``demos_from``) without what the env gives."""
    algo = cfg.algo_config()
    root = getattr(algo, "demos_from", "")
    if root:
        from fdtorchrl.data.lerobot import check_dataset, expected_features
        from fdtorchrl.envs.tasks import task_fps

        if obs_dim is None:
            raise ValueError(f"algo.demos_from reads vector observations (observation.state); {env_name} observes a dict")
        expected = expected_features(state_dim=obs_dim, action_dim=base.action_shape[-1])
        check_dataset(root, expected, fps=getattr(algo, "demos_fps", 0) or task_fps(cfg.task), what=f"{env_name} (algo.demos_from)")


def own_base(run_dir: Path, base_path: str | None) -> Path:
    """The run directory's own base file that ``config.json``'s ``base_path`` names (checked, not read).

    ``config.json`` is not trusted: ``base_path`` must be a relative path inside ``run_dir`` (the
    session records ``"base.pt"``, its own copy), so a resumed session reads no file elsewhere
    and pretrains nothing; another base is the caller's to pass (``Session.open(run_dir, base=...)``).
    """
    where = run_dir / CONFIG
    how = "pass the base to resume with: Session.open(run_dir, base=...)"
    if base_path is None:
        raise RunDirError(where, f"records no base_path (the session adapted a base of your own, or the file was edited): {how}")
    parts = Path(base_path).parts
    if not parts or Path(base_path).is_absolute() or ".." in parts:
        raise RunDirError(where, f"base_path {cut(base_path)} must name a file of the run directory (its own {BASE}); a resumed session reads no base from elsewhere: {how}")
    path = run_dir / base_path
    if not path.is_file():
        raise RunDirError(path, f"missing (config.json's base_path): {how}")
    return path


def _episode_rng_state(env) -> list | None:
    """Where the built-in task env's episode generators start its next episode (``None`` for other envs)."""
    try:
        return episode_rng_state(env, at_last_reset=True)
    except (AttributeError, TypeError):
        return None


def _episode_of(line: str) -> int | None:
    try:
        return int(json.loads(line)["episode"])
    except (ValueError, KeyError, TypeError, RecursionError):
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
