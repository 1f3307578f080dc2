"""Rollouts into chunks, the two replay buffers, their storage on disk, and the raw corrections."""

from fdtorchrl.data.buffers import DualReplayBuffer
from fdtorchrl.data.chunks import autonomous_chunks, chunk_transitions, correction_chunks, episode_segments
from fdtorchrl.data.corrections import export_corrections, load_corrections
from fdtorchrl.data.storage import make_storage
from fdtorchrl.data.validation import screen_chunks

__all__ = [
    "DualReplayBuffer",
    "autonomous_chunks",
    "chunk_transitions",
    "correction_chunks",
    "episode_segments",
    "export_corrections",
    "load_corrections",
    "make_storage",
    "screen_chunks",
]
