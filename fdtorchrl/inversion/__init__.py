"""Inverters (pure tensor functions, by name in :data:`INVERTERS`) and the ``ActionInversion`` transform."""

from fdtorchrl.inversion.common import InversionResult
from fdtorchrl.inversion.joint import joint_inversion
from fdtorchrl.inversion.per_step import anderson, euler_reverse, fixed_point
from fdtorchrl.inversion.solvers import INVERTERS, get_inverter
from fdtorchrl.inversion.trajectory import optimize, trajectory_fixed_point
from fdtorchrl.inversion.transform import ActionInversion

__all__ = [
    "INVERTERS",
    "ActionInversion",
    "InversionResult",
    "anderson",
    "euler_reverse",
    "fixed_point",
    "get_inverter",
    "joint_inversion",
    "optimize",
    "trajectory_fixed_point",
]
