"""Base policies: the contract, the families by name (``--base.family``), and steering."""

from __future__ import annotations

from fdtorchrl.checkpoints import load_policy_file
from fdtorchrl.policies.base import GenerativePolicy, NonInvertibleSamplerError
from fdtorchrl.policies.diffusion import DDIMPolicy
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.policies.steered import ChunkExecutor, SteeredPolicy
from fdtorchrl.policies.world_action import WorldActionConfig, WorldActionModel
from fdtorchrl.registry import Registry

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
    "own_family",
    "load_policy",
]


def _check_family(name: str, cls) -> None:
    if not (isinstance(cls, type) and issubclass(cls, GenerativePolicy)):
        raise TypeError(f"base-policy family {name!r} must be a GenerativePolicy subclass, got {cls!r}")


#: base-policy families by name (``@FAMILIES.register("mine")`` on a
#: :class:`~fdtorchrl.policies.base.GenerativePolicy` subclass). ``own=False`` marks an adapter of
#: another library's checkpoints (LeRobot's, loaded with ``from_pretrained``): it is never
#: pretrained here, and a run directory names it rather than copying it.
FAMILIES: Registry[type] = Registry("base-policy family", check=_check_family, name="FAMILIES")
FAMILIES.register("flow_matching", FlowMatchingPolicy, own=True)
FAMILIES.register("ddim", DDIMPolicy, own=True)
FAMILIES.register("wam", WorldActionModel, own=True)
FAMILIES.register("pixel_flow_matching", "fdtorchrl.policies.pixels:PixelFlowMatchingPolicy", own=True)
for _name in ("pi0", "pi05", "smolvla"):  # LeRobot's flow-matching VLAs (Python >= 3.12, the [lerobot] extra)
    FAMILIES.register(f"lerobot_{_name}", "fdtorchrl.policies.lerobot:LeRobotFlowPolicy", own=False)
FAMILIES.register("lerobot_diffusion", "fdtorchrl.policies.lerobot:LeRobotDiffusionPolicy", own=False)


def get_family(name: str) -> type:
    """The policy class registered as ``name`` in :data:`FAMILIES`."""
    return FAMILIES[name]


def own_family(name: str) -> bool:
    """Whether ``name`` is a registered family of this library's own checkpoints (pretrained here, copied into a run directory)."""
    return name in FAMILIES and FAMILIES.meta(name).get("own", True)


def load_policy(path):
    """A saved base policy of any family (the checkpoint names its family).

    The file is checked before anything is built (:mod:`fdtorchrl.checkpoints`): its keys and their
    types, a config of the family's fields, finite weights of exactly the shapes that config gives;
    anything else is a :class:`~fdtorchrl.io.RunDirError` naming the file and the key.
    """
    return load_policy_file(path, family=get_family)
