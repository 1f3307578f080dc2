"""TorchRL collectors for every method: in this process, in worker processes, or on Ray.

:func:`make_collector` builds a :class:`torchrl.collectors.Collector` for one of
:data:`BACKENDS`; every algorithm's rollouts and every evaluation go through it.

- ``"direct"``: one env in this process. For training it polls one step at a time and
  yields each episode as soon as it ends (``trajs_per_batch=1``), so the next episode
  starts only after the caller's update: each episode is collected with the policy
  trained after the previous one, and a resumed session replays exactly.
- ``"process"``: ``workers`` processes (TorchRL's multi-process collector).
- ``"ray"``: ``workers`` Ray actors (TorchRL's Ray collector); ``ray_address`` joins a
  running cluster (``None``: a local Ray instance of ``workers`` CPUs).

Workers build their policy from a copy of the caller's (TorchRL's ``policy_factory``),
with every :class:`torch.Generator` inside it reseeded per worker (:class:`WorkerPolicy`),
so workers do not draw the same noise. After an update, :func:`sync_weights` sends only
the part of the policy that training changed (TorchRL weight-sync schemes, by module
path), e.g. the noise policy's few hundred kilobytes rather than the base. Episodes from
workers arrive in the order they finish; a worker keeps collecting while the caller
updates, so its next episode may start on weights one update old.
"""
from __future__ import annotations

from typing import Any, Callable, Iterator, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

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


def reseed(obj: Any, seed: int) -> int:
    """Reseed every :class:`torch.Generator` held by ``obj`` and the fdtorchrl objects it holds; returns how many."""
    count, seen, stack = 0, set(), [obj]
    while stack:
        o = stack.pop()
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, torch.Generator):
            o.manual_seed(seed + 7919 * count)
            count += 1
        elif isinstance(o, (list, tuple)):
            stack.extend(o)
        elif isinstance(o, nn.Module) or type(o).__module__.startswith("fdtorchrl"):
            stack.extend(v for v in vars(o).values() if isinstance(v, (torch.Generator, nn.Module, list, tuple, dict)) or type(v).__module__.startswith("fdtorchrl"))
            if isinstance(o, nn.Module):
                stack.extend(o.children())
        elif isinstance(o, dict):
            stack.extend(o.values())
    return count


class WorkerPolicy:
    """A picklable policy factory: the caller's policy as a worker's own copy, its generators reseeded.

    Args:
        policy: the collection policy (pickled to the worker with the collector).
        seed: base seed of this worker's generators.
    """

    def __init__(self, policy: nn.Module, seed: int):
        self.policy, self.seed = policy, seed

    def __call__(self, *args) -> nn.Module:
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
        worker_seed: workers' generators are reseeded from ``worker_seed + 1000 * (i + 1)``.
    """
    common = dict(
        frames_per_batch=frames_per_batch, total_frames=total_frames, trajs_per_batch=trajs_per_batch, exploration_type=exploration_type,
        auto_register_policy_transforms=False,
        # no pre-allocated buffers: building them calls the policy once on a made-up step, which
        # would draw from its generators and start an episode of a stateful operator
        use_buffers=False,
    )
    if backend == "direct":
        if not callable(env_fns):
            raise ValueError("the 'direct' backend takes one env factory")
        return Collector(env_fns, policy, **common)
    env_fns = list(env_fns)
    workers = len(env_fns)
    check_backend(backend, workers)
    factories = [WorkerPolicy(policy, worker_seed + 1000 * (i + 1)) for i in range(workers)]
    kwargs: dict[str, Any] = dict(policy=policy, policy_factory=factories, backend=backend, num_collectors=workers, sync=True)
    if backend == "process":
        # tensors reach spawned workers through files: the file-descriptor strategy failed to
        # map shared storages in this sandbox ("unable to resize file")
        torch.multiprocessing.set_sharing_strategy("file_system")
        from torchrl.weight_update import MultiProcessWeightSyncScheme as Scheme
    else:
        from torchrl.weight_update import RayWeightSyncScheme as Scheme

        init = {"address": ray_address} if ray_address else {"num_cpus": workers, "include_dashboard": False}
        kwargs["backend_options"] = {"ray_init_config": init, "remote_configs": {"num_cpus": 1}}
    if sync_model_id is not None:
        kwargs["weight_sync_schemes"] = {sync_model_id: Scheme()}
    return Collector(env_fns, **kwargs, **common)


def sync_weights(collector: Collector, model_id: str | None) -> None:
    """Send the weights under ``model_id`` to the collector's workers (in-process: they are shared)."""
    if model_id is not None and type(collector) is not Collector:
        collector.update_policy_weights_(model_id=model_id)


def episodes(collector: Collector) -> Iterator[TensorDictBase]:
    """Complete episodes ``[1, T]`` from a collector built with ``trajs_per_batch``, padding removed."""
    for batch in collector:
        mask = batch.get(("collector", "mask"), None)
        for i in range(batch.batch_size[0]):
            ep = batch[i : i + 1]
            yield ep if mask is None else ep[:, mask[i]]


def model_path(root: nn.Module, module: nn.Module, part: str | None) -> str | None:
    """``"policy.<path of module in root>.<part>"``: a TorchRL model id, ``None`` when ``module`` is not in ``root``."""
    if part is None:
        return None
    for name, m in root.named_modules():
        if m is module:
            return ".".join(p for p in ("policy", name, part) if p)
    return None
