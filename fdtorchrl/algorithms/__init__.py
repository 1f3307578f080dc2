"""Algorithms, each a config dataclass plus a builder, in one registry."""

from fdtorchrl.algorithms.base import ALGORITHMS, COLLECTS, Adapter, build, make_config, owners_of, register, settings_of
from fdtorchrl.algorithms.dsrl import DSRLConfig
from fdtorchrl.algorithms.finetune import LoRADAggerConfig, SFTConfig
from fdtorchrl.algorithms.flowdagger import FlowDAggerConfig
from fdtorchrl.algorithms.frozen import FrozenConfig
from fdtorchrl.algorithms.residual import ResidualDAggerConfig

__all__ = [
    "ALGORITHMS",
    "COLLECTS",
    "Adapter",
    "DSRLConfig",
    "FlowDAggerConfig",
    "FrozenConfig",
    "LoRADAggerConfig",
    "ResidualDAggerConfig",
    "SFTConfig",
    "build",
    "make_config",
    "owners_of",
    "register",
    "settings_of",
]
