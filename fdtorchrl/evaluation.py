"""Success rate of a chunk policy on a fixed set of initial states, all envs in one batch."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fdtorchrl.data.chunks import episode_segments
from fdtorchrl.policies.steered import ChunkExecutor


@dataclass
class EvalResult:
    """Attributes: success_rate, successes (one per episode, in env order), env_steps, seconds."""

    success_rate: float
    successes: list[bool] = field(default_factory=list)
    env_steps: int = 0
    seconds: float = 0.0

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / max(self.seconds, 1e-9)


@torch.no_grad()
def evaluate(chunk_policy: TensorDictModuleBase, env, *, seed: int, execute_steps: int, max_steps: int) -> EvalResult:
    """Run one episode per env of the batched ``env`` from the initial states of ``seed``.

    ``env.set_seed(seed)`` fixes the initial states, so every call with the same
    seed evaluates on the same episodes. Policy calls are batched across envs.

    Args:
        chunk_policy: writes ``"action_chunk"`` and ``"noise"`` (e.g. a ``SteeredPolicy``).
        env: a batched env with one copy per evaluation episode.

    Keyword Args:
        seed: evaluation seed.
        execute_steps: actions played per chunk.
        max_steps: episode horizon.
    """
    executor = ChunkExecutor(chunk_policy, execute_steps=execute_steps)
    env.set_seed(seed)
    start = time.perf_counter()
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # stochastic TorchRL actors act by their mode
        rollout = env.rollout(max_steps, executor, break_when_any_done=False)
    seconds = time.perf_counter() - start
    first: dict[int, bool] = {}
    for b, _, _, success in episode_segments(rollout):
        first.setdefault(b, success)
    successes = [first[b] for b in range(rollout.batch_size[0])]
    return EvalResult(sum(successes) / len(successes), successes, rollout.numel(), seconds)
