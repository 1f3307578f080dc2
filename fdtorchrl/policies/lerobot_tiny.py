# pyright: reportMissingImports=false
# (lerobot, transformers and tokenizers: the [lerobot] extra, Python >= 3.12 only, absent where CI type-checks on 3.11)
"""Tiny random LeRobot policies built offline (no hub), for tests and benchmarks of the LeRobot adapters.

Each builder makes a real LeRobot policy class with shrunken backbones: π0 / π0.5 with
2-layer Gemmas of width 64 and a 1-layer SigLIP (the PaliGemma config factory and the
Gemma sizes are patched while the model is built; the vision projector, whose width
LeRobot hard-codes to 2048, is replaced by one of the tiny width), SmolVLA with a tiny
``SmolVLMConfig`` in place of the hub download, the diffusion policy with a small U-Net (and,
given cameras, a ResNet-18 image encoder of random weights). ``cameras`` names the cameras
(each ``image``, 3 x H x W; the VLAs resize them to their 28 x 28 resolution themselves).
:func:`policy_processors` builds a policy's own LeRobot processors (task tokenizer, device step,
normalisation) with a tiny character-level tokenizer in place of the hub's. Random weights; same
code paths as a pretrained checkpoint. Needs the ``[lerobot]`` extra.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from types import SimpleNamespace
from unittest import mock

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # offline builds: never wait on hub retries

#: observation layout of the tiny VLAs: a 6-d state and one 3 x 28 x 28 camera
STATE_DIM, ACTION_DIM, IMAGE = 6, 4, (3, 28, 28)
WIDTH = 64


def _features(*, state: int, action: int, image: tuple[int, ...] | None = IMAGE, env_state: int | None = None, cameras: tuple[str, ...] = ("cam",)):
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (state,))}
    if env_state is not None:
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (env_state,))
    if image is not None:
        for cam in cameras:
            inputs[f"observation.images.{cam}"] = PolicyFeature(FeatureType.VISUAL, tuple(image))
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (action,))}


def _tiny_pi(module, policy_cls, config_cls, *, chunk_size: int, seed: int, cameras=("cam",), image=IMAGE, **overrides):
    from transformers.models.auto import CONFIG_MAPPING

    def gemma(variant):  # the VLM twice as wide as the action expert, as gemma_2b is to gemma_300m
        width = 2 * WIDTH if variant == "gemma_2b" else WIDTH
        return module.GemmaConfig(width=width, depth=2, mlp_dim=2 * width, num_heads=2, num_kv_heads=1, head_dim=32)

    def paligemma():
        cfg = CONFIG_MAPPING["paligemma"]()
        v = cfg.vision_config
        v.hidden_size, v.num_hidden_layers, v.num_attention_heads, v.patch_size = 32, 1, 2, 14
        return cfg

    inputs, outputs = _features(state=STATE_DIM, action=ACTION_DIM, cameras=cameras, image=image)
    cfg = config_cls(
        input_features=inputs,
        output_features=outputs,
        image_resolution=IMAGE[1:],
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        device="cpu",
        **overrides,
    )
    torch.manual_seed(seed)
    with mock.patch.object(module, "get_gemma_config", gemma), mock.patch.object(module, "CONFIG_MAPPING", {"paligemma": paligemma, "gemma": CONFIG_MAPPING["gemma"]}):
        policy = policy_cls(cfg)
    pg = policy.model.paligemma_with_expert.paligemma.model
    pg.multi_modal_projector.linear = torch.nn.Linear(pg.multi_modal_projector.linear.in_features, gemma(cfg.paligemma_variant).width)
    return policy.eval()


def tiny_pi0(*, chunk_size: int = 8, seed: int = 0, cameras: tuple[str, ...] = ("cam",), image: tuple[int, int, int] = IMAGE, **overrides):
    """A random π0 (``PI0Policy``) of about 70M parameters (most of them the 257k-token vocabulary)."""
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi0.configuration_pi0 import PI0Config

    return _tiny_pi(modeling_pi0, modeling_pi0.PI0Policy, PI0Config, chunk_size=chunk_size, seed=seed, cameras=cameras, image=image, **overrides)


def tiny_pi05(*, chunk_size: int = 8, seed: int = 0, cameras: tuple[str, ...] = ("cam",), image: tuple[int, int, int] = IMAGE, **overrides):
    """A random π0.5 (``PI05Policy``), same sizes as :func:`tiny_pi0`."""
    from lerobot.policies.pi05 import modeling_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    return _tiny_pi(modeling_pi05, modeling_pi05.PI05Policy, PI05Config, chunk_size=chunk_size, seed=seed, cameras=cameras, image=image, **overrides)


def tiny_vlm_config(*, resolution: int = IMAGE[1], patch: int = 14):
    """The tiny ``SmolVLMConfig`` of :func:`tiny_smolvla`: a 4-layer text model of width 64 and a 1-layer vision
    tower on ``resolution`` x ``resolution`` images cut into ``patch`` x ``patch`` patches (one image token per patch)."""
    from transformers import SmolVLMConfig

    if resolution % patch:
        raise ValueError(f"resolution {resolution} is not a multiple of patch {patch}; expected whole patches")
    return SmolVLMConfig(
        text_config=dict(hidden_size=WIDTH, intermediate_size=2 * WIDTH, num_hidden_layers=4, num_attention_heads=2, num_key_value_heads=1, vocab_size=1024, head_dim=32),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=resolution, patch_size=patch),
        scale_factor=1,
    )


@contextmanager
def offline_smolvla(vlm=None):
    """Build or reload a SmolVLA offline (``SmolVLAPolicy(cfg)``, ``SmolVLAPolicy.from_pretrained(path)``, the adapter's
    :func:`~fdtorchrl.policies.lerobot.from_pretrained`): ``vlm`` (default :func:`tiny_vlm_config`) and a processor
    stub stand in for the hub's VLM config and processor; the weights are the policy's own (random or saved)."""
    from lerobot.policies.smolvla import smolvlm_with_expert

    vlm = tiny_vlm_config() if vlm is None else vlm
    processor = SimpleNamespace(tokenizer=SimpleNamespace(fake_image_token_id=1000, global_image_token_id=1001))
    with mock.patch.object(smolvlm_with_expert.AutoConfig, "from_pretrained", lambda *a, **k: vlm), mock.patch.object(smolvlm_with_expert.AutoProcessor, "from_pretrained", lambda *a, **k: processor):
        yield


def tiny_smolvla(
    *,
    chunk_size: int = 8,
    seed: int = 0,
    cameras: tuple[str, ...] = ("cam",),
    image: tuple[int, int, int] = IMAGE,
    state: int = STATE_DIM,
    action: int = ACTION_DIM,
    resolution: int = IMAGE[1],
    patch: int = 14,
    **overrides,
):
    """A random SmolVLA (``SmolVLAPolicy``) on :func:`tiny_vlm_config` (about 0.5M parameters besides the vocabulary);
    its cameras are resized (with padding) to ``resolution``."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    inputs, outputs = _features(state=state, action=action, cameras=cameras, image=image)
    settings = dict(chunk_size=chunk_size, n_action_steps=chunk_size, resize_imgs_with_padding=(resolution, resolution), load_vlm_weights=False, num_vlm_layers=4, device="cpu")
    cfg = SmolVLAConfig(input_features=inputs, output_features=outputs, **{**settings, **overrides})
    torch.manual_seed(seed)
    with offline_smolvla(tiny_vlm_config(resolution=resolution, patch=patch)):
        policy = SmolVLAPolicy(cfg)
    return policy.eval()


def tiny_diffusion(
    *,
    state: int = 4,
    env_state: int | None = 35,
    action: int = 4,
    n_obs_steps: int = 2,
    horizon: int = 8,
    n_action_steps: int = 4,
    seed: int = 0,
    cameras: tuple[str, ...] = (),
    image: tuple[int, int, int] = (3, 32, 32),
    **overrides,
):
    """A random LeRobot ``DiffusionPolicy`` (DDIM, clipping off unless overridden): state-only and MetaWorld-shaped by
    default, or with ``cameras`` (a shared ResNet-18 encoder of random weights, no crop)."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = _features(state=state, action=action, image=image if cameras else None, env_state=env_state, cameras=cameras)
    settings = dict(
        n_obs_steps=n_obs_steps,
        horizon=horizon,
        n_action_steps=n_action_steps,
        drop_n_last_frames=horizon - n_action_steps - n_obs_steps + 1,
        down_dims=(32, 64),
        diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM",
        num_inference_steps=10,
        clip_sample=False,
        pretrained_backbone_weights=None,
        use_group_norm=True,
        device="cpu",  # group norm: LeRobot's choice without pretrained weights
    )
    cfg = DiffusionConfig(input_features=inputs, output_features=outputs, **{**settings, **overrides})
    torch.manual_seed(seed)
    return DiffusionPolicy(cfg).eval()


def random_stats(policy, *, seed: int = 0) -> dict:
    """MIN_MAX / MEAN_STD statistics of random scale for every state and action feature of ``policy.config``."""
    gen = torch.Generator().manual_seed(seed)
    feats = {**policy.config.input_features, **policy.config.output_features}
    stats = {}
    for key, f in feats.items():
        if len(f.shape) != 1:
            continue
        lo = -1 - torch.rand(f.shape, generator=gen)
        hi = 1 + torch.rand(f.shape, generator=gen)
        stats[key] = {"min": lo, "max": hi, "mean": (lo + hi) / 2, "std": (hi - lo) / 4, "q01": lo, "q99": hi, "q10": lo / 2, "q90": hi / 2}
    return stats


def tiny_processors(policy, *, seed: int = 0):
    """LeRobot's default pre/post-processor pair (normalise / unnormalise, no tokenizer) with :func:`random_stats`."""
    from lerobot.processor.factory import make_default_pre_post_processors

    return make_default_pre_post_processors(policy.config, random_stats(policy, seed=seed))


def tiny_tokenizer():
    """A character-level ``PreTrainedTokenizerFast`` (printable ASCII and newline, ids 0..96), built offline."""
    from tokenizers import Regex, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    chars = ["[PAD]", "[UNK]", "\n"] + [chr(c) for c in range(32, 127)]
    tok = Tokenizer(models.WordLevel({c: i for i, c in enumerate(chars)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]")


def policy_processors(policy, *, seed: int = 0):
    """The policy type's own LeRobot pre/post-processors (``make_pre_post_processors``: π0's newline and tokenizer
    steps, π0.5's state-in-prompt step, the device step, normalisation with :func:`random_stats`), with
    :func:`tiny_tokenizer` in place of the hub tokenizer."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor import tokenizer_processor

    with mock.patch.object(tokenizer_processor.AutoTokenizer, "from_pretrained", lambda *a, **k: tiny_tokenizer()):
        return make_pre_post_processors(policy.config, dataset_stats=random_stats(policy, seed=seed))


#: the multi-camera case of the image tests and benchmark: two cameras of 32 x 32, per-sample instructions
CAMERAS, CAMERA_IMAGE = ("top", "wrist"), (3, 32, 32)
TASKS = ("pick up the cube", "open the drawer", "push the red button to the left")


def tiny_image_base(name: str, *, cameras: tuple[str, ...] = CAMERAS, image: tuple[int, int, int] = CAMERA_IMAGE, seed: int = 0, **overrides):
    """The adapter of a tiny ``name`` (``pi0``, ``pi05``, ``smolvla``, ``diffusion``) with ``cameras`` and its own
    :func:`policy_processors`; the VLAs tokenise the observation's per-sample ``"task"`` (prompts up to 160 characters)."""
    from fdtorchrl.policies.lerobot import LeRobotDiffusionPolicy, LeRobotFlowPolicy

    if name == "diffusion":
        policy = tiny_diffusion(cameras=cameras, image=image, env_state=None, seed=seed, **overrides)
    else:
        policy = globals()[f"tiny_{name}"](cameras=cameras, image=image, seed=seed, tokenizer_max_length=160, **overrides)
    pre, post = policy_processors(policy, seed=seed)
    cls = LeRobotDiffusionPolicy if name == "diffusion" else LeRobotFlowPolicy
    return cls(policy, preprocessor=pre, postprocessor=post).freeze()


def tiny_observation(base, n: int = 3, *, seed: int = 0, tasks: tuple[str, ...] = TASKS):
    """A random observation dict ``[n]`` for ``base.observation_spec``: uint8 images, float entries in [-1.5, 1.5], one task per sample."""
    from tensordict import NonTensorStack, TensorDict

    gen = torch.Generator().manual_seed(seed)
    obs = TensorDict({}, [n])
    for key, leaf in base.observation_spec.items(True, True):
        if leaf.dtype == torch.uint8:
            obs[key] = torch.randint(0, 256, (n, *leaf.shape), generator=gen, dtype=torch.uint8)
        elif leaf.dtype is not None and leaf.dtype.is_floating_point:
            obs[key] = torch.rand((n, *leaf.shape), generator=gen) * 3 - 1.5
    obs["task"] = NonTensorStack(*[tasks[i % len(tasks)] for i in range(n)])
    return obs
