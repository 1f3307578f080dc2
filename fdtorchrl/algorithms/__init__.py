"""Algorithms, each a config dataclass plus a builder, in one registry."""
from fdtorchrl.algorithms import dsrl, finetune, flowdagger, frozen, residual  # noqa: F401  (register)
from fdtorchrl.algorithms.base import ALGORITHMS, Adapter, build, make_config, register

__all__ = ["ALGORITHMS", "Adapter", "build", "make_config", "register"]
