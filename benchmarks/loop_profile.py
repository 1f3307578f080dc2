"""Where the adaptation loop's time goes: sampling a training batch, and one full update.

    python benchmarks/loop_profile.py [--rows 5000] [--batch 256] [--calls 500]

Fills the two buffers of :class:`~fdtorchrl.data.buffers.DualReplayBuffer`
memory-mapped on disk (``--rows`` rows each, the fields a MetaWorld session stores:
39-dim observations, the default base's 4 x 4 chunks, corrections written through
:class:`~fdtorchrl.inversion.transform.ActionInversion` with its diagnostics),
then measures on one torch thread, each against its baseline in the same run:

* ms per sample: ``DualReplayBuffer.sample()`` (one storage read per buffer) against
  TorchRL's ``ReplayBufferEnsemble(..., sample_from_all=True).sample()`` over the
  same two buffers;
* ms per sample also as ``DualReplayBuffer.batches`` reads an update's batches (in blocks,
  one storage read per buffer per block);
* ms per update: ``FlowDAgger.update`` of the default configuration on those buffers
  (batches in blocks, :class:`~fdtorchrl.objectives.flowdagger.FlowDAggerLoss` forward,
  backward and an Adam step of the default noise policy), per update; beside it the same
  step with one ``sample()`` per update, with the ensemble, and on a batch in memory.

Each figure is the median over ``--repeats`` rounds of ``--calls`` calls (updates), after a
warm-up; each round times every variant in turn, so a varying load on a shared
machine falls on the baseline and the new path alike. Writes benchmarks/results/loop_profile_sampling.{md,json}.

    python benchmarks/loop_profile.py --session [--episodes 50] [--session-only]

also breaks one main-job session's wall time down by phase: ``ExperimentConfig()``
(FlowDAgger on assembly-v3, 50 episodes), the base pretrained or loaded from cache first
(pretraining excluded), one torch thread, no logger, no progress bar, a temporary run dir.
Every phase's callables are wrapped with accumulating timers for the duration of the run
(:class:`PhaseClock`); nothing else changes. Writes benchmarks/results/loop_profile.{md,json},
with ms per sample and per update from the microbenchmark above, same run (``--session-only``
skips it, and leaves them out).
"""
from __future__ import annotations

import dataclasses
import functools
import os
import statistics
import struct
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from unittest import mock

import harness
import torch
from tensordict import TensorDict
from torchrl.data import ReplayBufferEnsemble, TensorDictReplayBuffer

from fdtorchrl import keys
from fdtorchrl.algorithms.base import make_adam
from fdtorchrl.algorithms.flowdagger import FlowDAgger, FlowDAggerConfig
from fdtorchrl.data.buffers import DualReplayBuffer
from fdtorchrl.inversion.transform import ActionInversion
from fdtorchrl.modules.noise_policy import make_noise_policy
from fdtorchrl.objectives.flowdagger import FlowDAggerLoss
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.pretrain import PretrainConfig

OBS_DIM = 39  # MetaWorld v3 observations
ACTION_DIM = 4


def fill_buffers(directory: str, *, rows: int, batch_size: int, noise_shape: tuple[int, int]) -> DualReplayBuffer:
    """Memory-mapped buffers: ``rows`` corrections written through :class:`ActionInversion` and ``rows`` autonomous chunks.

    The base is an untrained flow-matching head of the default size (what matters here
    is the fields and sizes stored, not the targets), inverted with the default inverter;
    no filter, so every correction is stored.
    """
    g = torch.Generator().manual_seed(0)
    horizon, action_dim = noise_shape
    base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=OBS_DIM, action_dim=action_dim, horizon=horizon)).requires_grad_(False)
    inversion = ActionInversion(base, max_recon_error=None)
    buffers = DualReplayBuffer(inversion, batch_size=batch_size, capacity=2 * rows, directory=directory)
    for start in range(0, rows, 500):  # a session stores its corrections an episode at a time
        n = min(500, rows - start)
        obs = torch.randn(n, OBS_DIM, generator=g)
        corrections = TensorDict(
            {
                keys.OBS: obs, keys.EXPERT_CHUNK: base.sample(obs, torch.randn(n, *noise_shape, generator=g)),
                keys.PROPOSED_ACTION: torch.randn(n, *noise_shape, generator=g), keys.EPISODE: torch.full((n,), start // 500), keys.STEP: torch.arange(n),
            },
            [n],
        )
        buffers.extend_interventions(corrections)
    buffers.extend_autonomous(TensorDict({keys.OBS: torch.randn(rows, OBS_DIM, generator=g), keys.NOISE_TARGET: torch.randn(rows, *noise_shape, generator=g)}, [rows]))
    if len(buffers.interventions) != rows:
        raise RuntimeError(f"stored {len(buffers.interventions)} of {rows} corrections")
    return buffers


def ensemble_sampler(buffers: DualReplayBuffer) -> Callable[[], TensorDict]:
    """The baseline: TorchRL's ensemble over the same two buffers, exactly half from each."""
    both = ReplayBufferEnsemble(buffers.interventions, buffers.autonomous, sample_from_all=True, batch_size=buffers.batch_size)
    return lambda: both.sample().reshape(-1)


def ms_per_call(fns: dict[str, Callable[[], object]], *, calls: int, repeats: int) -> dict[str, float]:
    """Median over ``repeats`` rounds of the mean wall time of ``calls`` calls of each function, in ms.

    The rounds interleave the functions (one block of each per round, after ``calls // 10``
    warm-up calls of each), so a load that comes and goes on a shared machine falls on all of them alike.
    """
    for fn in fns.values():
        for _ in range(max(1, calls // 10)):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            times[name].append((time.perf_counter() - start) / calls * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def update_step(sample: Callable[[], TensorDict], noise_shape: tuple[int, int]) -> Callable[[], None]:
    """One FlowDAgger update of the default noise policy: sample, loss, backward, Adam step."""
    config = FlowDAggerConfig()
    policy = make_noise_policy(OBS_DIM, noise_shape, hidden=config.hidden, depth=config.depth)
    loss = FlowDAggerLoss(policy)
    optimizer = make_adam(loss.parameters(), lr=config.lr)  # what FlowDAgger.update steps with

    def step() -> None:
        value = loss(sample())[keys.LOSS_NOISE]
        optimizer.zero_grad()
        value.backward()
        optimizer.step()

    return step


def bare_update(buffers: DualReplayBuffer, noise_shape: tuple[int, int]) -> Callable[[], None]:
    """The floor: the default noise policy's network alone (its MLP, without the normaliser), MSE, backward and the same
    fused Adam, on one batch already in memory as plain tensors; no TorchRL, no tensordict, no normaliser."""
    config = FlowDAggerConfig()
    net = make_noise_policy(OBS_DIM, noise_shape, hidden=config.hidden, depth=config.depth).module.mlp
    optimizer = make_adam(net.parameters(), lr=config.lr)
    batch = buffers.sample()
    x, y = batch.get(keys.OBS).clone(), batch.get(keys.NOISE_TARGET).flatten(1).clone()

    def step() -> None:
        value = (net(x) - y).pow(2).mean()
        optimizer.zero_grad()
        value.backward()
        optimizer.step()

    return step


def adapter_update(buffers: DualReplayBuffer, noise_shape: tuple[int, int]) -> tuple[Callable[[], None], int]:
    """``FlowDAgger.update`` itself (the default configuration) on these buffers: its
    ``updates_per_episode`` updates, batches read in blocks (``DualReplayBuffer.batches``)."""
    base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=OBS_DIM, action_dim=noise_shape[1], horizon=noise_shape[0])).requires_grad_(False)
    adapter = FlowDAgger(FlowDAggerConfig(), base, obs_dim=OBS_DIM)
    adapter.buffers = buffers
    return adapter.update, adapter.config.updates_per_episode


def _repeated(fn: Callable[[], object], n: int) -> Callable[[], None]:
    def run() -> None:
        for _ in range(n):
            fn()

    return run


def profile_sampling(buffers: DualReplayBuffer, *, calls: int, repeats: int) -> dict[str, float]:
    """ms per batch: one ``sample()`` call, the batches of one update read in blocks (``batches``), and the
    ensemble baseline, interleaved in one run (each variant timed on an update's worth of batches)."""
    n = FlowDAggerConfig().updates_per_episode
    fns = {
        "ms_per_sample_baseline": _repeated(ensemble_sampler(buffers), n),
        "ms_per_sample": _repeated(buffers.sample, n),
        "ms_per_sample_in_blocks": lambda: list(buffers.batches(n)),
    }
    return {name: ms / n for name, ms in ms_per_call(fns, calls=max(1, calls // n), repeats=repeats).items()}


def profile_update(buffers: DualReplayBuffer, noise_shape: tuple[int, int], *, calls: int, repeats: int) -> dict[str, float]:
    """ms per full update: ``FlowDAgger.update`` (batches in blocks), the same step with one
    ``sample()`` per update, with the ensemble baseline, and on a batch already in memory;
    interleaved, each variant timed on ``updates_per_episode`` updates."""
    update, n = adapter_update(buffers, noise_shape)
    fns = {
        "ms_per_update_baseline": _repeated(update_step(ensemble_sampler(buffers), noise_shape), n),
        "ms_per_update_sample_per_step": _repeated(update_step(buffers.sample, noise_shape), n),
        "ms_per_update_no_sampling": _repeated(update_step(_fixed_batch(buffers), noise_shape), n),
        "ms_per_update_bare_torch": _repeated(bare_update(buffers, noise_shape), n),
        "ms_per_update": update,
    }
    return {name: ms / n for name, ms in ms_per_call(fns, calls=max(1, calls // n), repeats=repeats).items()}


def _fixed_batch(buffers: DualReplayBuffer) -> Callable[[], TensorDict]:
    batch = buffers.sample()
    return lambda: batch


def report(results: dict[str, float], settings: dict) -> str:
    r = results
    return "\n".join(
        [
            f"Loop profile: two memory-mapped buffers of {settings['rows']} rows each, batch {settings['batch_size']} (half from each), "
            f"noise {settings['noise_shape'][0]} x {settings['noise_shape'][1]}, noise policy {settings['hidden']} x {settings['depth']}, "
            f"median of {settings['repeats']} rounds of {settings['calls']} calls (or {settings['calls']} updates).",
            "",
            "| step | ms | ms, ReplayBufferEnsemble | ratio |",
            "|---|---|---|---|",
            f"| sample one batch: one `sample()` call | {r['ms_per_sample']:.3f} | {r['ms_per_sample_baseline']:.3f} | {r['ms_per_sample_baseline'] / r['ms_per_sample']:.1f}x faster |",
            f"| sample one batch: an update's batches read in blocks (`batches`) | {r['ms_per_sample_in_blocks']:.3f} | {r['ms_per_sample_baseline']:.3f} | {r['ms_per_sample_baseline'] / r['ms_per_sample_in_blocks']:.1f}x faster |",
            f"| full update: `FlowDAgger.update` (batches in blocks, loss, backward, Adam), per update | {r['ms_per_update']:.3f} | {r['ms_per_update_baseline']:.3f} | {r['ms_per_update_baseline'] / r['ms_per_update']:.1f}x faster |",
            f"| full update, one `sample()` per update | {r['ms_per_update_sample_per_step']:.3f} | {r['ms_per_update_baseline']:.3f} | {r['ms_per_update_baseline'] / r['ms_per_update_sample_per_step']:.1f}x faster |",
            "",
            f"The same update on a batch already in memory (no sampling): {r['ms_per_update_no_sampling']:.3f} ms; "
            f"`FlowDAgger.update` costs {r['ms_per_update'] / r['ms_per_update_no_sampling']:.2f}x that. "
            f"The network alone (the noise policy's MLP, MSE, backward, the same fused Adam, plain tensors in memory): "
            f"{r['ms_per_update_bare_torch']:.3f} ms; `FlowDAgger.update` costs {r['ms_per_update'] / r['ms_per_update_bare_torch']:.2f}x that floor.",
            "",
            f"Absolute times move with the machine's load (cores: {settings['cores']}, shared with other jobs when run here; one-minute load average "
            f"{settings['load_average']:.1f} at the start); the ratios compare variants timed in the same rounds.",
        ]
    )


class PhaseClock:
    """Accumulating wall-time timers around callables, nested without double counting.

    :meth:`call` runs a callable under a phase name; phases may nest. Each phase gets its
    *self* time (its calls' wall time minus the time of timed phases called inside them), so
    the self times of all phases add up to at most the wall time. A call made while an
    ``"evaluate"`` phase runs is booked under the scope ``"eval"``, every other under
    ``"train"``: an evaluation's simulator steps and policy calls stay inside the evaluation.

    Examples:
        >>> clock = PhaseClock()
        >>> clock.call("outer", lambda: clock.call("inner", time.sleep, 0.01))
        >>> clock.self_s[("train", "outer")] < clock.self_s[("train", "inner")]
        True
    """

    def __init__(self):
        self.self_s: dict[tuple[str, str], float] = defaultdict(float)
        self.inclusive_s: dict[tuple[str, str], float] = defaultdict(float)
        self.calls: dict[tuple[str, str], int] = defaultdict(int)
        self._stack: list[list] = []  # [phase, time spent in timed phases called inside it]

    def call(self, phase: str, fn: Callable, *args, **kwargs):
        """``fn(*args, **kwargs)``, its wall time booked under ``phase``."""
        scope = "eval" if phase == "evaluate" or any(frame[0] == "evaluate" for frame in self._stack) else "train"
        outermost = all(frame[0] != phase for frame in self._stack)  # a phase calling itself counts once
        self._stack.append([phase, 0.0])
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            elapsed = time.perf_counter() - start
            _, inner = self._stack.pop()
            key = (scope, phase)
            self.self_s[key] += elapsed - inner
            self.calls[key] += 1
            if outermost:
                self.inclusive_s[key] += elapsed
            if self._stack:
                self._stack[-1][1] += elapsed

    def wrap(self, stack: ExitStack, owner: type, name: str, phase: str) -> None:
        """Time every call of ``owner.name`` under ``phase`` until ``stack`` closes (the attribute is restored then)."""
        original = getattr(owner, name)

        @functools.wraps(original)
        def timed(*args, **kwargs):
            return self.call(phase, original, *args, **kwargs)

        stack.enter_context(mock.patch.object(owner, name, timed))

    def wrap_iterator(self, stack: ExitStack, module, name: str, phase: str) -> None:
        """Time each ``next`` of the iterators that ``module.name(...)`` returns under ``phase``."""
        original = getattr(module, name)

        @functools.wraps(original)
        def timed(*args, **kwargs) -> Iterator:
            it = iter(original(*args, **kwargs))
            while True:
                try:
                    item = self.call(phase, next, it)
                except StopIteration:
                    return
                yield item

        stack.enter_context(mock.patch.object(module, name, timed))

    def get(self, phase: str, scope: str = "train", *, inclusive: bool = False) -> float:
        return (self.inclusive_s if inclusive else self.self_s).get((scope, phase), 0.0)


# The phases; "other" is the session's wall time minus their sum.
PHASES = ("simulate", "policy", "operator", "invert", "buffer_write", "buffer_sample", "train", "evaluate", "checkpoint")
# Timed only to say what "other" holds; each one's self time excludes every phase above.
OTHER_PARTS = {
    "collect": "TorchRL's collector and env stack around the simulator: the training episodes' `next()` minus the phases called inside it",
    "deploy_wrappers": "`InterventionPolicy.forward` and `ChunkExecutor.forward` minus the policy and the operator: gate, chunk bookkeeping, checks",
    "observe": "`FlowDAgger.observe` minus buffer writes and inversion: chunking the episode, screening, the raw record",
    "build_envs": "building envs: `TaskEnv` and `DeploymentEnv` calls (the probe env, the training env, the 25 evaluation envs), wherever they run",
    "finish": "`Session._finish`: metrics.json, the final checkpoints, the success-rate plot",
}


def instrument(clock: PhaseClock, stack: ExitStack, operator_type: type) -> None:
    """Wrap every timed callable of a FlowDAgger session on a MetaWorld task (see :data:`PHASES`)."""
    import fdtorchrl.session as session_module
    from fdtorchrl.algorithms.flowdagger import FlowDAgger
    from fdtorchrl.envs import TaskEnv
    from fdtorchrl.envs.deployment import DeploymentEnv
    from fdtorchrl.envs.metaworld import MetaWorldTask
    from fdtorchrl.operators.intervention import InterventionPolicy
    from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
    from fdtorchrl.session import Session

    for owner, name, phase in (
        (MetaWorldTask, "step", "simulate"),
        (SteeredPolicy, "forward", "policy"),
        (operator_type, "act", "operator"),
        (ActionInversion, "invert", "invert"),
        (DualReplayBuffer, "extend_interventions", "buffer_write"),
        (DualReplayBuffer, "extend_autonomous", "buffer_write"),
        (TensorDictReplayBuffer, "extend", "buffer_write"),  # the raw corrections' buffer too
        (DualReplayBuffer, "sample", "buffer_sample"),
        (FlowDAgger, "update", "train"),
        (Session, "_submit_eval", "evaluate"),
        (Session, "_harvest_evals", "evaluate"),
        (Session, "save", "checkpoint"),
        (InterventionPolicy, "forward", "deploy_wrappers"),
        (ChunkExecutor, "forward", "deploy_wrappers"),
        (FlowDAgger, "observe", "observe"),
        (Session, "_finish", "finish"),
        (TaskEnv, "__call__", "build_envs"),
        (TaskEnv, "batched", "build_envs"),
        (DeploymentEnv, "__call__", "build_envs"),
    ):
        clock.wrap(stack, owner, name, phase)
    clock.wrap_iterator(stack, session_module, "episodes", "collect")


class TimedTaskEnv:
    """The main job's env factory (:class:`~fdtorchrl.envs.TaskEnv`), which also times ``MetaWorldTask.step`` in the
    background evaluation's worker process and keeps the running total in ``sim_file`` (8 bytes, a float).

    In this process the :class:`PhaseClock` times the same method; the worker has no clock of its own.
    """

    def __init__(self, task: str, max_episode_steps: int, sim_file: str):
        from fdtorchrl.envs import TaskEnv

        self.env_fn, self.sim_file = TaskEnv(task, max_episode_steps=max_episode_steps), sim_file

    def _install(self) -> None:
        import multiprocessing

        from fdtorchrl.envs.metaworld import MetaWorldTask

        if multiprocessing.parent_process() is None or getattr(MetaWorldTask.step, "_timed", False):
            return
        original, fd, total = MetaWorldTask.step, os.open(self.sim_file, os.O_WRONLY | os.O_CREAT), [0.0]

        def step(*args, **kwargs):
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                total[0] += time.perf_counter() - start
                os.pwrite(fd, struct.pack("d", total[0]), 0)

        step._timed = True
        MetaWorldTask.step = step

    def __call__(self):
        self._install()
        return self.env_fn()

    def batched(self, num_envs: int):
        self._install()
        return self.env_fn.batched(num_envs)


def worker_simulate_s(sim_file: str) -> float:
    data = Path(sim_file).read_bytes() if Path(sim_file).exists() else b""
    return struct.unpack("d", data[:8])[0] if len(data) >= 8 else 0.0


def profile_session(episodes: int, *, eval_in_background: bool = True) -> dict:
    """One main-job session (``episodes`` episodes), its wall time broken down by phase; the base is pretrained (or loaded) first."""
    from fdtorchrl.experiment import ExperimentConfig
    from fdtorchrl.operators.scripted import scripted_expert
    from fdtorchrl.pretrain import load_or_pretrain
    from fdtorchrl.session import Session

    load_avg_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as run_dir:
        cfg = dataclasses.replace(ExperimentConfig(), episodes=episodes, run_dir=run_dir, logger="", progress=False, eval_in_background=eval_in_background)
        base = load_or_pretrain(cfg.base_config(), cache_dir=cfg.cache_dir, progress=False)  # excluded from the session's time
        clock = PhaseClock()
        with ExitStack() as stack:
            instrument(clock, stack, type(scripted_expert(cfg.task)))
            start = time.perf_counter()
            sim_file = str(Path(run_dir) / "worker_simulate_s.bin")
            session = Session.create(cfg, base=base, env_fn=TimedTaskEnv(cfg.task, cfg.max_episode_steps, sim_file))
            background = type(session.evaluation).__name__ == "BackgroundEvaluation"
            created = time.perf_counter()
            metrics = session.run()
            session_s = time.perf_counter() - start
            sim_worker = worker_simulate_s(sim_file)
    # every phase is its self time in the training scope, but evaluate: everything inside it
    phases = {p: clock.get("evaluate", "eval", inclusive=True) if p == "evaluate" else clock.get(p) for p in PHASES}
    other_parts = {p: clock.get(p) for p in OTHER_PARTS}
    sim_train, sim_eval = phases["simulate"], clock.get("simulate", "eval") + sim_worker
    train_wall = session_s - phases["evaluate"]
    eval_worker_s = sum(e["env_steps"] / e["steps_per_second"] for e in metrics["evaluations"]) if background else 0.0
    return {
        "session_s": session_s,
        "simulate_s": sim_train + sim_eval,
        "phases_s": phases,
        "other_s": session_s - sum(phases.values()),
        "other_parts_s": {**other_parts, "rest": session_s - sum(phases.values()) - sum(other_parts.values())},
        "ratio_session_to_simulate": session_s / (sim_train + sim_eval),
        "training": {"wall_s": train_wall, "simulate_s": sim_train, "ratio_wall_to_simulate": train_wall / sim_train, "simulate_share": sim_train / train_wall},
        "evaluation": {
            "wall_s": phases["evaluate"], "simulate_s": sim_eval, "policy_s": clock.get("policy", "eval"), "evaluations": len(metrics["evaluations"]),
            "env_steps": sum(e["env_steps"] for e in metrics["evaluations"]),
            "background": background, "worker_wall_s": eval_worker_s, "worker_simulate_s": sim_worker,
        },
        "create_s": created - start,
        "calls": {f"{scope}/{phase}": n for (scope, phase), n in sorted(clock.calls.items())},
        "updates": metrics["totals"]["updates"],
        "ms_per_update_in_session": (phases["train"] + phases["buffer_sample"]) / max(1, metrics["totals"]["updates"]) * 1e3,
        "env_steps_train": metrics["totals"]["env_steps"],
        "episodes": episodes,
        "load_avg_start": load_avg_start,
        "base_sr": metrics["base_sr"],
        "adapted_sr": metrics["adapted_sr"],
    }


PHASE_DEFINITIONS = {
    "simulate": "`MetaWorldTask.step` during the training episodes (MetaWorld's own step: `mj_step`, reward, observation)",
    "policy": "`SteeredPolicy.forward` during the training episodes: the noise source (N(0, I) before the first update, the noise policy after) and the base's sampling",
    "operator": "`MetaWorldExpert.act`, the scripted operator (asked at every training step: the gate compares its action with the policy's)",
    "invert": "`ActionInversion.invert`: the inverter, the reconstruction and the diagnostics of every stored correction",
    "buffer_write": "`DualReplayBuffer.extend_interventions` / `extend_autonomous` and TorchRL's `TensorDictReplayBuffer.extend` (the raw corrections' buffer too), minus `invert`: the filters and the memory-mapped writes",
    "buffer_sample": "`DualReplayBuffer.sample`, inside the updates",
    "train": "`FlowDAgger.update` minus `buffer_sample`: the loss, backward and Adam steps",
    "evaluate": "`Session._submit_eval` and `Session._harvest_evals` in the session's process, with everything they call (the base's evaluation at episode 0 and every `eval_every` episodes). With the evaluation in the background (the default): the policy's snapshot, sending it, taking results, and the wait for the last evaluation at the end; the evaluation itself runs in the worker process (its simulator time is in `simulate_s`). In-process: the whole evaluation",
    "checkpoint": "`Session.save`: `session.pt` (the adapter's state, every generator), atomically, after every episode",
}


def session_report(r: dict, sampling: dict | None) -> str:
    session, phases = r["session_s"], r["phases_s"]
    tr, ev = r["training"], r["evaluation"]
    rows = [f"| {p} | {phases[p]:.1f} | {phases[p] / session:.1%} | {PHASE_DEFINITIONS[p]} |" for p in PHASES]
    rows.append(f"| other | {r['other_s']:.1f} | {r['other_s'] / session:.1%} | the session's wall time minus the phases above (split below) |")
    other = [f"| {p} | {r['other_parts_s'][p]:.1f} | {r['other_parts_s'][p] / session:.1%} | {OTHER_PARTS[p]} |" for p in OTHER_PARTS]
    other.append(f"| rest | {r['other_parts_s']['rest']:.1f} | {r['other_parts_s']['rest'] / session:.1%} | untimed: building the session (adapter, collector, the base's fingerprint; {r['create_s']:.1f} s for `Session.create` including the base's evaluation), the loop's own bookkeeping, `episodes.jsonl` |")
    outside_sim = {p: phases[p] for p in PHASES if p not in ("simulate", "evaluate")}
    outside_sim["evaluate outside the simulator"] = ev["wall_s"] - ev["simulate_s"]
    outside_sim.update({f"other: {p}": v for p, v in r["other_parts_s"].items()})
    big = sorted(((v, k) for k, v in outside_sim.items()), reverse=True)[:3]
    lines = [
        f"Phase breakdown of one main-job session: `ExperimentConfig()` (FlowDAgger on assembly-v3, {r['episodes']} episodes, evaluation of 25 episodes every 10), "
        "pretraining excluded (the base cached or pretrained before the clock starts), one torch thread, no logger, no progress bar, a temporary run dir. "
        "Wall time from `Session.create` to the end of `run()`; each phase's callables are wrapped with accumulating timers (`PhaseClock` in the script), nothing else changes. "
        "Nested timers do not double count: each phase's time excludes the timed phases called inside it, except `evaluate`, which holds everything it calls.",
        "",
        f"**Session {session:.1f} s ÷ simulator {r['simulate_s']:.1f} s = {r['ratio_session_to_simulate']:.2f}** (bar: ≤ 2.0). "
        f"`simulate_s` is every `MetaWorldTask.step` of the run: {tr['simulate_s']:.1f} s in training episodes, {ev['simulate_s']:.1f} s in evaluations.",
        "",
        f"Training alone (session minus `evaluate`): {tr['wall_s']:.1f} s, of which {tr['simulate_s']:.1f} s in the simulator "
        f"({tr['simulate_share']:.0%}; wall ÷ simulator {tr['ratio_wall_to_simulate']:.2f}); {r['env_steps_train']} training env steps, {r['updates']} updates. "
        + (
            f"Evaluation: {ev['evaluations']} evaluations, {ev['wall_s']:.1f} s, {ev['env_steps']} env steps, of which {ev['simulate_s']:.1f} s simulator "
            f"({ev['simulate_s'] / ev['wall_s']:.0%}), {ev['policy_s']:.1f} s policy (`SteeredPolicy.forward`) and "
            f"{ev['wall_s'] - ev['simulate_s'] - ev['policy_s']:.1f} s the rest (TorchRL's evaluation collector and env stack, the chunk executor)."
            if not ev.get("background") else
            f"Evaluation, in the background worker beside the loop: {ev['evaluations']} evaluations, {ev['worker_wall_s']:.1f} s of the worker's time, "
            f"{ev['env_steps']} env steps, {ev['worker_simulate_s']:.1f} s simulator; {ev['wall_s']:.1f} s of the session's own time "
            "(snapshots, results, and the wait for the last evaluation)."
        ),
        "",
        f"An update inside this session (`train` + `buffer_sample` over {r['updates']} updates, on the session's own buffers): "
        f"**{r['ms_per_update_in_session']:.2f} ms** (bar for one full update: ≤ 3 ms; the microbenchmark's `ms_per_update` below times it on two 5000-row buffers).",
        "",
        "| phase | s | share of session | definition |",
        "|---|---|---|---|",
        *rows,
        "",
        "What `other` holds:",
        "",
        "| part | s | share of session | definition |",
        "|---|---|---|---|",
        *other,
        "",
        "Biggest non-simulator phases: " + ", ".join(f"{k} ({v:.1f} s, {v / session:.0%})" for v, k in big) + ".",
        "",
        f"Base SR {r['base_sr']:.2f} → adapted {r['adapted_sr']:.2f} (the run is the main job's, not tuned for this benchmark).",
    ]
    if "inline_eval_baseline" in r:
        b = r["inline_eval_baseline"]
        lines += [
            "",
            f"Same run, the same session with its evaluations in-process (`--eval_in_background false`, the behaviour before): session {b['session_s']:.1f} s "
            f"(training alone {b['training_wall_s']:.1f} s, evaluation {b['evaluate_s']:.1f} s) ÷ simulator {b['simulate_s']:.1f} s = {b['ratio_session_to_simulate']:.2f}; "
            f"base SR {b['base_sr']:.2f} → adapted {b['adapted_sr']:.2f}. The background evaluation's session is **{b['session_s'] / session:.2f}x** faster in wall time; "
            f"the simulator's own time is {b['simulate_s']:.1f} s in-process and {r['simulate_s']:.1f} s with the worker stepping beside the loop (the ratio counts both processes' steps).",
        ]
    if sampling is not None:
        lines += ["", f"Same run, `benchmarks/results/loop_profile_sampling.md`'s microbenchmark: {sampling['ms_per_sample']:.3f} ms per sample ({sampling['ms_per_sample_in_blocks']:.3f} ms a batch in blocks, as updates read them), {sampling['ms_per_update']:.3f} ms per update (`FlowDAgger.update`; the network's own step, plain PyTorch: {sampling['ms_per_update_bare_torch']:.3f} ms, so {sampling['ms_per_update'] / sampling['ms_per_update_bare_torch']:.2f}x that floor)."]
    lines += [
        "",
        f"One-minute load average when the run started: {r.get('load_avg_start', float('nan')):.1f} on {r.get('machine_details', r['machine'])['cores']} cores. "
        "Absolute seconds move with the machine and its load; "
        "the ratios within one run are what to compare. "
        f"The timers themselves add a few microseconds per timed call ({sum(r['calls'].values())} calls in all, counted in the json), booked to the phase they wrap "
        "or to the caller's phase.",
    ]
    return "\n".join(lines)


def run_sampling(args) -> dict[str, float]:
    """The sampling microbenchmark; writes benchmarks/results/loop_profile_sampling.{md,json}."""
    pre, config = PretrainConfig(), FlowDAggerConfig()
    noise_shape = (pre.horizon, ACTION_DIM)
    settings = {"cores": os.cpu_count(), "load_average": os.getloadavg()[0], "rows": args.rows, "batch_size": args.batch, "calls": args.calls, "repeats": args.repeats, "noise_shape": list(noise_shape), "hidden": config.hidden, "depth": config.depth}
    with tempfile.TemporaryDirectory() as directory:
        buffers = fill_buffers(directory, rows=args.rows, batch_size=args.batch, noise_shape=noise_shape)
        results = {**profile_sampling(buffers, calls=args.calls, repeats=args.repeats), **profile_update(buffers, noise_shape, calls=args.calls, repeats=args.repeats)}
    harness.write("loop_profile_sampling", {**results, "settings": settings})
    return results


TABLES = {"loop_profile_sampling": lambda d: report(d, d["settings"]), "loop_profile": lambda d: session_report(d, d.get("sampling"))}


def main() -> None:
    parser = harness.parser(__doc__, "loop-profile")
    parser.add_argument("--rows", type=int, default=5000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--session", action="store_true", help="also profile one main-job session by phase (loop_profile.{md,json})")
    parser.add_argument("--session-only", action="store_true", help="the session profile without the sampling microbenchmark")
    parser.add_argument("--episodes", type=int, default=50, help="adaptation episodes of the profiled session (the main job: 50)")
    parser.add_argument("--baseline", action="store_true", help="then the same session with in-process evaluation, in the same run, for comparison")
    args = harness.parse(parser, smoke={"rows": 300, "batch": 32, "calls": 5, "repeats": 1, "episodes": 1})
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.manual_seed(0)
    sampling = None if args.session_only else run_sampling(args)
    if not (args.session or args.session_only):
        return
    r = profile_session(args.episodes)
    if args.baseline:  # the same session with its evaluations in this process (before they ran in the background)
        b = profile_session(args.episodes, eval_in_background=False)
        r["inline_eval_baseline"] = {k: b[k] for k in ("session_s", "simulate_s", "ratio_session_to_simulate", "base_sr", "adapted_sr")}
        r["inline_eval_baseline"]["training_wall_s"] = b["training"]["wall_s"]
        r["inline_eval_baseline"]["evaluate_s"] = b["phases_s"]["evaluate"]
    if sampling is not None:
        r.update(ms_per_sample=sampling["ms_per_sample"], ms_per_update=sampling["ms_per_update"])
    harness.write("loop_profile", {**r, "sampling": sampling})


if __name__ == "__main__":
    main()
