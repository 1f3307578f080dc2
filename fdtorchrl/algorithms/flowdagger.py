"""FlowDAgger (paper §4.3): invert corrections, regress a noise policy, steer the frozen base."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs.transforms import ExcludeTransform
from torchrl.objectives import SoftUpdate

from fdtorchrl import keys
from fdtorchrl.algorithms.base import ALGORITHMS, Adapter, make_adam
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.data.buffers import DualReplayBuffer
from fdtorchrl.data.chunks import autonomous_chunks, correction_chunks
from fdtorchrl.data.storage import check_room, make_room, make_storage
from fdtorchrl.data.validation import screen_chunks
from fdtorchrl.inversion.transform import ActionInversion
from fdtorchrl.limits import BATCH, CAPACITY, COUNT, DEPTH, LR, SEED, WIDTH, check_lengths, check_ranges, cut
from fdtorchrl.modules.noise_policy import ENCODERS, ConditioningGate, DensityGate, GatedNoise, StandardNormalNoise, SwitchedNoise, gate_state, make_noise_policy
from fdtorchrl.objectives import LOSSES, check_loss_name, mean_terms, sum_losses
from fdtorchrl.observations import describe, spec_to_plain, stored
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import SteeredPolicy

log = logging.getLogger(__name__)


@dataclass
class FlowDAggerConfig:
    """FlowDAgger's settings.

    Attributes:
        inverter: inverter name (see ``fdtorchrl.inversion.solvers.INVERTERS``); ``None`` (the default):
            the base family's ``default_inverter`` (``"fixed_point"`` for flow matching, ``"newton_typical"``
            for DDIM, ``"joint"`` for world-action models).
        inverter_kwargs: keyword arguments of the inverter (``{}``: its defaults, e.g.
            ``num_iters=5`` for ``fixed_point``); ``--algo.inverter_kwargs.tol 1e-5`` on the command line.
        max_recon_error: inverted chunks with a larger action MSE are dropped (counted).
        max_noise_sq_norm: inverted chunks with a larger ``||w*||^2 / d`` are dropped (counted):
            corrections the base reaches only from atypical noise (``None``, the default: none is
            dropped for it). On tasks a bound of 3 was not chosen on, keeping every target learned faster (``benchmarks/results/method_comparison_generalist.md``,
            ``method_comparison.md``'s ``flowdagger_nofilter``), and DDIM's ``newton_typical``
            inverter keeps its own bound of 3 (the best typical target, every chunk kept).
        project_noise_sq_norm: targets with a larger ``||w*||^2 / d`` are scaled back onto that
            sphere before the filters (``None``: no projection).
        action_bound: an extra, tighter screen: correction chunks with an action outside
            ``[-action_bound, action_bound]`` are dropped too (``None``, the default: none). Every
            chunk with an action outside the env's action bounds (:attr:`Adapter.bounds`, from its
            action spec) or a NaN / inf is dropped before anything is stored, and counted, whatever this is.
        chunk_stride: one correction chunk every this many steps of a takeover.
        successful_only: the autonomous buffer takes chunks of successful episodes only.
        batch_size: samples per update, half from each buffer.
        updates_per_episode: optimiser steps after each adaptation episode.
        loss: the noise-policy loss, a name in ``fdtorchrl.objectives.LOSSES`` (``"flowdagger"``:
            :class:`~fdtorchrl.objectives.FlowDAggerLoss`; add one with ``register_loss``). Every
            ``loss_*`` term it returns is summed, trained and logged.
        lr: Adam learning rate of the loss's parameters (the noise policy's).
        ema_decay: the deployed noise policy is an exponential moving average of the trained
            one's weights with this decay per optimiser step, kept as the loss's target parameters
            and updated by TorchRL's ``SoftUpdate(loss, eps=ema_decay)`` (0 deploys the trained weights).
        hidden: noise-policy MLP width.
        depth: noise-policy hidden layers.
        head: the noise policy's output, ``"full"`` (regress the whole noise) or ``"pca"``
            (regress ``pca_k`` coefficients of a PCA basis of inverted targets; paper appendix A.3,
            the default there for world-action models).
        pca_k: basis size of the ``"pca"`` head (at most the noise's dimension: larger values are clamped to it).
        pca_warmup: inverted targets to collect before the basis is fit; no update runs before.
        capacity: items each replay buffer is built for. The raw corrections and their inverted
            targets never overwrite one: full, they grow (twice the size, see
            :func:`~fdtorchrl.data.storage.make_room`); the autonomous buffer keeps the last ``capacity``.
        max_capacity: the most raw corrections kept; a batch that would pass it is refused whole
            (:class:`~fdtorchrl.data.storage.BufferFull`) before anything is written.
        seed: seeds the N(0, I) draws used before the noise policy has been trained.
        steer_gate: where the trained noise policy steers (prior-preserving steering):
            ``"auto"`` (the default: ``"density"`` for a task-conditioned generalist base, which an
            :class:`~fdtorchrl.experiment.ExperimentConfig` with ``base.tasks`` names, ``"always"``
            for any other; :func:`steer_gate_for`), ``"always"`` (everywhere it is deployed, the
            paper's method, ungated), ``"task"``
            (:class:`~fdtorchrl.modules.noise_policy.ConditioningGate`: only where the observation's
            last ``gate_cond_dim`` entries, its task conditioning, equal a correction's) or
            ``"density"`` (:class:`~fdtorchrl.modules.noise_policy.DensityGate`: within
            ``gate_radius`` of a correction's state, blending to N(0, I) by twice that). Where the
            gate is closed the noise is exactly the N(0, I) draw. The gates are refit from the
            stored corrections, not synced as weights: use them with the ``"direct"`` backend.
        gate_cond_dim: size of the task conditioning at the end of the observation (``"task"`` gate).
        gate_radius: the density gate's fully-open radius, in RMS standard deviations of the base's
            observation statistics.
        encoder: what the noise policy reads (:data:`~fdtorchrl.modules.noise_policy.ENCODERS`):
            ``"base_features"`` (the base's own features of the observation, computed once per decision
            and shared with the sampler; stored with each chunk, so training never runs the base's
            encoder), ``"own_conv"`` (a small conv of its own on the cameras, trained with the noise
            regression) or ``"state_mlp"`` (an MLP on a vector observation, the paper's setup).
            ``"auto"`` (the default): ``"state_mlp"`` for a vector observation, ``"base_features"`` for a dict.
    """

    inverter: str | None = None
    inverter_kwargs: dict[str, Any] = field(default_factory=dict)
    max_recon_error: float | None = 1e-2
    max_noise_sq_norm: float | None = None
    project_noise_sq_norm: float | None = None
    action_bound: float | None = None
    chunk_stride: int = 1
    successful_only: bool = True
    batch_size: int = 256
    updates_per_episode: int = 100
    loss: str = "flowdagger"
    lr: float = 1e-3
    ema_decay: float = 0.0
    hidden: int = 256
    depth: int = 2
    head: str = "full"
    pca_k: int = 64
    pca_warmup: int = 256
    capacity: int = 20_000
    max_capacity: int = 1_000_000
    seed: int = 0
    steer_gate: str = "auto"
    gate_cond_dim: int = 0
    gate_radius: float = 0.5
    encoder: str = "auto"

    #: ranges of the numeric settings (:func:`fdtorchrl.limits.check_ranges`)
    LIMITS = {
        "max_recon_error": (0, 1e6),
        "max_noise_sq_norm": (0, 1e6),
        "project_noise_sq_norm": (0, 1e6, "open"),
        "action_bound": (0, 1e6, "open"),
        "chunk_stride": (1, 10**4),
        "batch_size": BATCH,
        "updates_per_episode": COUNT,
        "lr": LR,
        "ema_decay": (0, 1.0),
        "hidden": WIDTH,
        "depth": DEPTH,
        "pca_k": (1, WIDTH[1]),
        "pca_warmup": (2, CAPACITY[1]),
        "capacity": CAPACITY,
        "max_capacity": CAPACITY,
        "seed": SEED,
        "gate_cond_dim": (0, 4096),
        "gate_radius": (0, 1e6, "open"),
    }

    def __post_init__(self):
        check_ranges(self)
        check_lengths(self, ("inverter", "loss", "head", "steer_gate", "encoder"))
        if self.encoder not in ("auto", *ENCODERS):
            raise ValueError(f"encoder must be 'auto' or one of {list(ENCODERS)}, got {cut(self.encoder)}")
        if self.head not in ("full", "pca"):
            raise ValueError(f"head must be 'full' or 'pca', got {self.head!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        check_loss_name(self.loss)
        if self.steer_gate not in STEER_GATES:
            raise ValueError(f"steer_gate must be one of {list(STEER_GATES)}, got {cut(self.steer_gate)}")
        if self.steer_gate == "task" and self.gate_cond_dim < 1:
            raise ValueError(f"steer_gate='task' needs gate_cond_dim >= 1 (the task conditioning's size), got {self.gate_cond_dim}")
        if self.capacity < 1 or self.max_capacity < self.capacity:
            raise ValueError(f"need 1 <= capacity <= max_capacity, got capacity={self.capacity}, max_capacity={self.max_capacity}")


class FlowDAgger(Adapter):
    """The adapter built by ``build("flowdagger", base, ...)``.

    Attributes:
        noise_policy: the only trained module.
        corrections: every accepted correction as raw data (observation, the policy's proposed
            actions, the expert chunk, episode, step, timestamp), independent of its inverted
            target: :meth:`reinvert` recomputes the targets from it.
        buffers: :class:`DualReplayBuffer` with :class:`ActionInversion` on its intervention write path.
        loss: the configured loss (``LOSSES[config.loss]``, a TorchRL ``LossModule``).
        target_update: ``SoftUpdate`` of the loss's target parameters (``None`` when ``ema_decay`` is 0).
        deployed: the noise policy to deploy: the trained one, or with ``ema_decay`` a module whose
            weights are the loss's target parameters (the moving average).
    """

    trained_part = "noise_source"
    reports = ("intervened_episodes", "intervened_steps", "kept", "dropped", "off_support", "autonomous", "updates")
    counters = ("num_updates", "num_rejected", "_episodes", "inversion.num_kept", "inversion.num_dropped", "inversion.num_unconverged")

    def __init__(self, config: FlowDAggerConfig, base: GenerativePolicy, *, obs_dim: int | None, storage_dir: Path | None = None):
        self.config = config
        self.base = base
        self.obs_spec = base.observation_spec if obs_dim is None else None  # a dict observation: the base says what it reads
        self.encoder = resolve_encoder(config, obs_dim, self.obs_spec)
        base.check_deterministic(obs_dim)  # before any correction is collected, not at the first inversion
        inverter = base.default_inverter if config.inverter is None else config.inverter
        if inverter != base.default_inverter:
            log.warning("inverting a %s base with %r; its family's inverter is %r (--algo.inverter %s)", base.family, inverter, base.default_inverter, base.default_inverter)
        self.inversion = ActionInversion(
            base,
            inverter=inverter,
            max_recon_error=config.max_recon_error,
            max_noise_sq_norm=config.max_noise_sq_norm,
            project_noise_sq_norm=config.project_noise_sq_norm,
            features=self.encoder == "base_features",
            **config.inverter_kwargs,
        )
        self.obs_dim = obs_dim
        self.corrections = TensorDictReplayBuffer(storage=make_storage(config.capacity, None if storage_dir is None else storage_dir / "corrections", grow=True))
        self.buffers = DualReplayBuffer(self.inversion, batch_size=config.batch_size, capacity=config.capacity, max_capacity=config.max_capacity, directory=storage_dir)
        if self.encoder == "base_features":  # the targets are trained on the base's features: the images stay in `corrections` alone
            # the write path (invert=True) runs the chain last to first, calling each transform's forward: first in
            # the chain, the exclusion runs after the inversion, which reads the observation
            self.buffers.interventions.insert_transform(0, ExcludeTransform(keys.OBS), invert=True)
        head = {"head": "pca", "k": min(config.pca_k, base.noise_shape[0] * base.noise_shape[1])} if config.head == "pca" else {}
        reads = base.feature_dim if self.encoder == "base_features" else obs_dim
        self.noise_policy = make_noise_policy(reads, base.noise_shape, hidden=config.hidden, depth=config.depth, encoder=self.encoder, obs_spec=self.obs_spec, **head)
        if self.encoder == "state_mlp":
            self.noise_policy.module.obs_norm.copy_from(base)
        self.loss = LOSSES[config.loss](self.noise_policy, delay_noise_policy=config.ema_decay > 0)
        if self.encoder == "base_features":
            self.loss.set_keys(observation=keys.BASE_FEATURES)
        self.target_update = SoftUpdate(self.loss, eps=config.ema_decay) if config.ema_decay > 0 else None
        self.deployed = self.loss.target_policy() if config.ema_decay > 0 else self.noise_policy
        self.optimizer = make_adam(self.loss.parameters(), lr=config.lr)
        self.gaussian = StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(config.seed))
        self.gate = make_gate(config, self.noise_policy.module.obs_norm)
        steered = self.deployed if self.gate is None else GatedNoise(self.gaussian, self.deployed, self.gate)
        self.steering = SwitchedNoise(self.gaussian, steered)  # N(0, I) until the first update
        self.actor = SteeredPolicy(base, self.steering)
        self.num_updates = 0
        self.num_rejected = 0  # correction chunks dropped at the boundary (NaN / inf / out of bounds)
        self._episodes = 0

    def observe(self, rollout: TensorDictBase) -> dict[str, float]:
        corrections = correction_chunks(rollout, self.base.action_shape[0], stride=self.config.chunk_stride, episode_offset=self._episodes)
        self._episodes += rollout.batch_size[0]
        out = self.observe_corrections(corrections)
        out["autonomous"] = self.buffers.extend_autonomous(self._with_features(autonomous_chunks(rollout, successful_only=self.config.successful_only)))
        return out

    @torch.no_grad()
    def _with_features(self, chunks: TensorDictBase, block: int = 256) -> TensorDictBase:
        """``chunks`` as the autonomous buffer keeps them: for the ``"base_features"`` encoder, the base's features of
        their observations instead of the observations (images are not stored twice), else as they are."""
        if self.encoder != "base_features" or chunks.batch_size[0] == 0:
            return chunks
        obs = stored(chunks.get(keys.OBS))
        parts = [self.base.features(self.base.encode(obs[i : i + block].to(self.base.device))).float().cpu() for i in range(0, chunks.batch_size[0], block)]
        chunks.set(keys.BASE_FEATURES, torch.cat(parts))
        return chunks.exclude(keys.OBS)  # what the noise policy trains on; the observation itself is not read again

    def observe_corrections(self, corrections: TensorDictBase) -> dict[str, float]:
        """Record, invert and store correction chunks (``"observation"``, ``"expert_chunk"``, ...).

        The whole batch is checked first (:func:`~fdtorchrl.data.validation.screen_chunks`): a
        malformed one (a field of the wrong shape or dtype) raises before any buffer is touched;
        float64 fields are converted and every field is detached; rows with bad values (NaN / inf,
        after conversion, or out of bounds) are dropped (``"rejected"``); inverted chunks the
        filters refuse are ``"dropped"``. Both buffers store the same raw fields (:func:`raw_record`).
        Neither overwrites a row: full, they grow; a batch that would take the raw corrections past
        ``max_capacity`` raises :class:`~fdtorchrl.data.storage.BufferFull` before anything is written.
        """
        if not isinstance(corrections, TensorDictBase):
            raise TypeError(f"corrections should be a TensorDict of correction chunks, got {type(corrections).__name__}")
        n = corrections.batch_size[0] if corrections.batch_dims else 0
        corrections, rejected = screen_chunks(corrections, self.base.action_shape, bounds=self.screen_bounds(), obs_dim=self.obs_dim, obs_spec=self.obs_spec)
        self.num_rejected += rejected
        if corrections.batch_size[0] == 0:
            return {"corrections": n, "rejected": rejected, "kept": 0, "dropped": 0, "off_support": 0}
        raw = raw_record(corrections)
        make_room([self.corrections, self.buffers.interventions], raw.batch_size[0], limit=self.config.max_capacity, what="raw corrections")
        self.corrections.extend(raw.clone())  # extend writes an "index" entry into what it is given
        self._fit_gate()
        dropped_before, off_before = self.inversion.num_dropped, self.inversion.num_off_support
        kept = self.buffers.extend_interventions(raw)
        return {"corrections": n, "rejected": rejected, "kept": kept, "dropped": self.inversion.num_dropped - dropped_before, "off_support": self.inversion.num_off_support - off_before}

    def screen_bounds(self) -> ActionBounds | None:
        """What a correction's actions must lie in: the env's bounds (:attr:`bounds`), within ``config.action_bound`` when set."""
        limit = self.config.action_bound
        if limit is None:
            return self.bounds
        return (self.bounds if self.bounds is not None else ActionBounds.unbounded(self.base.action_shape[1])).narrowed(limit)

    def check_room(self, rows: int) -> None:
        check_room([self.corrections, self.buffers.interventions], rows, limit=self.config.max_capacity, what="raw corrections")

    def reinvert(self) -> dict[str, int]:
        """Recompute every intervention target from :attr:`corrections` with the current inversion.

        For a new base, inverter or filter: build the adapter with the new settings, load
        the session's state, call this. Returns the numbers kept and dropped.
        """
        self.buffers.interventions.empty()
        self.inversion.num_kept = self.inversion.num_dropped = self.inversion.num_unconverged = 0
        raw = self.corrections[:] if len(self.corrections) else None
        make_room([self.buffers.interventions], len(self.corrections), limit=self.config.max_capacity, what="inverted corrections")
        kept = self.buffers.extend_interventions(raw.clone()) if raw is not None else 0
        return {"kept": kept, "dropped": self.inversion.num_dropped}

    def stateful(self) -> dict[str, Any]:
        objects = {"noise_policy": self.noise_policy, "optimizer": self.optimizer, "gaussian": self.gaussian.generator, "corrections": self.corrections, "buffers": self.buffers}
        if self.deployed is not self.noise_policy:
            objects["deployed"] = self.deployed
        return objects

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.steering.use_policy.fill_(self.num_updates > 0)
        self._fit_gate()

    def _fit_gate(self) -> None:
        """Refit the steering gate (if any) to the observations of every stored correction."""
        if self.gate is not None and len(self.corrections):
            self.gate.fit(self.corrections[:].get(keys.OBS))

    def update(self, episodes: int = 1) -> dict[str, float]:
        if len(self.buffers) == 0 or self.config.updates_per_episode == 0:
            return {"updates": 0}
        if self.config.head == "pca" and not self._fit_basis():
            return {"updates": 0}
        if self.encoder != "state_mlp" and self.num_updates == 0:
            self._fit_input_norm()
        rounds = []
        self.noise_policy.train()
        for batch in self.buffers.batches(self.config.updates_per_episode * episodes):  # one read per block of batches: nothing is stored in between
            total, terms = sum_losses(self.loss(batch.to(self.device)))
            self.optimizer.zero_grad()
            total.backward()
            self.optimizer.step()
            if self.target_update is not None:
                self.target_update.step()  # the deployed module's weights are the target parameters
            rounds.append(terms)
        self.noise_policy.eval()
        self.num_updates += len(rounds)
        self.steering.use_policy.fill_(True)  # deterministic pi_w(s) from the first update on
        return {"updates": len(rounds), **mean_terms(rounds)}

    def _fit_input_norm(self) -> None:
        """Set the noise policy's normaliser from what it reads, as stored before its first update.

        A vector observation is normalised with the base's own statistics (``state_mlp``). The base's
        features (``base_features``) have none, and their scale is the base's business (a pixel base's
        conditioning has per-entry spreads of about 0.1-0.5 around offsets of the same size); nor has the
        proprioception beside ``own_conv``'s cameras (``"state"``, in the robot's units). Fit once, on every
        stored row of both buffers, with a floor of a tenth of the median spread; the statistics are part of
        the noise policy's state, so a resumed run keeps them.
        """
        if self.encoder == "own_conv" and not self.noise_policy.module.has_state:  # pyright: ignore[reportAttributeAccessIssue, reportFunctionMemberAccess]  (a ConvNoisePolicyNet)
            return
        key = keys.BASE_FEATURES if self.encoder == "base_features" else (keys.OBS, keys.STATE)
        parts = [buffer[: len(buffer)].get(key) for buffer in (self.buffers.interventions, self.buffers.autonomous) if len(buffer)]
        if parts:
            norm = self.noise_policy.module.obs_norm  # pyright: ignore[reportAttributeAccessIssue, reportFunctionMemberAccess]  (a NoisePolicyNet: TensorDictModule.module is typed as any callable)
            norm.fit(torch.cat(parts))
            norm.std.clamp_(min=0.1 * float(norm.std.median()))  # an entry that barely moved is not amplified past 10x a typical one
            if self.deployed is not self.noise_policy:  # an EMA target: its normaliser is the same from the start
                self.deployed.module.obs_norm.load_state_dict(norm.state_dict())  # pyright: ignore[reportAttributeAccessIssue, reportFunctionMemberAccess]

    def _fit_basis(self) -> bool:
        """Fit the PCA head's basis once ``pca_warmup`` inverted targets are stored; True once it is fit."""
        net = self.noise_policy.module
        if bool(net.fitted):
            return True
        n = len(self.buffers.interventions)
        if n < self.config.pca_warmup:
            return False
        net.fit_basis(self.buffers.interventions[:n].get(keys.NOISE_TARGET))
        if self.deployed is not self.noise_policy:
            self.deployed.module.load_state_dict(net.state_dict())
        return True

    def checkpoints(self) -> dict[str, dict]:
        net = self.deployed.module
        head = {"head": "pca", "k": net.k} if self.config.head == "pca" else {"head": "full"}
        reads = {"encoder": self.encoder, **({"obs_spec": spec_to_plain(self.obs_spec)} if self.encoder == "own_conv" else {})}
        return {
            "noise_policy": {
                **reads,
                "state_dict": net.state_dict(),
                "obs_dim": self.base.feature_dim if self.encoder == "base_features" else net.obs_norm.mean.numel(),  # pyright: ignore[reportAttributeAccessIssue, reportFunctionMemberAccess]  (a NoisePolicyNet: TensorDictModule.module is typed as any callable)
                "noise_shape": list(net.noise_shape),
                "hidden": self.config.hidden,
                "depth": self.config.depth,
                "base_fingerprint": self.base.fingerprint(),
                **head,
                "updates": self.num_updates,  # 0: the run steered with N(0, I) throughout, and load_run deploys that
                **({} if self.gate is None else {"gate": gate_state(self.gate)}),  # load_run deploys it as evaluated
            }
        }


#: the names ``FlowDAggerConfig.steer_gate`` takes
STEER_GATES = ("auto", "always", "task", "density")


def steer_gate_for(steer_gate: str, *, conditioned: bool) -> str:
    """The gate ``steer_gate`` names for a base that is (``conditioned``) or is not task-conditioned.

    ``"auto"`` resolves to ``"density"`` for a task-conditioned (generalist) base, whose other tasks
    the noise policy would otherwise steer away from (``prior_preservation.md``: held-out change
    -0.87 ungated, +0.00 with the density gate, the same in-distribution gain), and to ``"always"``
    for a single-task base, where there is no prior to keep. Any other name is returned as is.

    Examples:
        >>> steer_gate_for("auto", conditioned=True), steer_gate_for("auto", conditioned=False)
        ('density', 'always')
        >>> steer_gate_for("always", conditioned=True)
        'always'
    """
    if steer_gate != "auto":
        return steer_gate
    return "density" if conditioned else "always"


def resolve_encoder(config: FlowDAggerConfig, obs_dim: int | None, obs_spec) -> str:
    """The noise policy's encoder for an observation of size ``obs_dim`` (``None``: the dict ``obs_spec``); one-line errors for a misfit."""
    encoder = config.encoder if config.encoder != "auto" else ("state_mlp" if obs_dim is not None else "base_features")
    if obs_dim is None and encoder == "state_mlp":
        raise ValueError(f"encoder 'state_mlp' reads a vector observation, but this one is a dict {describe(obs_spec)}: use 'base_features' or 'own_conv' (--algo.encoder)")
    if obs_dim is not None and encoder == "own_conv":
        raise ValueError(f"encoder 'own_conv' reads camera images, but this observation is a vector of {obs_dim}: use 'state_mlp' or 'base_features' (--algo.encoder)")
    if obs_dim is None and config.steer_gate not in ("auto", "always"):
        raise ValueError(f"steer_gate {config.steer_gate!r} measures vector observations; this one is a dict {describe(obs_spec)}: use steer_gate 'always'")
    return encoder


def make_gate(config: FlowDAggerConfig, obs_norm: torch.nn.Module) -> torch.nn.Module | None:
    """The steering gate ``config.steer_gate`` names (``None`` for ``"always"``, and for ``"auto"``,
    which reaches an adapter unresolved only where no :class:`~fdtorchrl.experiment.ExperimentConfig`
    said the base is conditioned)."""
    if config.steer_gate == "task":
        return ConditioningGate(config.gate_cond_dim)
    if config.steer_gate == "density":
        return DensityGate(obs_norm, radius=config.gate_radius)
    return None


def raw_record(corrections: TensorDictBase) -> TensorDictBase:
    """The raw fields of correction chunks, detached, float32, missing ones filled (proposed: NaN, episode / step: -1, timestamp: now)."""
    n = corrections.batch_size[0]
    chunks = corrections.get(keys.EXPERT_CHUNK).detach().float()

    def field(key, default, dtype):
        value = corrections.get(key, None)
        return default if value is None else value.detach().to(dtype)

    return TensorDict(
        {
            keys.OBS: stored(corrections.get(keys.OBS)),
            keys.EXPERT_CHUNK: chunks,
            keys.PROPOSED_ACTION: field(keys.PROPOSED_ACTION, torch.full_like(chunks, float("nan")), torch.float32),
            keys.EPISODE: field(keys.EPISODE, torch.full((n,), -1, dtype=torch.long), torch.long),
            keys.STEP: field(keys.STEP, torch.full((n,), -1, dtype=torch.long), torch.long),
            keys.TIMESTAMP: field(keys.TIMESTAMP, torch.full((n,), time.time(), dtype=torch.float64), torch.float64),
        },
        batch_size=[n],
    )


@ALGORITHMS.register("flowdagger", config=FlowDAggerConfig)
def build_flowdagger(config: FlowDAggerConfig, base: GenerativePolicy, *, obs_dim: int | None, storage_dir: Path | None = None) -> FlowDAgger:
    return FlowDAgger(config, base, obs_dim=obs_dim, storage_dir=storage_dir)
