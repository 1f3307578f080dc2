"""DSRL (Wagenmaker et al. 2025): SAC in the frozen base's noise space, from task reward.

The SAC actor picks the noise ``w`` (tanh-bounded to ``[-bound, bound]``,
DSRL's default 1.5) that the frozen base turns into the executed chunk; the
base is never trained. Built from TorchRL's ``SACLoss`` (twin Q, automatic
entropy tuning, soft target updates with ``SoftUpdate``). Rollouts are the
same action-space rollouts every method collects; each executed chunk becomes
one noise-space transition (:func:`~fdtorchrl.data.chunks.chunk_transitions`),
exactly what :func:`~fdtorchrl.envs.noise_space.make_noise_space_env` yields.
Evaluation runs the actor's mode (``ExplorationType.DETERMINISTIC``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded, TensorDictReplayBuffer
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from fdtorchrl import keys
from fdtorchrl.algorithms.base import ALGORITHMS, Adapter, make_adam, vector_only
from fdtorchrl.data.chunks import chunk_transitions
from fdtorchrl.data.storage import make_storage
from fdtorchrl.limits import BATCH, CAPACITY, COUNT, DEPTH, LR, WIDTH, check_lengths, check_ranges
from fdtorchrl.modules.normalizer import Normalizer, mlp
from fdtorchrl.objectives import mean_terms, sum_losses
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import SteeredPolicy


@dataclass
class DSRLConfig:
    """DSRL's settings.

    Attributes:
        bound: noise magnitude bound (tanh-scaled).
        reward: ``"success"`` (sparse task reward, DSRL's default) or ``"dense"``.
        gamma: discount per chunk.
        tau: soft target-update rate.
        lr: Adam learning rate (actor, critics and temperature).
        hidden: actor / critic MLP width.
        depth: actor / critic hidden layers.
        batch_size: transitions per update.
        updates_per_episode: gradient steps after each episode.
        learning_starts: transitions collected before the first update.
        capacity: transitions kept.
    """

    bound: float = 1.5
    reward: str = "success"
    gamma: float = 0.99
    tau: float = 0.005
    lr: float = 3e-4
    hidden: int = 256
    depth: int = 2
    batch_size: int = 256
    updates_per_episode: int = 100
    learning_starts: int = 256
    capacity: int = 100_000

    #: ranges of the settings (:func:`fdtorchrl.limits.check_ranges`)
    LIMITS = {
        "bound": (0, 100.0, "open"),
        "gamma": (0, 1.0),
        "tau": (0, 1.0, "open"),
        "lr": LR,
        "hidden": WIDTH,
        "depth": DEPTH,
        "batch_size": BATCH,
        "updates_per_episode": COUNT,
        "learning_starts": (0, CAPACITY[1]),
        "capacity": CAPACITY,
    }

    def __post_init__(self):
        check_ranges(self)
        check_lengths(self, ("reward",))


class _QNet(nn.Module):
    def __init__(self, obs_norm: Normalizer, obs_dim: int, act_dim: int, hidden: int, depth: int):
        super().__init__()
        self.obs_norm = obs_norm
        self.net = mlp(obs_dim + act_dim, 1, hidden, depth)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.obs_norm(obs), action], -1))


class SACNoise(TensorDictModuleBase):
    """Noise source for :class:`SteeredPolicy`: the SAC actor's action, reshaped to the base's noise."""

    def __init__(self, actor: ProbabilisticActor, noise_shape: tuple[int, int]):
        super().__init__()
        self.actor, self.noise_shape = actor, tuple(noise_shape)
        self.in_keys, self.out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(keys.OBS)
        out = self.actor(TensorDict({keys.OBS: obs}, obs.shape[:-1]))
        td.set(keys.NOISE, out.get(keys.ACTION).reshape(*obs.shape[:-1], *self.noise_shape))
        return td


class DSRL(Adapter):
    trained_part = "noise_source"
    collects = "autonomous"
    reports = ("autonomous", "updates")
    starts_from_base = False  # its untrained tanh-Gaussian actor is not N(0, I): evaluated as its own starting point, as DSRL's code does

    counters = ("num_updates",)

    def __init__(self, config: DSRLConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None):
        self.config, self.base = config, base
        d = base.noise_shape[0] * base.noise_shape[1]
        self.action_spec = Bounded(-config.bound, config.bound, (d,), dtype=torch.float32)

        def norm() -> Normalizer:
            return Normalizer(obs_dim).copy_from(base)

        policy_net = nn.Sequential(norm(), mlp(obs_dim, 2 * d, config.hidden, config.depth), NormalParamExtractor())
        self.actor_net = ProbabilisticActor(
            TensorDictModule(policy_net, in_keys=[keys.OBS], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            spec=self.action_spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": -config.bound, "high": config.bound},
        )
        qvalue = ValueOperator(_QNet(norm(), obs_dim, d, config.hidden, config.depth), in_keys=[keys.OBS, keys.ACTION], out_keys=["state_action_value"])
        self.loss = SACLoss(self.actor_net, qvalue, num_qvalue_nets=2, action_spec=self.action_spec, target_entropy="auto", delay_qvalue=True)
        self.loss.make_value_estimator(gamma=config.gamma)
        self.target_update = SoftUpdate(self.loss, tau=config.tau)
        self.optim_actor = make_adam(self.loss.actor_network_params.flatten_keys().values(), lr=config.lr)
        self.optim_critic = make_adam(self.loss.qvalue_network_params.flatten_keys().values(), lr=config.lr)
        self.optim_alpha = make_adam([self.loss.log_alpha], lr=config.lr)
        self.buffer = TensorDictReplayBuffer(storage=make_storage(config.capacity, None if storage_dir is None else storage_dir / "transitions"), batch_size=config.batch_size)
        self.actor = SteeredPolicy(base, SACNoise(self.actor_net, base.noise_shape))
        self.num_updates = 0

    def observe(self, rollout: TensorDictBase) -> dict[str, float]:
        transitions = chunk_transitions(rollout, reward=self.config.reward)
        if transitions.batch_size[0]:
            self.buffer.extend(transitions)
        return {"autonomous": transitions.batch_size[0]}

    def update(self, episodes: int = 1) -> dict[str, float]:
        if len(self.buffer) < max(self.config.learning_starts, 1) or self.config.updates_per_episode == 0:
            return {"updates": 0}
        rounds = []
        for _ in range(self.config.updates_per_episode * episodes):
            total, terms = sum_losses(self.loss(self.buffer.sample().to(self.device)))  # every loss_* term of SACLoss
            for opt in (self.optim_actor, self.optim_critic, self.optim_alpha):
                opt.zero_grad()
            total.backward()
            for opt in (self.optim_actor, self.optim_critic, self.optim_alpha):
                opt.step()
            self.target_update.step()
            rounds.append(terms)
        self.num_updates += len(rounds)
        return {"updates": len(rounds), **mean_terms(rounds)}

    def stateful(self) -> dict[str, Any]:
        opts = {"optim_actor": self.optim_actor, "optim_critic": self.optim_critic, "optim_alpha": self.optim_alpha}
        return {"loss": self.loss, "buffer": self.buffer, **opts}

    def checkpoints(self) -> dict[str, dict]:
        return {"dsrl_actor": {"state_dict": self.actor_net.state_dict(), "hidden": self.config.hidden, "depth": self.config.depth, "bound": self.config.bound}}


@ALGORITHMS.register("dsrl", config=DSRLConfig)
def build_dsrl(config: DSRLConfig, base: GenerativePolicy, *, obs_dim: int, storage_dir: Path | None = None) -> DSRL:
    if config.reward not in ("success", "dense"):
        raise ValueError(f"reward must be 'success' or 'dense', got {config.reward!r}")
    return DSRL(config, base, obs_dim=vector_only("dsrl", obs_dim, base), storage_dir=storage_dir)
