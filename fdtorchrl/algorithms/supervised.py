"""What the supervised baselines share: a chunk buffer, an optimiser over some parameters, a loss."""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.objectives import LossModule

from fdtorchrl.algorithms.base import Adapter, make_adam
from fdtorchrl.data.storage import check_room, make_room, make_storage
from fdtorchrl.limits import BATCH, CAPACITY, COUNT, LR, SEED, check_ranges
from fdtorchrl.objectives import mean_terms, sum_losses


@dataclass
class SupervisedConfig:
    """Settings every supervised baseline shares.

    Attributes:
        lr: Adam learning rate of the trained parameters.
        batch_size: items per update.
        updates_per_episode: optimiser steps after each episode.
        capacity: items the buffer is built for; full, it grows (it holds a person's corrections or
            demonstrations: none is overwritten), up to ``max_capacity``, past which an episode's
            items are refused (:class:`~fdtorchrl.data.storage.BufferFull`) before anything is written.
        seed: seeds the deployed N(0, I) draws.
    """

    lr: float = 1e-3
    batch_size: int = 256
    updates_per_episode: int = 100
    capacity: int = 20_000
    max_capacity: int = 1_000_000
    seed: int = 0

    #: ranges of the settings, merged with a subclass's own ``LIMITS`` (:func:`fdtorchrl.limits.check_ranges`)
    LIMITS = {"lr": LR, "batch_size": BATCH, "updates_per_episode": COUNT, "capacity": CAPACITY, "max_capacity": CAPACITY, "seed": SEED}

    def __post_init__(self):
        check_ranges(self)


@dataclass
class CorrectionConfig(SupervisedConfig):
    """Attributes: chunk_stride: one correction chunk every this many steps of a takeover."""

    chunk_stride: int = 1

    LIMITS = {"chunk_stride": (1, 10**4)}


class SupervisedAdapter(Adapter):
    """Stores chunks from each rollout and regresses on them for ``updates_per_episode`` steps.

    Subclasses set :attr:`actor` (whose ``noise_source`` draws N(0, I)) and :attr:`loss` (a TorchRL
    ``LossModule`` whose ``loss_*`` terms on a sampled batch are summed, trained and logged:
    :mod:`fdtorchrl.objectives.supervised`), pass the trained parameters, define :meth:`chunks`
    (what a rollout contributes), and add the trained module to :meth:`stateful`. With
    ``storage_dir`` the buffer lives on disk.
    """

    counters = ("num_updates",)
    reports = ("intervened_episodes", "intervened_steps", "corrections", "updates")
    loss: LossModule

    def __init__(self, params: list[torch.nn.Parameter], config: SupervisedConfig, storage_dir: Path | None = None):
        c = config
        if c.lr <= 0 or c.batch_size < 1 or c.updates_per_episode < 0 or not 1 <= c.capacity <= c.max_capacity:
            raise ValueError(
                f"need lr > 0, batch_size >= 1, updates_per_episode >= 0, 1 <= capacity <= max_capacity; got {c.lr}, {c.batch_size}, {c.updates_per_episode}, {c.capacity}, {c.max_capacity}"
            )
        self.optimizer = make_adam(list(params), lr=c.lr)
        self.buffer = TensorDictReplayBuffer(storage=make_storage(c.capacity, None if storage_dir is None else storage_dir / "chunks", grow=True), batch_size=c.batch_size)
        self.updates_per_episode, self.max_capacity = c.updates_per_episode, c.max_capacity
        self.num_updates = 0

    def stateful(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer, "buffer": self.buffer, "noise": self.actor.noise_source.generator}

    @abstractmethod
    def chunks(self, rollout: TensorDictBase) -> TensorDictBase:
        """The ``[N]`` training items one rollout contributes."""

    def observe(self, rollout: TensorDictBase) -> dict[str, float]:
        items = self.chunks(rollout)
        if items.batch_size[0]:
            make_room([self.buffer], items.batch_size[0], limit=self.max_capacity, what="chunk")
            self.buffer.extend(items)
        return {"corrections": items.batch_size[0], "kept": items.batch_size[0]}

    def check_room(self, rows: int) -> None:
        check_room([self.buffer], rows, limit=self.max_capacity, what="chunk")

    def update(self, episodes: int = 1) -> dict[str, float]:
        if len(self.buffer) == 0 or self.updates_per_episode == 0:
            return {"updates": 0}
        rounds = []
        for _ in range(self.updates_per_episode * episodes):
            total, terms = sum_losses(self.loss(self.buffer.sample().to(self.device)))
            self.optimizer.zero_grad()
            total.backward()
            self.optimizer.step()
            rounds.append(terms)
        self.num_updates += len(rounds)
        return {"updates": len(rounds), **mean_terms(rounds)}
