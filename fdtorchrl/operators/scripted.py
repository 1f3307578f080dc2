"""Scripted experts: MetaWorld ships one hand-written policy per task; robosuite's Lift gets one here."""

from __future__ import annotations

import importlib

import numpy as np
import torch

from fdtorchrl.bounds import ActionBounds
from fdtorchrl.limits import closest, cut
from fdtorchrl.operators.base import Operator

#: the action space MetaWorld's envs and :class:`~fdtorchrl.envs.robosuite.RobosuiteLift` declare (the
#: experts' own, until :meth:`~fdtorchrl.operators.base.Operator.set_bounds` passes the env's): (dx, dy, dz, gripper) in [-1, 1]
NATIVE_BOUNDS = ActionBounds.box(-1.0, 1.0, 4)


class MetaWorldExpert(Operator):
    """MetaWorld's scripted policy for ``task`` as an operator (batched over envs).

    Its actions are clamped to the env's action bounds (:meth:`set_bounds`; MetaWorld's own,
    :data:`NATIVE_BOUNDS`, until then).

    Args:
        task: MetaWorld v3 task name, e.g. ``"assembly-v3"``.
    """

    bounds = NATIVE_BOUNDS

    def __init__(self, task: str):
        try:
            policies = importlib.import_module("metaworld.policies")
        except ImportError as err:  # pragma: no cover - depends on the install
            raise ImportError("MetaWorldExpert needs the package 'metaworld' (`pip install metaworld`)") from err
        if task not in policies.ENV_POLICY_MAP:
            listed_by = "fdtorchrl.envs.metaworld.metaworld_task_names()"
            raise ValueError(f"MetaWorld has no scripted policy for task {cut(task)}; {closest(task, policies.ENV_POLICY_MAP, listed_by=listed_by)}")
        self.task = task
        self._policy = policies.ENV_POLICY_MAP[task]()

    #: MetaWorld's observation size; what follows it (a generalist's task conditioning) is not the expert's
    obs_dim = 39

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(-1, obs.shape[-1])[:, : self.obs_dim].detach().cpu().double().numpy()
        actions = np.stack([self._policy.get_action(o) for o in flat]).astype(np.float32)
        return self.bounds.clamp(torch.from_numpy(actions).reshape(*obs.shape[:-1], -1))

    def set_bounds(self, bounds: ActionBounds) -> None:
        if bounds.dim != NATIVE_BOUNDS.dim:
            raise ValueError(f"MetaWorld's expert for {self.task!r} commands {NATIVE_BOUNDS.dim} dims; the env's action has {bounds.dim} ({bounds})")
        self.bounds = bounds


class LiftExpert(Operator):
    """A scripted approach-grasp-lift policy for :class:`~fdtorchrl.envs.robosuite.RobosuiteLift`.

    Stateless (a function of the observation alone, so it can label any state):
    above the cube with the gripper open, descend, close on the cube, and lift once
    the fingers have stopped closing. Succeeds in every one of 30 seeded episodes
    here, in ~40 steps (``tests/test_envs.py`` checks a few). Its motion saturates at the env's
    action bounds (:meth:`set_bounds`; :data:`NATIVE_BOUNDS` until then), the gripper commands are
    its last dim's ends (closed: ``high``, open: ``low``), and lifting is the top of dim 2.

    Keyword Args:
        gain: proportional gain from position error (m) to action (the controller maps 1 to 5 cm).
        tolerance: how close (m) the gripper must be to the cube, per axis group, to grasp.
        hover: height (m) above the cube at which the gripper approaches.
    """

    bounds = NATIVE_BOUNDS

    def __init__(self, *, gain: float = 10.0, tolerance: float = 0.01, hover: float = 0.05):
        self.gain, self.tolerance, self.hover = gain, tolerance, hover

    def set_bounds(self, bounds: ActionBounds) -> None:
        if bounds.dim != 4:
            raise ValueError(f"LiftExpert commands (dx, dy, dz, gripper), 4 dims; the env's action has {bounds.dim} ({bounds})")
        self.bounds = bounds

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(-1, obs.shape[-1])
        d = flat[:, 14:17]  # cube minus gripper
        width = flat[:, 3] - flat[:, 4]
        settled = flat[:, 5:7].abs().amax(-1) < 0.01
        xy = d[:, :2].norm(dim=-1)
        at_cube = (xy < self.tolerance) & (d[:, 2].abs() < self.tolerance)
        holding = at_cube & (width < 0.07) & settled
        descend = ~at_cube & ((xy < self.tolerance) | ((xy < 2 * self.tolerance) & (d[:, 2] > -0.03)))
        target = d.clone()
        target[:, 2] = torch.where(descend | at_cube, d[:, 2], d[:, 2] + self.hover)
        low, high = self.bounds.low.to(flat.dtype), self.bounds.high.to(flat.dtype)
        move = (self.gain * target).clamp(low[:3], high[:3])
        move[:, 2] = torch.where(holding, high[2].expand_as(move[:, 2]), move[:, 2])
        grip = torch.where(at_cube, high[3], low[3])
        action = self.bounds.clamp(torch.cat([move, grip[:, None]], dim=-1))
        return action.reshape(*obs.shape[:-1], 4)


def scripted_expert(task: str) -> Operator:
    """The scripted expert of ``task``: the ``expert`` it was registered with in
    :data:`~fdtorchrl.envs.tasks.ENVS` (robosuite's Lift: :class:`LiftExpert`), else MetaWorld's."""
    from fdtorchrl.envs.tasks import ENVS

    if task not in ENVS:
        return MetaWorldExpert(task)
    expert = ENVS.meta(task).get("expert")
    if expert is None:
        raise ValueError(f"env {task!r} was registered without a scripted expert: register it with expert=, or pass operator= (and base_path=: pretraining needs demos)")
    if isinstance(expert, str):
        module, _, name = expert.partition(":")
        expert = getattr(importlib.import_module(module), name)
    return expert()
