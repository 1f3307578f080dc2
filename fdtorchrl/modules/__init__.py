"""Trainable networks: the noise policy (full or PCA head), torch-native LoRA, the input normalizer."""

from fdtorchrl.modules.lora import LoRALinear, add_lora
from fdtorchrl.modules.noise_policy import NOISE_HEADS, NoisePolicyNet, PCANoisePolicyNet, StandardNormalNoise, make_noise_policy
from fdtorchrl.modules.normalizer import Normalizer, mlp

__all__ = [
    "NOISE_HEADS",
    "LoRALinear",
    "NoisePolicyNet",
    "Normalizer",
    "PCANoisePolicyNet",
    "StandardNormalNoise",
    "add_lora",
    "make_noise_policy",
    "mlp",
]
