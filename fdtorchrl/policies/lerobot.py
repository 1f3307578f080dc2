"""LeRobot policies as fdtorchrl bases: π0, π0.5, SmolVLA (flow matching) and the diffusion policy (DDIM).

The way in is a checkpoint directory, ``from_pretrained(path)`` (what LeRobot's
``save_pretrained`` writes: config, safetensors weights, and the pre/post-processor
pipelines holding the normalisation statistics); hubs are not needed. Needs the
``[lerobot]`` extra (Python >= 3.12).

What is converted (LeRobot -> the :class:`~fdtorchrl.policies.base.GenerativePolicy` contract):

* **Observation.** The adapter acts on a flat vector: the policy's input features in
  ``config.input_features`` order (state, environment state, images flattened C x H x W in
  [0, 1]), and with ``n_obs_steps > 1`` that many frames of them, oldest first (the
  history LeRobot's observation queues would hold; e.g. TorchRL's ``CatFrames``).
  Language tokens of a fixed instruction are given once (``language_tokens``), or the
  instruction (``task``) when the preprocessor tokenises it. LeRobot's preprocessor
  (normalisation) and postprocessor (unnormalisation) run inside the adapter, so the base
  acts on raw observations and returns raw actions; the sampler state lives in the
  normalised space, where inversion happens.
* **Prefix once.** :meth:`encode` runs LeRobot's own input handling and prefix: the VLM's
  KV cache for a VLA (captured at the first ``denoise_step`` call of LeRobot's own
  ``predict_action_chunk``, which then stops), the global conditioning for the diffusion
  policy. Every :meth:`velocity` call of sampling and inversion reuses it;
  :attr:`prefix_passes` counts the encodes.
* **Flow matching (π0, π0.5, SmolVLA).** LeRobot integrates from ``t = 1`` (noise) to
  ``t = 0`` with ``x += dt v``, ``dt = -1/N``; fdtorchrl's time is ``s = 1 - t``, so
  ``velocity(x, s) = -denoise_step(x, 1 - s)`` and the default Euler steps ``(1, 1/N)``
  reproduce LeRobot's loop. The noise and the sampler state are the model's padded
  ``(chunk_size, max_action_dim)``; :meth:`decode` slices the env's action dims (and
  unnormalises). Which noise dims steer: see :meth:`LeRobotFlowPolicy.noise_mask`.
* **Diffusion policy.** DDIM only (DDPM draws fresh noise each step: refused). One DDIM
  step (eta = 0, epsilon prediction) is ``x' = s x + g eps(x, T)`` with
  ``s = sqrt(ab_prev / ab_T)``, ``g = sqrt(1 - ab_prev) - s sqrt(1 - ab_T)`` from the
  policy's own scheduler (timesteps, ``alphas_cumprod``, ``final_alpha_cumprod``). LeRobot's
  default ``clip_sample=True`` clamps the predicted clean chunk each step, which no
  inverter can undo: the adapter refuses it unless ``clip_sample="off"`` is passed, and
  then samples without clipping (the chunks change; measure the policy's SR both ways).
  The noise is the whole ``horizon``; only LeRobot's executed window
  ``[n_obs_steps - 1, n_obs_steps - 1 + n_action_steps)`` is the action chunk.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import torch
from tensordict import TensorDict

from fdtorchrl.policies.base import GenerativePolicy

STATE, ENV_STATE, LANG_TOKENS, LANG_MASK = "observation.state", "observation.environment_state", "observation.language.tokens", "observation.language.attention_mask"


class _Prefix(Exception):
    """Raised by the capture hook to stop LeRobot's sampler once the prefix is computed."""

    def __init__(self, kwargs: dict):
        super().__init__("prefix captured")
        self.kwargs = kwargs


@contextmanager
def _capture(module: torch.nn.Module, method: str):
    """Replace ``module.method`` by a hook that raises :class:`_Prefix` with its keyword arguments."""

    def hook(*args, **kwargs):
        raise _Prefix(kwargs)  # LeRobot passes the prefix by keyword (the diffusion batch size positionally)

    with mock.patch.object(module, method, hook):
        yield


class LeRobotPolicy(GenerativePolicy):
    """What the LeRobot adapters share: the flat observation layout, the processors, the prefix counter.

    Args:
        policy: a LeRobot ``PreTrainedPolicy`` (built from a config or ``from_pretrained``).

    Keyword Args:
        preprocessor: LeRobot's policy preprocessor pipeline (normalisation); ``None``: inputs pass unchanged.
        postprocessor: LeRobot's postprocessor pipeline (unnormalisation); ``None``: outputs pass unchanged.
        language_tokens: ``[L]`` token ids of the instruction, for policies that read language.
        language_mask: ``[L]`` attention mask of ``language_tokens`` (default: all ones).
        task: the instruction, for a preprocessor that tokenises it.
    """

    family = "lerobot"

    def __init__(self, policy, *, preprocessor=None, postprocessor=None, language_tokens: torch.Tensor | None = None, language_mask: torch.Tensor | None = None, task: str | None = None):
        super().__init__()
        self.policy = policy
        self.preprocessor, self.postprocessor, self.task = preprocessor, postprocessor, task
        cfg = policy.config
        self.layout = [(key, tuple(f.shape)) for key, f in cfg.input_features.items()]
        self.frame_dim = sum(math.prod(shape) for _, shape in self.layout)
        self.n_obs_steps = int(getattr(cfg, "n_obs_steps", 1))
        self.action_dim = int(cfg.output_features["action"].shape[0])
        if language_tokens is not None:
            tokens = torch.as_tensor(language_tokens, dtype=torch.long).reshape(-1)
            mask = torch.ones_like(tokens, dtype=torch.bool) if language_mask is None else torch.as_tensor(language_mask, dtype=torch.bool).reshape(-1)
            if mask.shape != tokens.shape:
                raise ValueError(f"language_mask has shape {tuple(mask.shape)}, expected {tuple(tokens.shape)} (one per token)")
            self.register_buffer("language_tokens", tokens)
            self.register_buffer("language_mask", mask)
        else:
            self.language_tokens = self.language_mask = None
        self.prefix_passes = 0

    @property
    def obs_dim(self) -> int:
        """Size of the flat observation: ``n_obs_steps`` frames of the input features."""
        return self.n_obs_steps * self.frame_dim

    def lerobot_batch(self, obs: torch.Tensor) -> dict:
        """LeRobot's (preprocessed) batch for flat observations ``[B, obs_dim]``."""
        if obs.ndim != 2 or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation has shape {tuple(obs.shape)}, expected [B, {self.obs_dim}] ({self.n_obs_steps} frame(s) of {self.frame_dim}: "
                + ", ".join(f"{k} {list(s)}" for k, s in self.layout) + ")"
            )
        n = obs.shape[0]
        frames = obs.float().reshape(n, self.n_obs_steps, self.frame_dim)
        batch, start = {}, 0
        for key, shape in self.layout:
            size = math.prod(shape)
            x = frames[..., start : start + size].reshape(n, self.n_obs_steps, *shape)
            batch[key] = x if self.n_obs_steps > 1 else x[:, 0]
            start += size
        if self.language_tokens is not None:
            batch[LANG_TOKENS] = self.language_tokens.expand(n, -1)
            batch[LANG_MASK] = self.language_mask.expand(n, -1)
        if self.task is not None:
            batch["task"] = [self.task] * n
        return self.preprocessor(batch) if self.preprocessor is not None else batch

    def normalize_actions(self, chunks: torch.Tensor) -> torch.Tensor:
        """Raw env actions ``[N, H, A]`` in the model's normalised action space (the preprocessor's normaliser steps)."""
        from lerobot.processor import NormalizerProcessorStep, TransitionKey
        from lerobot.processor.converters import create_transition

        if self.preprocessor is None:
            return chunks
        transition = create_transition(observation={}, action=chunks.float())
        for step in self.preprocessor.steps:
            if isinstance(step, NormalizerProcessorStep):
                transition = step(transition)
        return transition[TransitionKey.ACTION]

    def unnormalize_actions(self, chunks: torch.Tensor) -> torch.Tensor:
        return chunks if self.postprocessor is None else self.postprocessor(chunks)

    def fingerprint(self) -> str:
        """The weights' hash (:meth:`GenerativePolicy.fingerprint`) and the processors' statistics."""
        import hashlib

        h = hashlib.sha256(super().fingerprint().encode())
        for proc in (self.preprocessor, self.postprocessor):
            for step, state in sorted((proc.state_dict() if proc is not None else {}).items()):
                for name, t in sorted(state.items()):
                    h.update(f"{step}.{name}".encode())
                    h.update(t.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()[:16]

    @torch.no_grad()
    def reference_sample(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """LeRobot's own ``predict_action_chunk(batch, noise=...)`` (unnormalised): what :meth:`sample` must equal."""
        self.policy.reset()
        out = self.policy.predict_action_chunk(self.lerobot_batch(obs), noise=noise.float())
        self.policy.reset()
        return self.unnormalize_actions(out)


class LeRobotFlowPolicy(LeRobotPolicy):
    """π0, π0.5 or SmolVLA as a flow-matching base (see the module docstring for the conversions).

    ``cond`` is a TensorDict: the prefix's pad mask, the KV cache's keys and values per layer
    (and π0's padded state), one row per observation, so inverters can index it.
    """

    def __init__(self, policy, **kwargs):
        name = getattr(policy, "name", type(policy).__name__)
        if name not in ("pi0", "pi05", "smolvla"):
            raise ValueError(f"LeRobotFlowPolicy adapts pi0, pi05 and smolvla, got a {name!r} policy")
        cfg = policy.config
        if getattr(cfg, "rtc_config", None) is not None and cfg.rtc_config.enabled:
            raise ValueError("rtc_config.enabled=True guides each step with the previous chunk; disable RTC for a noise-to-action map")
        if getattr(cfg, "use_cache", True) is False:
            raise ValueError("SmolVLA use_cache=False recomputes the prefix at every step; set use_cache=True")
        if getattr(cfg, "adapt_to_pi_aloha", False):
            raise ValueError("adapt_to_pi_aloha=True remaps joints outside the sampler; not supported, set it False")
        super().__init__(policy, **kwargs)
        self.family = f"lerobot_{name}"
        self.noise_shape = (int(cfg.chunk_size), int(cfg.max_action_dim))
        self.num_steps = int(cfg.num_steps if name == "smolvla" else cfg.num_inference_steps)
        self._sliding = None

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.noise_shape[0], self.action_dim)

    def noise_mask(self) -> torch.Tensor:
        """``[chunk_size, max_action_dim]`` True on the live dims (the env's action dims).

        The padded dims never reach the env (:meth:`decode` slices them off), but they enter
        the network (``action_in_proj`` reads all ``max_action_dim``), so they shift the live
        outputs; FlowDAgger steers them at their inverted values (the full head regresses
        every dim of its targets) and an untrained policy's padded dims are N(0, I) draws.
        """
        mask = torch.zeros(self.noise_shape, dtype=torch.bool)
        mask[:, : self.action_dim] = True
        return mask

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> TensorDict:
        batch = self.lerobot_batch(obs)
        n = obs.shape[0]
        self.policy.reset()
        try:
            with _capture(self.policy.model, "denoise_step"):
                self.policy.predict_action_chunk(batch, noise=torch.zeros(n, *self.noise_shape))
        except _Prefix as got:
            kw = got.kwargs
        else:
            raise RuntimeError(f"{type(self.policy).__name__}.predict_action_chunk never called model.denoise_step; this LeRobot version is not supported")
        finally:
            self.policy.reset()
        self.prefix_passes += 1
        layers = list(kw["past_key_values"])
        self._sliding = [layer[2] if len(layer) > 2 else None for layer in layers]
        cond = {"prefix_pad_masks": kw["prefix_pad_masks"]}
        for i, layer in enumerate(layers):
            cond[f"k{i}"], cond[f"v{i}"] = layer[0], layer[1]
        if "state" in kw:
            cond["state"] = kw["state"]
        return TensorDict(cond, batch_size=[n])

    def velocity(self, x: torch.Tensor, t: torch.Tensor | float, cond: TensorDict) -> torch.Tensor:
        from transformers import DynamicCache

        n = x.shape[0]
        cache = DynamicCache(tuple((cond[f"k{i}"], cond[f"v{i}"], sw) for i, sw in enumerate(self._sliding)))
        timestep = (1.0 - torch.as_tensor(t, dtype=torch.float64)).to(torch.float32).expand(n)
        kwargs = dict(prefix_pad_masks=cond["prefix_pad_masks"], past_key_values=cache, x_t=x.float(), timestep=timestep)
        if "state" in cond.keys():
            kwargs["state"] = cond["state"]
        return -self.policy.model.denoise_step(**kwargs).to(x.dtype)

    def reference_noise(self, cond: TensorDict) -> torch.Tensor:
        return torch.zeros(cond.batch_size[0], *self.noise_shape)

    def decode(self, x: torch.Tensor, cond) -> torch.Tensor:
        return self.unnormalize_actions(x[..., : self.action_dim])

    def inversion_target(self, cond: TensorDict, chunks: torch.Tensor) -> torch.Tensor:
        """The base's own final state at the reference noise, with its live dims set to the normalised ``chunks``."""
        x = self.sample_from_cond(cond, self.reference_noise(cond)).clone()
        x[..., : self.action_dim] = self.normalize_actions(chunks).to(x.dtype)
        return x


class LeRobotDiffusionPolicy(LeRobotPolicy):
    """LeRobot's ``DiffusionPolicy`` with its DDIM scheduler as a base (see the module docstring).

    Keyword Args:
        clip_sample: what to do when the checkpoint's scheduler clips (``clip_sample=True``,
            LeRobot's default): ``"refuse"`` (raise) or ``"off"`` (sample without clipping).
        **kwargs: see :class:`LeRobotPolicy`.
    """

    family = "lerobot_diffusion"

    def __init__(self, policy, *, clip_sample: str = "refuse", **kwargs):
        cfg = policy.config
        if cfg.noise_scheduler_type != "DDIM":
            raise ValueError(
                f"noise_scheduler_type={cfg.noise_scheduler_type!r} draws fresh noise at every step, so its chunks are not a function of the noise; "
                "expected 'DDIM' (train or reload the policy with noise_scheduler_type='DDIM')"
            )
        if cfg.prediction_type != "epsilon":
            raise ValueError(f"prediction_type={cfg.prediction_type!r}: the adapter supports 'epsilon' prediction only")
        if clip_sample not in ("refuse", "off"):
            raise ValueError(f"clip_sample must be 'refuse' or 'off', got {clip_sample!r}")
        if cfg.clip_sample and clip_sample == "refuse":
            raise ValueError(
                "clip_sample=True clamps the predicted clean chunk at every DDIM step, which no inverter can undo; "
                "pass clip_sample='off' to sample without clipping (the policy's chunks change: measure its SR both ways)"
            )
        super().__init__(policy, **kwargs)
        self.clipping_removed = bool(cfg.clip_sample)
        self.noise_shape = (int(cfg.horizon), self.action_dim)
        self.window = (self.n_obs_steps - 1, self.n_obs_steps - 1 + int(cfg.n_action_steps))
        sched = policy.diffusion.noise_scheduler
        self.num_steps = int(policy.diffusion.num_inference_steps)
        sched.set_timesteps(self.num_steps)
        timesteps = sched.timesteps.to(torch.long)
        ratio = sched.config.num_train_timesteps // self.num_steps
        ab = sched.alphas_cumprod.to(torch.float64)
        prev = timesteps - ratio
        ab_t = ab[timesteps]
        ab_prev = torch.where(prev >= 0, ab[prev.clamp_min(0)], torch.as_tensor(float(sched.final_alpha_cumprod), dtype=torch.float64))
        self.register_buffer("timesteps", torch.cat([timesteps, prev[-1:].clamp_min(0)]), persistent=False)  # [K + 1]; t = 1 -> the last step's target
        self.register_buffer("_scale", (ab_prev / ab_t).sqrt(), persistent=False)
        self.register_buffer("_gain", (1 - ab_prev).sqrt() - (ab_prev / ab_t).sqrt() * (1 - ab_t).sqrt(), persistent=False)

    @property
    def action_shape(self) -> tuple[int, int]:
        return (self.window[1] - self.window[0], self.action_dim)

    def step_coefficients(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
        return self._scale.to(dtype), self._gain.to(dtype)

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        batch = self.lerobot_batch(obs)
        if self.n_obs_steps == 1:  # LeRobot stacks the history itself from its queues; offline batches carry it
            batch = {k: v.unsqueeze(1) if k in (STATE, ENV_STATE) else v for k, v in batch.items()}
        self.policy.reset()
        try:
            with _capture(self.policy.diffusion, "conditional_sample"):
                self.policy.predict_action_chunk(batch, noise=torch.zeros(obs.shape[0], *self.noise_shape))
        except _Prefix as got:
            cond = got.kwargs["global_cond"]
        else:
            raise RuntimeError("DiffusionPolicy.predict_action_chunk never called diffusion.conditional_sample; this LeRobot version is not supported")
        finally:
            self.policy.reset()
        self.prefix_passes += 1
        return cond

    def velocity(self, x: torch.Tensor, t: torch.Tensor | float, cond: torch.Tensor) -> torch.Tensor:
        k = torch.round(torch.as_tensor(t, dtype=torch.float64) * self.num_steps).long().clamp(0, self.num_steps)
        steps = self.timesteps[k].expand(x.shape[0])
        return self.policy.diffusion.unet(x.float(), steps, global_cond=cond).to(x.dtype)

    def decode(self, x: torch.Tensor, cond) -> torch.Tensor:
        return self.unnormalize_actions(x[..., self.window[0] : self.window[1], :])

    def inversion_target(self, cond: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
        """The base's own final state at the reference noise, with the executed window set to the normalised ``chunks``."""
        x = self.sample_from_cond(cond, self.reference_noise(cond)).clone()
        x[..., self.window[0] : self.window[1], :] = self.normalize_actions(chunks).to(x.dtype)
        return x

    def reference_sample(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        batch = self.lerobot_batch(obs)
        if self.n_obs_steps == 1:
            batch = {k: v.unsqueeze(1) if k in (STATE, ENV_STATE) else v for k, v in batch.items()}
        self.policy.reset()
        with torch.no_grad():
            out = self.policy.predict_action_chunk(batch, noise=noise.float())
        return self.unnormalize_actions(out)


def from_pretrained(path: str | Path, **kwargs) -> LeRobotPolicy:
    """The adapter for the LeRobot checkpoint in the local directory ``path`` (config, weights and, when
    saved, the pre/post-processors). ``kwargs`` go to the adapter (e.g. ``clip_sample="off"``, ``language_tokens``)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{str(path)!r} is not a LeRobot checkpoint directory (no config.json; write one with policy.save_pretrained)")
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg).eval()
    pre = post = None
    if any(path.glob("policy_preprocessor*.json")):
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path))
    cls = LeRobotDiffusionPolicy if cfg.type == "diffusion" else LeRobotFlowPolicy
    return cls(policy, preprocessor=pre, postprocessor=post, **kwargs)
