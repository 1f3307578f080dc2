"""Base policies: the contract, the families by name (``--base.family``), and steering."""
from __future__ import annotations

import importlib

from fdtorchrl.policies.base import GenerativePolicy, NonInvertibleSamplerError
from fdtorchrl.policies.diffusion import DDIMPolicy
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.policies.world_action import WorldActionConfig, WorldActionModel

__all__ = [
    "FAMILIES",
    "ChunkExecutor",
    "DDIMPolicy",
    "FlowMatchingConfig",
    "FlowMatchingPolicy",
    "GenerativePolicy",
    "NonInvertibleSamplerError",
    "SteeredPolicy",
    "WorldActionConfig",
    "WorldActionModel",
    "get_family",
    "load_policy",
]

#: family name -> "module:class" of its :class:`~fdtorchrl.policies.base.GenerativePolicy`.
FAMILIES = {
    "flow_matching": "fdtorchrl.policies.flow_matching:FlowMatchingPolicy",
    "ddim": "fdtorchrl.policies.diffusion:DDIMPolicy",
    "wam": "fdtorchrl.policies.world_action:WorldActionModel",
    "pixel_flow_matching": "fdtorchrl.policies.pixels:PixelFlowMatchingPolicy",
}


def get_family(name: str) -> type:
    """The policy class registered as ``name`` in :data:`FAMILIES`."""
    if name not in FAMILIES:
        raise ValueError(f"unknown base-policy family {name!r}; expected one of {sorted(FAMILIES)}")
    module, cls = FAMILIES[name].split(":")
    return getattr(importlib.import_module(module), cls)


def load_policy(path):
    """A saved base policy of any family (the checkpoint names its family).

    The file is checked before anything is built (:mod:`fdtorchrl.checkpoints`): its keys and their
    types, a config of the family's fields, finite weights of exactly the shapes that config gives;
    anything else is a :class:`~fdtorchrl.io.RunDirError` naming the file and the key.
    """
    from fdtorchrl.checkpoints import load_policy_file

    return load_policy_file(path)
