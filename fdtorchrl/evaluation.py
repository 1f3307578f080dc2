"""Success rate of a chunk policy on a fixed set of initial states, through TorchRL's evaluator or a collector.

In-process, :func:`evaluate` runs :class:`torchrl.collectors.Evaluator` with ``episode_sampling="per_env"``
(``env.rollout(break_when_all_done=True)``): each copy of the batched env plays its first episode and
is then left alone (no reset, no simulation, no chunk sampled) until every copy has finished.
Worker backends (``"process"``, ``"ray"``) run a TorchRL collector for ``max_steps`` steps of every copy.
The ``Evaluator`` is not measurably slower than the same ``env.rollout`` without it: 0.59 vs 0.61 of the raw
simulator's steps/s, paired and interleaved in one run (``benchmarks/results/scaling.md``, within its noise).
"""

from __future__ import annotations

import io
import math
import os
import pickle
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Evaluator
from torchrl.envs.utils import ExplorationType

from fdtorchrl import keys
from fdtorchrl.collection import make_collector
from fdtorchrl.data.chunks import episode_segments
from fdtorchrl.envs.common import seed_episodes
from fdtorchrl.envs.deployment import DeploymentEnv, EnvFn
from fdtorchrl.operators.env_reported import FLAG_KEY
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import ChunkExecutor
from fdtorchrl.workers import WorkerDied


@dataclass
class EvalResult:
    """Attributes: success_rate, successes and returns (one per episode, in seed order; returns: the
    summed rewards, empty for an env without one), intervened (one per episode: the env reported a person
    in control at some step; empty for an env that reports none), env_steps, seconds."""

    success_rate: float
    successes: list[bool] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    env_steps: int = 0
    seconds: float = 0.0
    intervened: list[bool] = field(default_factory=list)

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / max(self.seconds, 1e-9)


class Evaluation:
    """One episode from each of the initial states of seeds ``seed .. seed + episodes - 1``.

    Every :meth:`run` evaluates on the same episodes, whatever the backend: the envs are
    copies of ``env_fn()`` (batched as :class:`~fdtorchrl.envs.deployment.DeploymentEnv`
    batches them, copy ``j`` seeded ``seed + j``), split over ``workers`` in blocks of
    ``ceil(episodes / workers)`` copies. Each copy's first episode counts, played with
    ``ExplorationType.DETERMINISTIC`` (stochastic actors act by their mode). In-process,
    TorchRL's ``Evaluator`` plays exactly those episodes on a batched env built once and
    reused; with workers, a collector runs ``max_steps`` steps of every copy. Policy calls
    are batched across the copies of a worker. A copy's episode is the same on every backend
    (its initial state, and its actions for a deterministic chunk policy); a stochastic one
    draws the same noise until a copy finishes, then in-process the finished copies draw no more.

    Args:
        env_fn: the env factory.
        base: the frozen base (shapes of the per-env state).

    Keyword Args:
        episodes: evaluation episodes.
        seed: evaluation seed.
        execute_steps: actions played per chunk.
        max_steps: episode horizon.
        backend, workers, ray_address: where the envs run (see :mod:`fdtorchrl.collection`).
        intervention_key: the step flag an env whose person can take over reports (gym-hil's
            ``"is_intervention"``, read under ``"next"``): the episodes it marks are counted in
            :attr:`EvalResult.intervened`, since their success is not the policy's alone.
    """

    def __init__(
        self,
        env_fn: EnvFn,
        base: GenerativePolicy,
        *,
        episodes: int,
        seed: int,
        execute_steps: int,
        max_steps: int,
        backend: str = "direct",
        workers: int = 1,
        ray_address: str | None = None,
        intervention_key: str | None = FLAG_KEY,
    ):
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        self.base = base
        self.episodes, self.seed, self.execute_steps, self.max_steps = episodes, seed, execute_steps, max_steps
        self.backend, self.workers, self.ray_address, self.intervention_key = backend, workers, ray_address, intervention_key
        self.per_worker = math.ceil(episodes / workers)
        self.env_fns = [DeploymentEnv(env_fn, base, num_envs=self.per_worker, seed=seed + i * self.per_worker) for i in range(workers)]
        self.env = self.env_fns[0]() if backend == "direct" else None
        self._done: list[tuple[Any, EvalResult]] = []

    def run(self, chunk_policy: TensorDictModuleBase) -> EvalResult:
        """Evaluate ``chunk_policy`` (writes ``"action_chunk"`` and ``"noise"``, e.g. a ``SteeredPolicy``)."""
        envs = self.env if self.env is not None else self.env_fns
        return evaluate(
            chunk_policy,
            envs,
            seed=self.seed,
            execute_steps=self.execute_steps,
            max_steps=self.max_steps,
            episodes=self.episodes,
            backend=self.backend,
            ray_address=self.ray_address,
            intervention_key=self.intervention_key,
        )

    # the interface :class:`BackgroundEvaluation` shares: here each evaluation runs at submit
    def submit(self, chunk_policy: TensorDictModuleBase, tag: Any) -> None:
        """Evaluate ``chunk_policy`` now; :meth:`results` returns it under ``tag``."""
        self._done.append((tag, self.run(chunk_policy)))

    @property
    def pending(self) -> list:
        return []

    def results(self, wait: bool = False) -> list[tuple[Any, EvalResult]]:
        """The evaluations submitted since the last call, in submission order."""
        out, self._done = self._done, []
        return out

    def close(self) -> None:
        if self.env is not None and not self.env.is_closed:
            self.env.close()


@torch.no_grad()
def evaluate(
    chunk_policy: TensorDictModuleBase,
    env,
    *,
    seed: int,
    execute_steps: int,
    max_steps: int,
    episodes: int | None = None,
    backend: str = "direct",
    ray_address: str | None = None,
    intervention_key: str | None = None,
) -> EvalResult:
    """Each copy's first episode of a batched env, up to ``max_steps`` steps.

    ``env`` is a batched env (in-process: ``env.set_seed(seed)`` fixes its initial states; TorchRL's
    ``Evaluator`` rolls it out until every copy's episode ended) or, for the ``"process"`` / ``"ray"``
    backends, one env factory per worker, each seeded itself (see :class:`Evaluation`), run for
    ``max_steps`` steps of every copy by a collector. ``episodes`` keeps the first that many copies.
    ``env_steps`` counts the steps of the episodes that count in-process, every step with workers.
    ``intervention_key``: see :class:`Evaluation`.
    """
    executor = ChunkExecutor(chunk_policy, execute_steps=execute_steps)
    start = time.perf_counter()
    if backend == "direct":
        if keys.CHUNK_OFFSET not in env.observation_spec.keys():
            raise ValueError("evaluate needs an env that carries the deployed policy's state: build it with fdtorchrl.envs.deployment.DeploymentEnv")
        if not seed_episodes(env, seed):  # the same initial states at every evaluation (built-in tasks: without a reset's simulation)
            env.set_seed(seed)
        rollout = _first_episodes(executor, env, max_steps, episodes or env.batch_size.numel())
        return _result(rollout, rollout.get(_MASK), time.perf_counter() - start, intervention_key)
    frames = sum(fn.num_envs for fn in env) * max_steps
    collector = make_collector(
        env,
        executor,
        backend=backend,
        frames_per_batch=frames,
        trajs_per_batch=None,
        total_frames=frames,
        exploration_type=ExplorationType.DETERMINISTIC,
        ray_address=ray_address,
    )
    try:
        rollout = next(iter(collector))
    finally:
        collector.shutdown()
    rollout = rollout.reshape(-1, rollout.shape[-1])[:episodes]
    return _result(rollout, None, time.perf_counter() - start, intervention_key)


_MASK = ("collector", "mask")  # where TorchRL's Evaluator marks the steps of each copy's episode


def _first_episodes(executor: ChunkExecutor, env, max_steps: int, episodes: int):
    """The ``[episodes, T]`` rollout of TorchRL's ``Evaluator`` (``per_env``: one episode per copy), with its mask."""
    batches = []

    def keep(batch):  # the Evaluator hands its padded, masked trajectories to metrics_fn; its own metrics are unused
        batches.append(batch)
        return {}

    # a plain callable, not the module: Evaluator.evaluate puts a module in train mode afterwards
    evaluator = Evaluator(
        env,
        lambda td: executor(td),
        num_trajectories=episodes,
        max_steps=max_steps,
        episode_sampling="per_env",
        exploration_type=ExplorationType.DETERMINISTIC,
        metrics_fn=keep,
        dump_video=False,
        device="cpu",
    )
    try:
        evaluator.evaluate()
    finally:
        evaluator.shutdown()  # per_env runs no collector: the env stays open for the next evaluation
    return batches[0]


def _result(rollout, mask: torch.Tensor | None, seconds: float, intervention_key: str | None = None) -> EvalResult:
    """Each row's first episode (where ``mask`` marks it, else as :func:`episode_segments` finds it)."""
    if mask is not None:
        mask = mask.reshape(rollout.shape)
        rows = [(b, 0, int(mask[b].sum())) for b in range(rollout.shape[0])]
        successes = [bool(rollout[b, :stop].get((keys.NEXT, keys.SUCCESS)).any()) for b, _, stop in rows]
        steps = int(mask.sum())
    else:
        first: dict[int, tuple[int, int, bool]] = {}
        for b, start, stop, success in episode_segments(rollout):
            first.setdefault(b, (start, stop, success))
        rows = [(b, first[b][0], first[b][1]) for b in range(rollout.shape[0])]
        successes = [first[b][2] for b in range(rollout.shape[0])]
        steps = rollout.numel()
    reward = rollout.get((keys.NEXT, "reward"), None)
    returns = [] if reward is None else [float(reward[b, start:stop].sum()) for b, start, stop in rows]
    flag = None if intervention_key is None else rollout.get((keys.NEXT, intervention_key), None)
    intervened = [] if flag is None else [bool(flag.reshape(*rollout.shape, -1)[b, start:stop].any()) for b, start, stop in rows]
    return EvalResult(sum(successes) / len(successes), successes, returns, steps, seconds, intervened)


class BackgroundEvaluation:
    """:class:`Evaluation` in one worker process, beside the caller: :meth:`submit` returns at once.

    The session's adaptation loop keeps collecting and training while the worker evaluates
    the policy as it was when submitted (pickled at :meth:`submit`: later updates do not
    reach it), so on two cores an evaluation costs the loop almost nothing but the copy.
    The frozen base is sent once, when the worker starts: a submitted policy that holds
    this very ``base`` object refers to the worker's copy instead of carrying its weights
    again (a policy holding a trained copy of it, as SFT's and LoRA-DAgger's do, is sent
    whole). The base must therefore stay frozen in place, as every adapter here keeps it.
    The worker (spawned on the first submit) builds the evaluation envs once and serves
    every evaluation of the session; its results are the ones :class:`Evaluation` computes
    in this process from the same policy (tested). It exits with its parent.

    Args:
        env_fn, base, **settings: as :class:`Evaluation` takes them (``env_fn`` picklable).
    """

    def __init__(self, env_fn: EnvFn, base: GenerativePolicy, **settings):
        self._init = pickle.dumps((env_fn, base, settings))
        self._base = base
        self._pool: ProcessPoolExecutor | None = None
        self._started: Future | None = None
        self._futures: dict[Any, Future] = {}

    def submit(self, chunk_policy: TensorDictModuleBase, tag: Any) -> None:
        """Start evaluating ``chunk_policy`` as it is now; :meth:`results` returns it under ``tag``."""
        payload = self.snapshot(chunk_policy)  # taken here, before training moves on
        if self._pool is None:
            ctx = torch.multiprocessing.get_context("spawn")
            # the base travels as the first task, not in the spawn pipe: a worker that dies at start-up
            # then breaks the pool (a WorkerDied here) instead of blocking this process on a full pipe
            self._pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=_watch_parent, initargs=(os.getpid(),))
            self._started = self._pool.submit(_start_worker, self._init, torch.get_num_threads())
        try:
            self._futures[tag] = self._pool.submit(_evaluate_in_worker, payload)
        except BrokenProcessPool as err:  # the worker died earlier: :meth:`results` says so, after the caller's checkpoint
            self._futures[tag] = failed = Future()
            failed.set_exception(err)

    def snapshot(self, chunk_policy: TensorDictModuleBase) -> bytes:
        """The bytes :meth:`submit` sends: ``chunk_policy`` pickled, the frozen base by reference."""
        out = io.BytesIO()
        _BaseByReference(out, self._base).dump(chunk_policy)
        return out.getvalue()

    @property
    def pending(self) -> list:
        return list(self._futures)

    def results(self, wait: bool = False) -> list[tuple[Any, EvalResult]]:
        """The evaluations finished since the last call (all of them with ``wait``), in submission order."""
        done = [tag for tag, fut in self._futures.items() if wait or fut.done()]
        out = []
        for tag in done:
            try:  # the pool watches its worker: a dead one fails every pending future (no wait outlives it)
                out.append((tag, self._futures[tag].result()))
            except Exception as err:
                problem = self._start_problem()
                if not (problem or isinstance(err, BrokenProcessPool)):
                    raise  # the evaluation itself failed: its own error
                raise WorkerDied(f"the evaluation worker process died before returning the evaluation of episode {tag}{problem}") from None
            del self._futures[tag]
        return out

    def _start_problem(self) -> str:
        """Why the worker could not start (its own error), or ``""``."""
        started = self._started
        if started is None or not started.done() or started.cancelled():
            return ""
        err = started.exception()
        return "" if err is None or isinstance(err, BrokenProcessPool) else f" (at start-up: {type(err).__name__}: {' '.join(str(err).split())[:200]})"

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._futures.clear()


class _BaseByReference(pickle.Pickler):
    """Pickles an object graph with ``base`` left out, named by reference (the worker has its own copy)."""

    def __init__(self, file, base: GenerativePolicy):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.base = base

    def persistent_id(self, obj):
        return "base" if obj is self.base else None


class _WorkerUnpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        if pid != "base":
            raise pickle.UnpicklingError(f"unknown reference {pid!r} in an evaluation snapshot (expected 'base')")
        return _WORKER.base


_WORKER: Evaluation | None = None


def _watch_parent(parent: int) -> None:
    """The worker's initializer: exit when the session's process is gone (a killed session leaves no evaluator)."""

    def exit_with_parent() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=exit_with_parent, daemon=True).start()


def _start_worker(init: bytes, threads: int) -> None:
    """The worker's first task: build the evaluation envs once, from the parent's pickle (never from a file)."""
    global _WORKER
    torch.set_num_threads(threads)
    env_fn, base, settings = pickle.loads(init)
    _WORKER = Evaluation(env_fn, base, **settings)


def _evaluate_in_worker(payload: bytes) -> EvalResult:
    if _WORKER is None:
        raise RuntimeError("the evaluation worker did not start (its first task failed)")
    return _WORKER.run(_WorkerUnpickler(io.BytesIO(payload)).load())
