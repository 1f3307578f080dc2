"""TorchRL collectors for every method: in this process, in worker processes, or on Ray.

:func:`make_collector` builds a :class:`torchrl.collectors.Collector` for one of
:data:`BACKENDS`; every algorithm's rollouts and every evaluation go through it.

- ``"direct"``: one env in this process. For training it polls one step at a time and
  :func:`episodes` yields each episode as soon as it ends, so the next episode
  starts only after the caller's update: each episode is collected with the policy
  trained after the previous one, and a resumed session replays exactly.
- ``"process"``: ``workers`` processes (TorchRL's multi-process collector).
- ``"ray"``: ``workers`` Ray actors (TorchRL's Ray collector); ``ray_address`` joins a
  running cluster (``None``: a local Ray instance of ``workers`` CPUs).

Workers build their policy from a copy of the caller's (TorchRL's ``policy_factory``),
with the generators it declares (:mod:`fdtorchrl.randomness`) reseeded per worker after
the first (:class:`WorkerPolicy`), so workers do not draw the same noise. After an update,
:func:`sync_weights` sends worker processes only the part of the policy that training
changed (a TorchRL weight-sync scheme by module path: the noise policy, not the base);
Ray actors get the whole policy (see :func:`sync_weights`). Episodes from
workers arrive in the order they finish; a worker keeps collecting while the caller
updates, so its next episode may start on weights one update old.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from fdtorchrl import keys
from fdtorchrl.randomness import generators, reseed

BACKENDS = ("direct", "process", "ray")


def check_backend(backend: str, workers: int) -> None:
    """Raise a one-line ``ValueError`` for an unknown backend or a worker count it cannot take."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if backend == "direct" and workers != 1:
        raise ValueError(f"the 'direct' backend runs one env in this process; got workers={workers} (use backend 'process' or 'ray')")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError('backend "ray" needs the ray package: pip install -e ".[ray]"') from None


@contextmanager
def generators_kept(obj: Any) -> Iterator[list[torch.Tensor]]:
    """Run the block, then put back the generators ``obj`` declares (:func:`~fdtorchrl.randomness.generators`) and torch's global one.

    Yields the states the generators had on entry (what a checkpoint of the block's draws needs).
    """
    gens = generators(obj)
    states = [g.get_state() for g in gens]
    try:
        with torch.random.fork_rng(devices=[]):
            yield states
    finally:
        for g, state in zip(gens, states):
            g.set_state(state)


class WorkerPolicy:
    """A picklable policy factory: the caller's policy as a worker's own copy, its declared generators reseeded.

    Args:
        policy: the collection policy (pickled to the worker with the collector).
        seed: base seed of this worker's generators (``None``: keep the caller's states).
    """

    def __init__(self, policy: nn.Module, seed: int | None):
        self.policy, self.seed = policy, seed

    def __call__(self, *args) -> nn.Module:
        if self.seed is not None:
            reseed(self.policy, self.seed)
        return self.policy


def make_collector(
    env_fns: Callable | Sequence[Callable],
    policy: nn.Module,
    *,
    backend: str = "direct",
    frames_per_batch: int = 1,
    trajs_per_batch: int | None = 1,
    total_frames: int = -1,
    exploration_type: ExplorationType = ExplorationType.RANDOM,
    sync_model_id: str | None = None,
    ray_address: str | None = None,
    worker_seed: int = 0,
    postproc: Callable[[TensorDictBase], TensorDictBase] | None = None,
) -> Collector:
    """A TorchRL collector of ``policy`` on the envs of ``env_fns`` (one factory per worker).

    Args:
        env_fns: a factory (``"direct"``) or one factory per worker.
        policy: the collection policy.

    Keyword Args:
        backend: one of :data:`BACKENDS`.
        frames_per_batch: env steps per poll (all workers together).
        trajs_per_batch: yield this many complete episodes per batch (``None``: fixed-frame batches).
        total_frames: stop after this many frames (-1: never).
        exploration_type: RANDOM for training data, DETERMINISTIC for evaluation.
        sync_model_id: the module path (``"policy.<...>"``) whose weights :func:`sync_weights`
            sends to workers (``None``: nothing is synced).
        ray_address: an existing Ray cluster to join (``"ray"`` backend; ``None``: start a local one).
        worker_seed: worker ``i > 0`` reseeds its generators from ``worker_seed + 1000 * i``; worker 0
            continues the caller's, so one worker replays what the in-process backend draws.
        postproc: applied to every collected batch (TorchRL's ``postproc``, e.g. a
            :class:`~torchrl.envs.Transform`; ``None``: none).
    """
    common: dict[str, Any] = dict(
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        trajs_per_batch=trajs_per_batch,
        exploration_type=exploration_type,
        auto_register_policy_transforms=False,
        # no pre-allocated buffers: building them calls the policy once on a made-up step, which
        # would draw from its generators and start an episode of a stateful operator
        use_buffers=False,
        postproc=postproc,
    )
    if trajs_per_batch is not None and backend != "ray":  # the Ray collector takes no layout option
        common["traj_format"] = "padded"  # one episode per row, as episodes() reads them
    if backend == "direct":
        if not callable(env_fns):
            raise ValueError("the 'direct' backend takes one env factory")
        return Collector(env_fns, policy, **common)
    env_fns = list(env_fns)
    workers = len(env_fns)
    check_backend(backend, workers)
    factories = [WorkerPolicy(policy, None if i == 0 else worker_seed + 1000 * i) for i in range(workers)]
    kwargs: dict[str, Any] = dict(policy_factory=factories, backend=backend, num_collectors=workers, sync=True)
    if backend == "process":
        # tensors reach spawned workers through files: the file-descriptor strategy failed to
        # map shared storages in this sandbox ("unable to resize file")
        torch.multiprocessing.set_sharing_strategy("file_system")
        from torchrl.weight_update import MultiProcessWeightSyncScheme

        if sync_model_id is not None:  # the policy is then the weights' source, beside the workers' factories
            kwargs.update(policy=policy, weight_sync_schemes={sync_model_id: MultiProcessWeightSyncScheme()})
    else:
        if total_frames < 0:  # the Ray collector stops at once on TorchRL's "endless" -1
            common["total_frames"] = 2**62
        init = {"address": ray_address} if ray_address else {"num_cpus": workers, "include_dashboard": False}
        inner = {k: common.pop(k) for k in ("auto_register_policy_transforms", "use_buffers")}  # options of each remote collector
        # an evaluation's actors reserve no CPU: they run while the training actors wait for the
        # trainer (sync mode), and a reservation would leave them unscheduled beside those
        cpus = 1 if exploration_type == ExplorationType.RANDOM else 0
        kwargs["backend_options"] = {"ray_init_config": init, "remote_configs": {"num_cpus": cpus}, "collector_kwargs": inner}
        # whole episodes differ in length from worker to worker: each batch then comes from one
        kwargs["sync"] = trajs_per_batch is None
        if sync_model_id is None:  # no weight sync at all: a second Ray collector's sync group would wait on the first's
            kwargs["weight_sync_schemes"] = {}
    return Collector(env_fns, **kwargs, **common)


def sync_weights(collector: Collector, policy: nn.Module, model_id: str | None) -> int:
    """Send the weights under ``model_id`` of ``policy`` to the collector's workers; returns the bytes sent per worker.

    In-process they are shared: nothing is sent. Worker processes receive the submodule
    ``model_id`` names (a weight-sync scheme by module path). Ray actors receive the whole
    policy: TorchRL 0.15's Ray weight sync by module path timed out here (its gloo store),
    and its default updater applies only a whole policy's weights.
    """
    if model_id is None or type(collector) is Collector:
        return 0
    if type(collector).__name__ == "RayCollector":
        weights = TensorDict.from_module(policy)
        collector.update_policy_weights_(weights)
        return weights.bytes()
    collector.update_policy_weights_(model_id=model_id)
    part = policy.get_submodule(model_id.removeprefix("policy").lstrip("."))
    return TensorDict.from_module(part).bytes()


def episodes(collector: Collector) -> Iterator[TensorDictBase]:
    """Complete episodes ``[1, T]``: from a collector built with ``trajs_per_batch``, padding removed, or from
    one that yields steps (``trajs_per_batch=None``: the in-process backend), their steps joined at each episode's end."""
    if type(collector) is Collector and collector.trajs_per_batch is None:  # the Ray collector has no such setting
        yield from _episodes_from_steps(collector)
        return
    for batch in collector:
        batch = batch.reshape(-1, batch.shape[-1])  # the Ray collector keeps the env's batch dimension
        mask = batch.get(("collector", "mask"), None)
        for i in range(batch.batch_size[0]):
            ep = batch[i : i + 1]
            yield ep if mask is None else ep[:, mask[i]]


def _episodes_from_steps(collector: Collector) -> Iterator[TensorDictBase]:
    """What TorchRL's ``trajs_per_batch=1`` yields, for a collector of one env: a step at a time, kept until its
    episode's ``("next", "done")``. TorchRL's own assembly sorts and re-indexes every polled batch by its trajectory
    ids: 1.4 ms a step when a poll is one step (12% of a main-job session's wall time, measured); here a step is kept as it comes."""
    steps: list[TensorDictBase] = []
    for batch in collector:
        envs = batch.batch_size[0] if batch.batch_dims > 1 else 1
        if envs != 1:
            raise ValueError(f"episodes() joins the steps of one env, but this collector's env runs {envs} copies: build it with trajs_per_batch=1")
        batch = batch.reshape(1, -1)  # one env: [1, frames]
        done = batch.get((keys.NEXT, keys.DONE)).reshape(-1)
        start = 0
        for end in (done.nonzero().flatten() + 1).tolist():
            steps.append(batch[:, start:end])
            yield steps[0] if len(steps) == 1 else TensorDict.cat(steps, dim=1)
            steps, start = [], end
        if start < batch.shape[1]:
            steps.append(batch[:, start:])


def model_path(root: nn.Module, module: nn.Module, part: str | None) -> str | None:
    """``"policy.<path of module in root>.<part>"``: a TorchRL model id, ``None`` when ``module`` is not in ``root``."""
    if part is None:
        return None
    for name, m in root.named_modules():
        if m is module:
            return ".".join(p for p in ("policy", name, part) if p)
    return None
