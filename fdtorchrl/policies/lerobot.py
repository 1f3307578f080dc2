# pyright: reportMissingImports=false
# (lerobot, transformers and tokenizers: the [lerobot] extra, Python >= 3.12 only, absent where CI type-checks on 3.11)
"""LeRobot policies as fdtorchrl bases: π0, π0.5, SmolVLA (flow matching) and the diffusion policy (DDIM).

The way in is a checkpoint directory, ``from_pretrained(path)`` (what LeRobot's
``save_pretrained`` writes: config, safetensors weights, and the pre/post-processor
pipelines holding the normalisation statistics); hubs are not needed. Needs the
``[lerobot]`` extra (Python >= 3.12).

What is converted (LeRobot -> the :class:`~fdtorchrl.policies.base.GenerativePolicy` contract):

* **Observation.** The contract's observation TensorDict (:mod:`fdtorchrl.observations`), batch
  ``[B]``: every entry of ``config.input_features`` under its name with ``observation.`` dropped
  and dots as nesting (``("state")``, ``("environment_state")``, ``("images", camera)`` uint8
  ``[B, 3, H, W]``, converted here to LeRobot's float ``[0, 1]``), and ``("task")``, one
  instruction per sample, for a policy whose preprocessor tokenises it (π0, π0.5, SmolVLA with
  their LeRobot processors). With ``n_obs_steps > 1`` (diffusion) every entry carries that many
  frames, oldest first, after the batch dim (``[B, T, ...]``: the history LeRobot's queues would
  hold, e.g. TorchRL's ``CatFrames`` with ``dim=-4`` for images); :attr:`observation_spec` says
  all of it. LeRobot's preprocessor (task tokenizer, device step, normalisation) and
  postprocessor (unnormalisation) run inside the adapter, so the base acts on raw observations
  and returns raw actions; the sampler state lives in the normalised space, where inversion
  happens. Every entry is checked first (missing, dtype, shape, HWC images, NaN), each problem a
  one-line ``ValueError`` naming the key.

  The flat vector of the earlier adapters still works (backward compatibility): the input
  features in ``config.input_features`` order (images flattened C x H x W in [0, 1]),
  ``n_obs_steps`` frames of them, with a fixed instruction given once per adapter
  (``language_tokens`` ``[L]``, or ``task`` for a preprocessor that tokenises it). π0.5 reads the
  state only from its prompt (its preprocessor writes the discretised state into the tokens):
  fixed ``language_tokens`` leave the state out, which the adapter warns about at construction.
* **Device.** The adapter runs where its policy's weights are (``from_pretrained(path, device=...)``,
  default: the checkpoint's ``config.device``, LeRobot's own choice when it is unavailable);
  the preprocessor's device step is kept and sent there too. Returned chunks are on the device of
  the sampler state.
* **Features.** :meth:`~LeRobotPolicy.features` pools the prefix for the noise policy's default
  encoder: a VLA's KV cache's last layer (keys and values, mean over the valid prefix tokens;
  π0 appends its padded state, which is not in its prefix), the diffusion policy's global
  conditioning as it is; :attr:`~LeRobotPolicy.feature_dim` is its width.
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
import warnings
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import torch
from tensordict import TensorDict, TensorDictBase

from fdtorchrl import keys
from fdtorchrl.policies.base import GenerativePolicy

STATE, ENV_STATE, LANG_TOKENS, LANG_MASK = "observation.state", "observation.environment_state", "observation.language.tokens", "observation.language.attention_mask"
PREFIX = "observation."


def entry_key(feature: str) -> tuple[str, ...]:
    """The observation dict's key of a LeRobot input feature: ``observation.images.top`` -> ``("images", "top")``."""
    return tuple(feature.removeprefix(PREFIX).split("."))


def _label(key: tuple[str, ...]) -> str:
    return "observation[" + repr(key[0] if len(key) == 1 else key) + "]"


def _finite(name: str, x: torch.Tensor) -> None:
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} holds a NaN or inf; expected finite values")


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
    """What the LeRobot adapters share: the observation (dict or flat), the processors, the checks, the prefix counter.

    Args:
        policy: a LeRobot ``PreTrainedPolicy`` (built from a config or ``from_pretrained``), on the
            device the adapter runs on.

    Keyword Args:
        preprocessor: LeRobot's policy preprocessor pipeline (tokenizer, device, normalisation); ``None``: inputs pass unchanged.
        postprocessor: LeRobot's postprocessor pipeline (unnormalisation); ``None``: outputs pass unchanged.
        language_tokens: ``[L]`` token ids of one fixed instruction, for policies that read language
            (per-sample instructions: the observation's ``"task"`` through the preprocessor's tokenizer).
        language_mask: ``[L]`` attention mask of ``language_tokens`` (default: all ones).
        task: one fixed instruction, for a preprocessor that tokenises it (used where the observation has no ``"task"``).
    """

    family = "lerobot"
    #: the policy reads an instruction (the VLAs); the diffusion policy ignores an observation's ``"task"``
    reads_language = True

    def __init__(self, policy, *, preprocessor=None, postprocessor=None, language_tokens: torch.Tensor | None = None, language_mask: torch.Tensor | None = None, task: str | None = None):
        super().__init__()
        self.policy = policy
        self.preprocessor, self.postprocessor, self.task = preprocessor, postprocessor, task
        steps = [type(step).__name__ for step in getattr(preprocessor, "steps", [])]
        #: the preprocessor builds the prompt from a task string (LeRobot's tokenizer step)
        self.tokenizes = "TokenizerProcessorStep" in steps
        cfg = policy.config
        self.layout = [(key, tuple(f.shape)) for key, f in cfg.input_features.items()]
        self.frame_dim = sum(math.prod(shape) for _, shape in self.layout)
        self.n_obs_steps = int(getattr(cfg, "n_obs_steps", 1))
        self.action_dim = int(cfg.output_features["action"].shape[0])
        if language_tokens is not None:
            tokens = torch.as_tensor(language_tokens)
            if tokens.ndim != 1 or tokens.is_floating_point():
                raise ValueError(
                    f"language_tokens has shape {list(tokens.shape)} and dtype {tokens.dtype}, expected integer token ids [L] of one instruction "
                    f"(per-sample instructions: a 'task' string per sample in the observation dict, tokenised by the policy's preprocessor)"
                )
            tokens = tokens.long()
            mask = torch.ones_like(tokens, dtype=torch.bool) if language_mask is None else torch.as_tensor(language_mask, dtype=torch.bool)
            if mask.shape != tokens.shape:
                raise ValueError(f"language_mask has shape {tuple(mask.shape)}, expected {tuple(tokens.shape)} (one per token)")
            self.register_buffer("language_tokens", tokens)
            self.register_buffer("language_mask", mask)
        else:
            self.language_tokens = self.language_mask = None
        self.prefix_passes = 0
        self._feature_dim = None

    @property
    def obs_dim(self) -> int:
        """Size of the flat observation: ``n_obs_steps`` frames of the input features."""
        return self.n_obs_steps * self.frame_dim

    @property
    def needs_task(self) -> bool:
        """The observation dict must carry a ``"task"`` per sample (a tokenising preprocessor, no fixed instruction)."""
        return self.tokenizes and self.language_tokens is None and self.task is None

    @property
    def observation_spec(self):
        """The (unbatched) observation dict this base reads, from ``config.input_features``:
        images ``Bounded(0, 255, uint8)``, state vectors ``Unbounded`` float32 (each with a leading
        ``n_obs_steps`` dim when it is above 1), and ``"task"`` (``NonTensor`` str) where :attr:`needs_task`.
        A policy of state vectors alone (no camera, no instruction to tokenise) reads the flat vector
        ``Unbounded([obs_dim])`` instead, its features in ``config.input_features`` order: what a
        vector env (MetaWorld's 39-d state) gives, so such a policy runs on it as before."""
        from torchrl.data import Bounded, Composite, NonTensor, Unbounded

        if not self.needs_task and not any(entry_key(feature)[0] == keys.IMAGES for feature, _ in self.layout):
            return Unbounded((self.obs_dim,), dtype=torch.float32)
        time = (self.n_obs_steps,) if self.n_obs_steps > 1 else ()
        spec = Composite()
        for feature, shape in self.layout:
            key, shape = entry_key(feature), (*time, *shape)
            spec[key] = Bounded(0, 255, shape, dtype=torch.uint8) if key[0] == keys.IMAGES else Unbounded(shape, dtype=torch.float32)
        if self.needs_task:
            spec[keys.TASK] = NonTensor(shape=(), example_data="")
        return spec

    def batch_size(self, obs) -> int:
        """The batch ``B`` of an observation (a ``[B]`` TensorDict or a ``[B, obs_dim]`` vector); anything else is refused."""
        if isinstance(obs, TensorDictBase):
            if obs.batch_dims != 1:
                raise ValueError(f"observation has batch size {list(obs.batch_size)}, expected one batch dim [B]")
            return obs.batch_size[0]
        if not isinstance(obs, torch.Tensor):
            raise ValueError(f"observation is a {type(obs).__module__}.{type(obs).__name__}, expected a torch TensorDict {self._spec_words()} or a tensor [B, {self.obs_dim}]")
        if obs.ndim != 2 or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation has shape {tuple(obs.shape)}, expected [B, {self.obs_dim}] ({self.n_obs_steps} frame(s) of {self.frame_dim}: "
                + ", ".join(f"{k} {list(s)}" for k, s in self.layout)
                + f"), or a TensorDict {self._spec_words()}"
            )
        return obs.shape[0]

    def _spec_words(self) -> str:
        time = [self.n_obs_steps] if self.n_obs_steps > 1 else []
        parts = [f"{'.'.join(entry_key(k))}: {'uint8' if entry_key(k)[0] == keys.IMAGES else 'float32'} {[*time, *s]}" for k, s in self.layout]
        return "{" + ", ".join(parts + (["task: str"] if self.needs_task else [])) + "}"

    def _dict_batch(self, obs: TensorDictBase) -> dict:
        """LeRobot's raw batch from the observation dict: every input feature checked, images as float [0, 1], the tasks as a list."""
        n, time = obs.batch_size[0], (self.n_obs_steps,) if self.n_obs_steps > 1 else ()
        batch = {}
        for feature, shape in self.layout:
            key, want = entry_key(feature), [*time, *shape]
            name = _label(key)
            x = obs.get(key, None)
            if x is None:
                present = sorted(".".join(k) if isinstance(k, tuple) else k for k in obs.keys(True, True))
                raise ValueError(f"{name} is missing (the observation holds {present}), expected {'uint8' if key[0] == keys.IMAGES else 'float32'} {want} per sample")
            if not isinstance(x, torch.Tensor):
                raise ValueError(f"{name} is a {type(x).__name__}, expected a tensor {want} per sample")
            got = list(x.shape[1:])
            if key[0] == keys.IMAGES:
                if len(got) == len(want) and got[-1] == 3 and got[-3] != 3 and got[-3:-1] == want[-2:]:
                    raise ValueError(f"{name} has shape {got} (HWC), expected CHW {want}: permute it, e.g. with torchrl.envs.ToTensorImage")
                if x.dtype != torch.uint8:
                    raise ValueError(f"{name} has dtype {x.dtype}, expected uint8 in 0..255 (the adapter converts to LeRobot's float [0, 1])")
            elif not x.is_floating_point():
                raise ValueError(f"{name} has dtype {x.dtype}, expected float32")
            if got != want:
                raise ValueError(f"{name} has shape {got} per sample, expected {want}" + (f" ({self.n_obs_steps} frames, oldest first)" if time else ""))
            _finite(name, x)
            batch[feature] = x.float() / 255 if key[0] == keys.IMAGES else x.float()
        task = obs.get(keys.TASK, None) if self.reads_language else None  # a policy without language leaves it
        if task is not None:
            tasks = task.tolist() if hasattr(task, "tolist") else task
            if isinstance(tasks, str):
                tasks = [tasks] * n
            if not (isinstance(tasks, list) and len(tasks) == n and all(isinstance(t, str) for t in tasks)):
                raise ValueError(f"observation['task'] is {type(task).__name__} {tasks!r:.80}, expected one str per sample ({n})")
            if not self.tokenizes:
                raise ValueError(
                    "observation['task'] is given but this adapter's preprocessor has no tokenizer step: pass LeRobot's preprocessor (e.g. make_pre_post_processors), or language_tokens for one fixed instruction"
                )
            batch["task"] = tasks
        elif self.needs_task:
            raise ValueError("observation['task'] is missing, expected one instruction (str) per sample: the preprocessor tokenises it")
        return batch

    def lerobot_batch(self, obs) -> dict:
        """LeRobot's (preprocessed) batch for an observation dict ``[B]`` or flat observations ``[B, obs_dim]``."""
        n = self.batch_size(obs)
        if isinstance(obs, TensorDictBase):
            batch = self._dict_batch(obs)
        else:
            _finite("observation", obs)
            batch = self._flat_batch(obs)
        if self.language_tokens is not None:
            batch[LANG_TOKENS] = self.language_tokens.expand(n, -1)
            batch[LANG_MASK] = self.language_mask.expand(n, -1)
        if self.task is not None and "task" not in batch:
            batch["task"] = [self.task] * n
        if self.tokenizes and "task" not in batch and self.language_tokens is None:
            raise ValueError("this policy's preprocessor tokenises a task: give the observation as a TensorDict with a 'task' per sample, or pass task=... (one instruction)")
        device = self.device
        batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        return self.preprocessor(batch) if self.preprocessor is not None else batch

    def _flat_batch(self, obs: torch.Tensor) -> dict:
        """The raw batch of flat observations ``[B, obs_dim]`` (the earlier adapters' layout)."""
        n = obs.shape[0]
        frames = obs.float().reshape(n, self.n_obs_steps, self.frame_dim)
        batch, start = {}, 0
        for key, shape in self.layout:
            size = math.prod(shape)
            x = frames[..., start : start + size].reshape(n, self.n_obs_steps, *shape)
            batch[key] = x if self.n_obs_steps > 1 else x[:, 0]
            start += size
        return batch

    def check_noise(self, noise: torch.Tensor, batch_shape) -> None:
        """Noise of shape ``[B, *noise_shape]``, float32 (LeRobot's models run in float32), finite."""
        if not isinstance(noise, torch.Tensor):
            raise ValueError(f"noise is a {type(noise).__name__}, expected a float32 tensor {(*batch_shape, *self.noise_shape)}")
        super().check_noise(noise, batch_shape)
        if noise.dtype != torch.float32:
            raise ValueError(f"noise has dtype {noise.dtype}, expected torch.float32 (LeRobot's models and the step sizes are float32)")
        _finite("noise", noise)

    def check_chunks(self, cond, chunks: torch.Tensor) -> None:
        """Raw expert chunks to invert: ``[N, *action_shape]`` with ``N`` the conditioning's batch, float, finite."""
        n = cond.batch_size[0] if isinstance(cond, TensorDictBase) else cond.shape[0]
        if not isinstance(chunks, torch.Tensor) or not chunks.is_floating_point():
            raise ValueError(f"chunks are {chunks.dtype if isinstance(chunks, torch.Tensor) else type(chunks).__name__}, expected float chunks [{n}, {self.action_shape[0]}, {self.action_shape[1]}]")
        if tuple(chunks.shape) != (n, *self.action_shape):
            raise ValueError(f"chunks have shape {tuple(chunks.shape)}, expected {(n, *self.action_shape)} (the conditioning's batch, then the action chunk; nothing is broadcast)")
        _finite("chunks", chunks)

    def sample(self, obs, noise: torch.Tensor) -> torch.Tensor:
        """The raw action chunk ``[B, *action_shape]`` that ``noise`` produces at ``obs`` (a dict or flat); deterministic."""
        self.check_noise(noise, (self.batch_size(obs),))
        cond = self.encode(obs)
        return self.decode(self.sample_from_cond(cond, noise), cond)

    @property
    def feature_dim(self) -> int:
        """Width of :meth:`features` (found once from a zero observation; not counted in :attr:`prefix_passes`)."""
        if self._feature_dim is None:
            obs = self.observation_spec.zero().unsqueeze(0)
            if self.needs_task:
                obs.set_non_tensor(keys.TASK, "")
            passes = self.prefix_passes
            self._feature_dim = int(self.features(self.encode(obs)).shape[-1])
            self.prefix_passes = passes
        return self._feature_dim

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
        """Model-space chunks in the env's units (the postprocessor), on the device they came from (LeRobot's ends on the CPU)."""
        return chunks if self.postprocessor is None else self.postprocessor(chunks).to(chunks.device)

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
    def reference_sample(self, obs, noise: torch.Tensor) -> torch.Tensor:
        """LeRobot's own ``predict_action_chunk(batch, noise=...)`` (unnormalised): what :meth:`sample` must equal."""
        self.policy.reset()
        out = self.policy.predict_action_chunk(self.lerobot_batch(obs), noise=noise.float().to(self.device))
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
        if name == "pi05" and self.language_tokens is not None and not getattr(cfg, "use_proprioceptive_memory", False):
            warnings.warn(
                "pi05 reads the state only from its prompt (LeRobot's preprocessor writes the discretised state into the tokens); "
                "fixed language_tokens leave the state out, so its chunks ignore observation.state: give a 'task' per sample "
                "with LeRobot's pi05 preprocessor instead",
                UserWarning,
                stacklevel=2,
            )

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
    def encode(self, obs) -> TensorDict:
        """The prefix of ``obs`` (an observation dict ``[B]`` or flat ``[B, obs_dim]``), by LeRobot's own ``predict_action_chunk``."""
        n = self.batch_size(obs)
        batch = self.lerobot_batch(obs)
        self.policy.reset()
        try:
            with _capture(self.policy.model, "denoise_step"):
                self.policy.predict_action_chunk(batch, noise=torch.zeros(n, *self.noise_shape, device=self.device))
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
        timestep = (1.0 - torch.as_tensor(t, dtype=torch.float64, device=x.device)).to(torch.float32).expand(n)
        kwargs = dict(prefix_pad_masks=cond["prefix_pad_masks"], past_key_values=cache, x_t=x.float(), timestep=timestep)
        if "state" in cond.keys():
            kwargs["state"] = cond["state"]
        return -self.policy.model.denoise_step(**kwargs).to(x.dtype)

    def features(self, cond: TensorDict) -> torch.Tensor:
        """``[B, F]``: the KV cache's last layer, keys and values averaged over the valid prefix tokens
        (π0: its padded state appended, the state being outside its prefix)."""
        last = len(self._sliding) - 1
        k, v = cond[f"k{last}"], cond[f"v{last}"]  # [B, heads, L, head_dim]
        mask = cond["prefix_pad_masks"][:, None, : k.shape[2], None].to(k.dtype)
        pooled = torch.cat([(k * mask).sum(2), (v * mask).sum(2)], -1) / mask.sum(2).clamp_min(1)
        parts = [pooled.flatten(1)] + ([cond["state"].to(k.dtype)] if "state" in cond.keys() else [])
        return torch.cat(parts, -1).detach()

    def reference_noise(self, cond: TensorDict) -> torch.Tensor:
        return torch.zeros(cond.batch_size[0], *self.noise_shape, device=cond.device)

    def decode(self, x: torch.Tensor, cond) -> torch.Tensor:
        return self.unnormalize_actions(x[..., : self.action_dim])

    def inversion_target(self, cond: TensorDict, chunks: torch.Tensor) -> torch.Tensor:
        """The base's own final state at the reference noise, with its live dims set to the normalised ``chunks``."""
        self.check_chunks(cond, chunks)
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
    reads_language = False

    timesteps: torch.Tensor  # buffers (register_buffer): their types for the type checker
    _scale: torch.Tensor
    _gain: torch.Tensor

    def __init__(self, policy, *, clip_sample: str = "refuse", **kwargs):
        name = getattr(policy, "name", type(policy).__name__)
        if name != "diffusion":
            raise ValueError(
                f"LeRobotDiffusionPolicy adapts LeRobot's 'diffusion' policy, got a {name!r} policy" + (" (pi0, pi05, smolvla: LeRobotFlowPolicy)" if name in ("pi0", "pi05", "smolvla") else "")
            )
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

    def _history(self, obs) -> dict:
        batch = self.lerobot_batch(obs)
        if self.n_obs_steps == 1:  # LeRobot stacks the history itself from its queues; offline batches carry it
            batch = {k: v.unsqueeze(1) if k in (STATE, ENV_STATE) else v for k, v in batch.items()}
        return batch

    @torch.no_grad()
    def encode(self, obs) -> torch.Tensor:
        """The global conditioning of ``obs`` (an observation dict ``[B]`` or flat ``[B, obs_dim]``), by LeRobot's own ``predict_action_chunk``."""
        n = self.batch_size(obs)
        batch = self._history(obs)
        self.policy.reset()
        try:
            with _capture(self.policy.diffusion, "conditional_sample"):
                self.policy.predict_action_chunk(batch, noise=torch.zeros(n, *self.noise_shape, device=self.device))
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

    def features(self, cond: torch.Tensor) -> torch.Tensor:
        """``[B, F]``: the global conditioning itself (state, image features, environment state over the history)."""
        return cond.detach()

    def decode(self, x: torch.Tensor, cond) -> torch.Tensor:
        return self.unnormalize_actions(x[..., self.window[0] : self.window[1], :])

    def inversion_target(self, cond: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
        """The base's own final state at the reference noise, with the executed window set to the normalised ``chunks``."""
        self.check_chunks(cond, chunks)
        x = self.sample_from_cond(cond, self.reference_noise(cond)).clone()
        x[..., self.window[0] : self.window[1], :] = self.normalize_actions(chunks).to(x.dtype)
        return x

    def reference_sample(self, obs, noise: torch.Tensor) -> torch.Tensor:
        batch = self._history(obs)
        self.policy.reset()
        with torch.no_grad():
            out = self.policy.predict_action_chunk(batch, noise=noise.float().to(self.device))
        return self.unnormalize_actions(out)


def from_pretrained(path: str | Path, *, device: str | torch.device | None = None, **kwargs) -> LeRobotPolicy:
    """The adapter for the LeRobot checkpoint in the local directory ``path`` (config, weights and, when
    saved, the pre/post-processors). ``device``: where the policy and the preprocessor's device step
    run (``None``: the checkpoint's ``config.device``, LeRobot's automatic choice where that is
    unavailable). ``kwargs`` go to the adapter (e.g. ``clip_sample="off"``, ``language_tokens``)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{str(path)!r} is not a LeRobot checkpoint directory (no config.json; write one with policy.save_pretrained)")
    cfg = PreTrainedConfig.from_pretrained(path)
    if device is not None:
        cfg.device = str(torch.device(device))
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg).eval().to(cfg.device)
    pre = post = None
    if any(path.glob("policy_preprocessor*.json")):
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": cfg.device}})
    cls = LeRobotDiffusionPolicy if cfg.type == "diffusion" else LeRobotFlowPolicy
    return cls(policy, preprocessor=pre, postprocessor=post, **kwargs)
