"""Where the adaptation loop's time goes: sampling a training batch, and one full update.

    python benchmarks/loop_profile.py [--rows 5000] [--batch 256] [--calls 500]

Fills the two buffers of :class:`~fdtorchrl.data.buffers.DualReplayBuffer`
memory-mapped on disk (``--rows`` rows each, the fields a MetaWorld session stores:
39-dim observations, the default base's 4 x 4 chunks, corrections written through
:class:`~fdtorchrl.inversion.transform.ActionInversion` with its diagnostics),
then measures on one torch thread, each against its baseline in the same run:

* ms per sample: ``DualReplayBuffer.sample()`` (one storage read per buffer) against
  TorchRL's ``ReplayBufferEnsemble(..., sample_from_all=True).sample()`` over the
  same two buffers (the sampler before 2026-12-15);
* ms per update: sample, :class:`~fdtorchrl.objectives.flowdagger.FlowDAggerLoss`
  forward, backward and an Adam step of the default noise policy
  (``FlowDAggerConfig`` width and depth), with either sampler.

Each figure is the median over ``--repeats`` rounds of ``--calls`` calls, after a
warm-up; each round times every variant in turn, so a varying load on a shared
machine falls on the baseline and the new path alike. Writes benchmarks/results/loop_profile_sampling.{md,json}.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torchrl.data import ReplayBufferEnsemble

from _common import machine, quiet, write
from fdtorchrl import keys
from fdtorchrl.algorithms.flowdagger import FlowDAggerConfig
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
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)

    def step() -> None:
        value = loss(sample())[keys.LOSS_NOISE]
        optimizer.zero_grad()
        value.backward()
        optimizer.step()

    return step


def profile_sampling(buffers: DualReplayBuffer, *, calls: int, repeats: int) -> dict[str, float]:
    """ms per batch of the new sampler and of the ensemble baseline, interleaved in one run."""
    return ms_per_call({"ms_per_sample_baseline": ensemble_sampler(buffers), "ms_per_sample": buffers.sample}, calls=calls, repeats=repeats)


def profile_update(buffers: DualReplayBuffer, noise_shape: tuple[int, int], *, calls: int, repeats: int) -> dict[str, float]:
    """ms per full update with the new sampler, with the ensemble baseline, and on a batch already in memory."""
    steps = {
        "ms_per_update_baseline": update_step(ensemble_sampler(buffers), noise_shape),
        "ms_per_update": update_step(buffers.sample, noise_shape),
        "ms_per_update_no_sampling": update_step(_fixed_batch(buffers), noise_shape),
    }
    return ms_per_call(steps, calls=calls, repeats=repeats)


def _fixed_batch(buffers: DualReplayBuffer) -> Callable[[], TensorDict]:
    batch = buffers.sample()
    return lambda: batch


def report(results: dict[str, float], settings: dict) -> str:
    r = results
    return "\n".join(
        [
            f"Loop profile: two memory-mapped buffers of {settings['rows']} rows each, batch {settings['batch_size']} (half from each), "
            f"noise {settings['noise_shape'][0]} x {settings['noise_shape'][1]}, noise policy {settings['hidden']} x {settings['depth']}, "
            f"median of {settings['repeats']} interleaved rounds of {settings['calls']} calls.",
            "",
            "| step | ms, this sampler | ms, ReplayBufferEnsemble | ratio |",
            "|---|---|---|---|",
            f"| sample one batch | {r['ms_per_sample']:.3f} | {r['ms_per_sample_baseline']:.3f} | {r['ms_per_sample_baseline'] / r['ms_per_sample']:.1f}x faster |",
            f"| full update (sample, loss, backward, Adam) | {r['ms_per_update']:.3f} | {r['ms_per_update_baseline']:.3f} | {r['ms_per_update_baseline'] / r['ms_per_update']:.1f}x faster |",
            "",
            f"The same update on a batch already in memory (no sampling): {r['ms_per_update_no_sampling']:.3f} ms; "
            f"sampling is {r['ms_per_sample'] / r['ms_per_update']:.0%} of an update.",
            "",
            f"Absolute times move with the machine's load (cores: {settings['cores']}, shared with other jobs when run here); "
            "the ratios compare variants timed in the same interleaved rounds.",
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=5000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    quiet()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    pre, config = PretrainConfig(), FlowDAggerConfig()
    noise_shape = (pre.horizon, ACTION_DIM)
    settings = {"cores": machine()["cores"], "rows": args.rows, "batch_size": args.batch, "calls": args.calls, "repeats": args.repeats, "noise_shape": list(noise_shape), "hidden": config.hidden, "depth": config.depth}
    with tempfile.TemporaryDirectory() as directory:
        buffers = fill_buffers(directory, rows=args.rows, batch_size=args.batch, noise_shape=noise_shape)
        results = {**profile_sampling(buffers, calls=args.calls, repeats=args.repeats), **profile_update(buffers, noise_shape, calls=args.calls, repeats=args.repeats)}
    m = machine()
    summary = f"{m['cores']} cores ({m['cpu']}), torch {m['torch']}, {m['torch_threads']} thread(s), {m['platform']}"
    write("loop_profile_sampling", {**results, "machine": summary, "machine_details": m, "settings": settings}, report(results, settings))


if __name__ == "__main__":
    main()
