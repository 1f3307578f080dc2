"""Action inversion as pure tensor functions: find ``w`` with ``sample(s, w) ≈ a*``.

Every inverter takes the frozen policy, the conditioning ``cond = policy.encode(obs)``
(computed once by the caller) and the target chunks ``actions`` ``[N, H, A]``,
and returns an :class:`InversionResult`. They run backward over the policy's
time grid from ``x_K = a*`` to ``x_0 = w*`` (convention: ``x(0)`` noise,
``x(1)`` action). Pick one by name with :func:`get_inverter`; register your own
with ``@INVERTERS.register("mine")`` (any callable with the same signature).

=========================  ==================================================  =============================
name                       what it does                                        backprop through the base
=========================  ==================================================  =============================
``euler_reverse``          one explicit reverse pass                           no
``fixed_point``            per-step Picard iteration, M = 5 (paper default)   no
``anderson``               per-step Anderson acceleration, tolerance stop      no
``newton``                 per-step damped Newton (exact per-chunk Jacobians)  a Jacobian per update
``newton_typical``         ``newton``, atypical targets replaced by the best   K Jacobians per update of
                           typical one (``||w||^2/d <= 3``)                    the constrained solve
``trajectory_fixed_point`` global residual correction, k = 5                   no
``optimize``               Adam on the reconstruction loss, 20 steps           yes
``map``                    ``optimize`` from per-step FP with a N(0, I) prior   yes
``joint``                  Adam on the terminal step, per-step FP before it    one network call per Adam step
=========================  ==================================================  =============================

``joint`` is the world-action model's inverter (:mod:`fdtorchrl.inversion.joint`): its target
is the whole joint latent the family's ``inversion_target`` builds.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from fdtorchrl.inversion.common import TYPICAL_SQ_NORM, InversionResult, check_invertible
from fdtorchrl.inversion.joint import joint_inversion
from fdtorchrl.inversion.newton import newton
from fdtorchrl.inversion.per_step import anderson, euler_reverse, fixed_point
from fdtorchrl.inversion.trajectory import optimize, trajectory_fixed_point
from fdtorchrl.registry import Registry

Inverter = Callable[..., InversionResult]

#: inverters by name: ``@INVERTERS.register("mine")`` on a function of the same signature.
INVERTERS: Registry[Inverter] = Registry("inverter", name="INVERTERS")
INVERTERS.register("euler_reverse", euler_reverse)
INVERTERS.register("fixed_point", fixed_point)
INVERTERS.register("anderson", anderson)
INVERTERS.register("newton", newton)
INVERTERS.register("newton_typical", functools.partial(newton, max_noise_sq_norm=TYPICAL_SQ_NORM))  # the typical set's bound: every target it gives is typical
INVERTERS.register("trajectory_fixed_point", trajectory_fixed_point)
INVERTERS.register("optimize", optimize)
INVERTERS.register("map", functools.partial(optimize, init="fixed_point", prior_weight=1e-3, num_iters=50, lr=2e-2))
INVERTERS.register("joint", joint_inversion)


def get_inverter(name: str) -> Inverter:
    """The inverter registered as ``name``; an unknown name is one line naming the closest known ones."""
    return INVERTERS[name]


__all__ = [
    "INVERTERS",
    "InversionResult",
    "Inverter",
    "anderson",
    "check_invertible",
    "euler_reverse",
    "fixed_point",
    "get_inverter",
    "joint_inversion",
    "newton",
    "optimize",
    "trajectory_fixed_point",
]
