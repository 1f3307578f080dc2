"""Deployment modules: a noise source steering the frozen base, executed chunk by chunk."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from fdtorchrl import keys
from fdtorchrl.policies.base import GenerativePolicy


class SteeredPolicy(TensorDictModuleBase):
    """``a = base.sample(s, noise_source(s))`` (paper eq. 4): writes ``"noise"`` and ``"action_chunk"``.

    ``noise_source`` is any module writing ``"noise"`` from ``"observation"``:
    :class:`~fdtorchrl.modules.noise_policy.StandardNormalNoise` for the frozen
    base, the noise policy for FlowDAgger, a SAC actor for DSRL. It may be
    replaced at any time (``steered.noise_source = ...``).

    Args:
        base: the frozen generative policy.
        noise_source: module writing ``"noise"``.
    """

    def __init__(self, base: GenerativePolicy, noise_source: TensorDictModuleBase):
        super().__init__()
        self.base = base
        self.noise_source = noise_source
        self.in_keys = [keys.OBS]
        self.out_keys = [keys.NOISE, keys.ACTION_CHUNK]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.noise_source(td)
        td.set(keys.ACTION_CHUNK, self.base.sample(td.get(keys.OBS), td.get(keys.NOISE)))
        return td


class ChunkExecutor(TensorDictModuleBase):
    """Receding-horizon execution: sample a chunk, play its first ``execute_steps`` actions, resample.

    Called once per env step on a batched env; each env keeps its own queue and
    replans on its own schedule, on a reset (``"step_count" == 0``), or when
    :meth:`replan` is called for it (an operator handing back control). Writes
    ``"action"`` and, per step, the ``"noise"`` of the chunk being executed and
    ``"chunk_start"``. TorchRL's ``MultiStepActorWrapper`` has no way to cut a
    chunk short on a takeover, hence this module.

    Args:
        chunk_policy: writes ``"action_chunk"`` and ``"noise"`` (e.g. :class:`SteeredPolicy`).

    Keyword Args:
        execute_steps: actions played per chunk (<= H).
    """

    def __init__(self, chunk_policy: TensorDictModuleBase, *, execute_steps: int):
        super().__init__()
        if execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")
        self.chunk_policy = chunk_policy
        self.execute_steps = execute_steps
        self.in_keys = [keys.OBS, keys.STEP_COUNT]
        self.out_keys = [keys.ACTION, keys.NOISE, keys.CHUNK_START]
        self._chunk: torch.Tensor | None = None
        self._noise: torch.Tensor | None = None
        self._offset: torch.Tensor | None = None

    def reset_state(self) -> None:
        """Forget every queue (the next call replans every env)."""
        self._chunk = self._noise = self._offset = None

    def replan(self, mask: torch.Tensor) -> None:
        """Force envs where ``mask`` is True to sample a new chunk at their next step."""
        if self._offset is not None:
            self._offset[mask] = self.execute_steps

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims != 1:
            raise ValueError(f"ChunkExecutor needs a batched env (batch dims 1), got batch size {tuple(td.batch_size)}")
        n = td.batch_size[0]
        if self._offset is None or self._offset.shape[0] != n:
            self._offset = torch.full((n,), self.execute_steps, dtype=torch.long)
        fresh = self._offset >= self.execute_steps
        if keys.STEP_COUNT in td.keys():
            fresh |= td.get(keys.STEP_COUNT).reshape(n) == 0
        if fresh.any():
            sub = self.chunk_policy(td[fresh].select(keys.OBS))
            if self._chunk is None or self._chunk.shape[0] != n:
                self._chunk = sub.get(keys.ACTION_CHUNK).new_zeros(n, *sub.get(keys.ACTION_CHUNK).shape[1:])
                self._noise = sub.get(keys.NOISE).new_zeros(n, *sub.get(keys.NOISE).shape[1:])  # the noise may be larger than the chunk
            self._chunk[fresh] = sub.get(keys.ACTION_CHUNK)
            self._noise[fresh] = sub.get(keys.NOISE)
            self._offset[fresh] = 0
        td.set(keys.ACTION, self._chunk[torch.arange(n), self._offset])
        td.set(keys.NOISE, self._noise.clone())
        td.set(keys.CHUNK_START, fresh.unsqueeze(-1))
        self._offset += 1
        return td
