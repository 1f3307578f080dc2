"""Deployment modules: a noise source steering the frozen base, executed chunk by chunk."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from fdtorchrl import keys
from fdtorchrl.observations import check_observation
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.randomness import generators


class SteeredPolicy(TensorDictModuleBase):
    """``a = base.sample(s, noise_source(s))`` (paper eq. 4): writes ``"noise"`` and ``"action_chunk"``.

    ``noise_source`` is any module writing ``"noise"`` from ``"observation"``:
    :class:`~fdtorchrl.modules.noise_policy.StandardNormalNoise` for the frozen
    base, the noise policy for FlowDAgger, a SAC actor for DSRL. It may be
    replaced at any time (``steered.noise_source = ...``).

    The base encodes the observation once per decision: the sampler reuses that conditioning,
    and a noise source that reads ``"base_features"`` (a module of it lists the key among its
    ``in_keys``) gets ``base.features(cond)``, detached, without a second pass. The observation is
    checked against ``base.observation_spec`` first (:func:`~fdtorchrl.observations.check_observation`):
    a missing camera, an HWC or float image, a NaN raise one ``ValueError`` naming the key.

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
        self._spec_of: tuple | None = None  # (base, its observation spec)
        self._reads_of: tuple | None = None  # (noise source, whether it reads the base's features)

    def generators(self) -> list[torch.Generator]:
        """The noise source's generators, then the base's (:mod:`fdtorchrl.randomness`)."""
        return generators(self.noise_source, self.base)

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(keys.OBS)
        spec = self._spec()
        if spec is not None:
            check_observation(obs, spec)
        cond = self.base.encode(obs)
        if self._reads_features():
            td.set(keys.BASE_FEATURES, self.base.features(cond).detach())
        td = self.noise_source(td)
        noise = td.get(keys.NOISE)
        self.base.check_noise(noise, td.batch_size)
        td.set(keys.ACTION_CHUNK, self.base.decode(self.base.sample_from_cond(cond, noise), cond))
        return td

    def _spec(self):
        """The base's observation spec, or ``None`` for a base that declares none (read once per base: a vector
        base builds its spec on every read, a third of a millisecond a decision)."""
        if self._spec_of is None or self._spec_of[0] is not self.base:
            try:
                spec = self.base.observation_spec
            except NotImplementedError:
                spec = None
            self._spec_of = (self.base, spec)
        return self._spec_of[1]

    def _reads_features(self) -> bool:
        """Whether a module of the noise source lists ``"base_features"`` (found once per noise source)."""
        if self._reads_of is None or self._reads_of[0] is not self.noise_source:
            self._reads_of = (self.noise_source, any(keys.BASE_FEATURES in getattr(m, "in_keys", ()) for m in self.noise_source.modules()))
        return self._reads_of[1]


class ChunkExecutor(TensorDictModuleBase):
    """Receding-horizon execution: sample a chunk, play its first ``execute_steps`` actions, resample.

    Called once per env step on a batched env. Its per-env state lives in the
    tensordict, not in the module, so one instance serves any number of envs,
    workers and collectors: ``"action_chunk"`` (the chunk being played),
    ``"noise"`` (the noise that produced it) and ``"chunk_offset"`` (actions of it
    already played). An env carries them from step to step when it has
    :func:`~fdtorchrl.envs.deployment.deployment_primer` among its transforms (the
    session adds it). An env replans on a reset (``"step_count" == 0``), when its
    chunk prefix is used up, or when :meth:`replan` marks it (an operator taking
    over or handing back); an env that TorchRL's partial steps leave out (``"_step"`` False) keeps its
    state. Writes ``"action"``, ``"chunk_start"`` and the state, and ``"render"``:
    True where the next step samples a chunk, so an env with cameras renders only the frames a
    decision reads (a new episode's first observation is always rendered).

    TorchRL's ``MultiStepActorWrapper`` keeps a chunk cache in the tensordict too,
    but it writes back only the chunk keys it indexes along time, so the noise of a
    world-action model (a latent larger than the chunk) cannot ride along with the
    chunk it produced; this module is the small replacement.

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
        self.in_keys = [keys.OBS, keys.STEP_COUNT, keys.ACTION_CHUNK, keys.NOISE, keys.CHUNK_OFFSET]
        self.out_keys = [keys.ACTION, keys.NOISE, keys.ACTION_CHUNK, keys.CHUNK_START, keys.CHUNK_OFFSET, keys.RENDER]

    def replan(self, td: TensorDictBase, mask: torch.Tensor) -> None:
        """Make the envs where ``mask`` ``[B]`` is True sample a new chunk at their next step."""
        offset = td.get(keys.CHUNK_OFFSET)
        td.set(keys.CHUNK_OFFSET, torch.where(mask.reshape(offset.shape), torch.full_like(offset, self.execute_steps), offset))
        td.set(keys.RENDER, td.get(keys.CHUNK_OFFSET) >= self.execute_steps)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims != 1:
            raise ValueError(f"ChunkExecutor needs a batched env (batch dims 1), got batch size {tuple(td.batch_size)}")
        n = td.batch_size[0]
        offset = td.get(keys.CHUNK_OFFSET, None)
        offset = torch.full((n,), self.execute_steps, dtype=torch.long) if offset is None else offset.reshape(n).long()
        fresh = offset >= self.execute_steps
        step = td.get(keys.STEP_COUNT, None)
        if step is not None:
            fresh = fresh | (step.reshape(n) == 0)
        # TorchRL's partial steps (``rollout(break_when_all_done=True)``): an env whose episode ended is not
        # stepped again; it samples no chunk and its state stays as it was
        active = td.get("_step", None)
        active = torch.ones(n, dtype=torch.bool) if active is None else active.reshape(n)
        fresh = fresh & active
        chunk, noise = td.get(keys.ACTION_CHUNK, None), td.get(keys.NOISE, None)
        if fresh.any():
            every = bool(fresh.all())
            sub = self.chunk_policy(td.select(keys.OBS) if every else td.select(keys.OBS)[fresh])
            if every:
                chunk, noise = sub.get(keys.ACTION_CHUNK), sub.get(keys.NOISE)
            elif chunk is None or noise is None:
                raise RuntimeError("ChunkExecutor: some envs continue a chunk the tensordict does not carry; add deployment_primer to the env")
            else:  # new tensors: the collected data of earlier steps keeps its own
                chunk, noise = chunk.clone(), noise.clone()
                chunk[fresh] = sub.get(keys.ACTION_CHUNK).to(chunk.dtype)
                noise[fresh] = sub.get(keys.NOISE).to(noise.dtype)
            offset = torch.where(fresh, torch.zeros_like(offset), offset)
        td.set(keys.ACTION, chunk[torch.arange(n), offset.clamp(max=chunk.shape[1] - 1)])
        td.set(keys.ACTION_CHUNK, chunk)
        td.set(keys.NOISE, noise)
        td.set(keys.CHUNK_START, fresh.unsqueeze(-1))
        td.set(keys.CHUNK_OFFSET, torch.where(active, offset + 1, offset).unsqueeze(-1))
        td.set(keys.RENDER, ((offset + 1 >= self.execute_steps) & active).unsqueeze(-1))  # the next step decides: its observation is read
        return td
