"""From a collected rollout ``[B, T]`` to training chunks.

An observation may be a vector or a TensorDict (cameras, state; :mod:`fdtorchrl.observations`):
either is indexed the same way, and images stay uint8.

Correction chunks are the operator's executed actions: the observation where
a chunk starts and the H actions that followed, all under the operator's
control in one episode. Autonomous chunks are the noise the policy used for
each chunk it executed on its own in an episode that ended in success.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys


def episode_segments(rollout: TensorDictBase) -> list[tuple[int, int, int, bool]]:
    """``(env, start, stop, success)`` for every episode (or episode part) in a ``[B, T]`` rollout."""
    done = rollout.get((keys.NEXT, keys.DONE)).reshape(rollout.batch_size)
    success = rollout.get((keys.NEXT, keys.SUCCESS)).reshape(rollout.batch_size)
    out = []
    for b in range(done.shape[0]):
        ends = (done[b].nonzero().flatten() + 1).tolist()
        if not ends or ends[-1] != done.shape[1]:
            ends.append(done.shape[1])
        start = 0
        for stop in ends:
            out.append((b, start, stop, bool(success[b, start:stop].any())))
            start = stop
    return out


def correction_chunks(rollout: TensorDictBase, horizon: int, *, stride: int = 1, episode_offset: int = 0) -> TensorDict:
    """Chunks of ``horizon`` consecutive operator actions, one every ``stride`` steps of a takeover.

    Returns a ``[N]`` TensorDict with ``"observation"`` (at the chunk start),
    ``"expert_chunk"`` ``[N, H, A]``, ``"proposed_action"`` (the policy's actions
    over the same steps), ``"episode"``, ``"step"`` and, when the rollout has it,
    ``"timestamp"`` (of the chunk's first step).
    """
    if horizon < 1 or stride < 1:
        raise ValueError(f"need horizon >= 1 and stride >= 1, got horizon={horizon}, stride={stride}")
    rows = []
    intervened = rollout.get(keys.INTERVENED).reshape(rollout.batch_size)
    for ep, (b, start, stop, _) in enumerate(episode_segments(rollout)):
        iv = intervened[b, start:stop]
        if iv.numel() < horizon:
            continue
        full = iv.unfold(0, horizon, 1).all(-1).nonzero().flatten().tolist()
        next_ok = -1
        for t in full:
            if t < next_ok:
                continue
            s = start + t
            rows.append((b, s, ep + episode_offset, t))
            next_ok = t + stride
    obs = rollout.get(keys.OBS)
    act_dim = rollout.get(keys.ACTION).shape[-1]
    if not rows:
        return TensorDict(
            {
                keys.OBS: obs[0, :0].clone(),
                keys.EXPERT_CHUNK: torch.zeros(0, horizon, act_dim),
                keys.PROPOSED_ACTION: torch.zeros(0, horizon, act_dim),
                keys.EPISODE: torch.zeros(0, dtype=torch.long),
                keys.STEP: torch.zeros(0, dtype=torch.long),
                **({keys.TIMESTAMP: torch.zeros(0, dtype=torch.float64)} if keys.TIMESTAMP in rollout.keys() else {}),
            },
            batch_size=[0],
        )
    b_idx = torch.tensor([r[0] for r in rows])
    s_idx = torch.tensor([r[1] for r in rows])
    window = s_idx[:, None] + torch.arange(horizon)
    return TensorDict(
        {
            keys.OBS: obs[b_idx, s_idx],
            keys.EXPERT_CHUNK: rollout.get(keys.ACTION)[b_idx[:, None], window],
            keys.PROPOSED_ACTION: rollout.get(keys.PROPOSED_ACTION)[b_idx[:, None], window],
            keys.EPISODE: torch.tensor([r[2] for r in rows]),
            # the step within the episode: the env's own count where it has one, so a batch that
            # starts mid-episode still names the right step
            keys.STEP: rollout.get(keys.STEP_COUNT).reshape(rollout.batch_size)[b_idx, s_idx].long() if keys.STEP_COUNT in rollout.keys() else torch.tensor([r[3] for r in rows]),
            **({keys.TIMESTAMP: rollout.get(keys.TIMESTAMP).reshape(rollout.batch_size)[b_idx, s_idx]} if keys.TIMESTAMP in rollout.keys() else {}),
        },
        batch_size=[len(rows)],
    )


def autonomous_chunks(rollout: TensorDictBase, *, successful_only: bool = True) -> TensorDict:
    """``(observation, noise)`` of every chunk the policy executed without a takeover.

    A chunk counts if no step from its start to the next chunk start was
    intervened; with ``successful_only`` only episodes that succeeded
    contribute. The noise is written as ``"noise_target"`` (what the noise
    policy regresses) beside ``"observation"``.
    """
    start = rollout.get(keys.CHUNK_START).reshape(rollout.batch_size)
    iv = rollout.get(keys.INTERVENED).reshape(rollout.batch_size) if keys.INTERVENED in rollout.keys() else torch.zeros_like(start)
    picks = []
    for b, s0, s1, success in episode_segments(rollout):
        if successful_only and not success:
            continue
        starts = (start[b, s0:s1].nonzero().flatten() + s0).tolist() + [s1]
        for t, t_next in zip(starts[:-1], starts[1:]):
            if not iv[b, t:t_next].any():
                picks.append((b, t))
    obs = rollout.get(keys.OBS)
    noise = rollout.get(keys.NOISE)
    if not picks:
        return TensorDict({keys.OBS: obs[0, :0].clone(), keys.NOISE_TARGET: noise.new_zeros(0, *noise.shape[-2:])}, batch_size=[0])
    b_idx = torch.tensor([p[0] for p in picks])
    t_idx = torch.tensor([p[1] for p in picks])
    return TensorDict({keys.OBS: obs[b_idx, t_idx], keys.NOISE_TARGET: noise[b_idx, t_idx]}, batch_size=[len(picks)])


def chunk_transitions(rollout: TensorDictBase, *, reward: str = "success") -> TensorDict:
    """Noise-space transitions (DSRL): one per executed chunk of a ``[B, T]`` rollout.

    Each chunk from a ``"chunk_start"`` to the next one (or the episode end)
    becomes ``("observation", "action" = its flattened noise)`` with ``("next",
    "observation")`` after its last step, ``("next", "reward")`` (``"success"``:
    1 if the task succeeded within the chunk, DSRL's sparse reward; ``"dense"``:
    the sum of the env's rewards) and ``("next", "terminated" / "truncated" /
    "done")`` of its last step: the transitions
    :func:`~fdtorchrl.envs.noise_space.make_noise_space_env` produces.
    """
    if reward not in ("success", "dense"):
        raise ValueError(f"reward must be 'success' or 'dense', got {reward!r}")
    shape = rollout.batch_size
    start = rollout.get(keys.CHUNK_START).reshape(shape)
    nxt = rollout.get(keys.NEXT)
    spans = []
    for b, s0, s1, _ in episode_segments(rollout):
        starts = (start[b, s0:s1].nonzero().flatten() + s0).tolist()
        spans += [(b, t, t_next) for t, t_next in zip(starts, starts[1:] + [s1])]
    obs, noise = rollout.get(keys.OBS), rollout.get(keys.NOISE)
    if not spans:
        spans_b = spans_t = spans_e = torch.zeros(0, dtype=torch.long)
    else:
        spans_b, spans_t, spans_e = (torch.tensor(c) for c in zip(*spans))
    last = spans_e - 1
    if reward == "success":
        hit = nxt.get(keys.SUCCESS).reshape(shape)
        r = torch.stack([hit[b, t:e].any() for b, t, e in spans]).float() if spans else torch.zeros(0)
    else:
        rew = nxt.get(keys.REWARD).reshape(shape)
        r = torch.stack([rew[b, t:e].sum() for b, t, e in spans]) if spans else torch.zeros(0)
    done = nxt.get(keys.DONE).reshape(shape)
    # an env that reports only "done" (no "terminated" / "truncated" in its done spec): TorchRL's reading, done is terminal
    given = {k: nxt.get(k, None) for k in (keys.TERMINATED, keys.TRUNCATED)}
    ends = {keys.DONE: done, keys.TERMINATED: done, keys.TRUNCATED: torch.zeros_like(done)}
    ends.update({k: v.reshape(shape) for k, v in given.items() if v is not None})
    flags = {k: v[spans_b, last][:, None] for k, v in ends.items()}
    n = len(spans)
    return TensorDict(
        {
            keys.OBS: obs[spans_b, spans_t],
            keys.ACTION: noise[spans_b, spans_t].reshape(n, -1),
            keys.NEXT: TensorDict({keys.OBS: nxt.get(keys.OBS)[spans_b, last], keys.REWARD: r[:, None].float(), **flags}, [n]),
        },
        batch_size=[n],
    )
