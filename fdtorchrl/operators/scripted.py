"""Scripted experts: MetaWorld ships one hand-written policy per task; robosuite's Lift and gym-hil's tasks get one here."""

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


#: gym-hil's vector (:mod:`fdtorchrl.envs.hil`): gripper command (0..255), pinch point, first box
_HIL_GRIP, _HIL_TCP, _HIL_BOXES = 14, slice(15, 18), 18
#: gym-hil's end-effector step (m per unit of action, :data:`fdtorchrl.envs.hil.EE_STEP`)
_HIL_STEP = 0.025


def _hil_move(target: torch.Tensor, gain: float) -> torch.Tensor:
    """The action that moves the end-effector by ``target`` (m), a step at most."""
    return (gain * target / _HIL_STEP).clamp(-1.0, 1.0)


class PickCubeExpert(Operator):
    """A scripted approach-grasp-lift policy for gym-hil's ``PandaPickCubeBase-v0`` (:mod:`fdtorchrl.envs.hil`).

    Stateless (a function of the vector observation alone): above the cube with the gripper
    open, descend until the pinch point is at the cube, close, and lift once the gripper
    command is closed. It reads the cube's position: the state observation holds it, a camera
    env's ``"privileged_state"`` too.

    Keyword Args:
        gain: fraction of the remaining distance moved per step (at most one step, 2.5 cm).
        tolerance: how close (m) the pinch point must be to the cube, in xy and in z, to grasp.
        hover: height (m) above the cube at which the gripper approaches.
    """

    def __init__(self, *, gain: float = 0.8, tolerance: float = 0.01, hover: float = 0.04):
        self.gain, self.tolerance, self.hover = gain, tolerance, hover

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(-1, obs.shape[-1])
        d = flat[:, _HIL_BOXES : _HIL_BOXES + 3] - flat[:, _HIL_TCP]  # cube minus pinch point
        closed = flat[:, _HIL_GRIP] / 255.0 > 0.5
        xy, dz = d[:, :2].norm(dim=-1), d[:, 2]
        at_cube = (xy < self.tolerance) & (dz.abs() < self.tolerance)
        holding = closed & (xy < 2 * self.tolerance) & (dz.abs() < 2 * self.tolerance)
        above = xy < self.tolerance
        target = d.clone()
        target[:, 2] = torch.where(above | at_cube, dz, dz + self.hover)
        target = torch.where(at_cube[:, None] & ~holding[:, None], torch.zeros_like(target), target)  # close in place
        move = _hil_move(target, self.gain)
        move[:, 2] = torch.where(holding, torch.ones_like(dz), move[:, 2])
        grip = torch.where(at_cube | holding, 1.0, -1.0)
        return torch.cat([move, grip[:, None]], dim=-1).reshape(*obs.shape[:-1], 4)


class ArrangeBoxesExpert(Operator):
    """A scripted pick-and-place policy for gym-hil's ``PandaArrangeBoxesBase-v0`` (:mod:`fdtorchrl.envs.hil`).

    Stateless: the box it works on is the first of the five not yet on its pad; it lifts out of
    the row, goes above that box, descends, closes, lifts to a carrying height, moves above the
    box's pad, lowers it and opens. Five boxes take 198-263 steps (20 seeded episodes) (gym-hil's episodes are 100:
    build the env with ``max_episode_steps=300``).

    Keyword Args:
        gain: fraction of the remaining distance moved per step (at most one step, 2.5 cm).
        tolerance: how close (m) the pinch point must be to a box to grasp it.
        placed: how close (m, in xy) a box must be to its pad's centre to count as placed.
        carry: the pinch point's height (m) while carrying a box or travelling between boxes.
    """

    #: the pads' centres in gym-hil's scene (``target1`` .. ``target5``), in the boxes' order
    pads = torch.tensor([[0.5, -0.3], [0.5, -0.15], [0.5, 0.0], [0.5, 0.15], [0.5, 0.3]])

    def __init__(self, *, gain: float = 0.8, tolerance: float = 0.01, placed: float = 0.012, carry: float = 0.08):
        self.gain, self.tolerance, self.placed, self.carry = gain, tolerance, placed, carry

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(-1, obs.shape[-1])
        n, rows = len(self.pads), torch.arange(flat.shape[0])
        boxes = flat[:, _HIL_BOXES : _HIL_BOXES + 3 * n].reshape(-1, n, 3)
        pads = self.pads.to(flat)
        on_pad = ((boxes[..., :2] - pads).norm(dim=-1) < self.placed) & (boxes[..., 2] < 0.03)
        current = (~on_pad).int().argmax(-1)  # the first box not placed (0 when all are: then nothing moves it)
        box, pad, tcp = boxes[rows, current], pads[current], flat[:, _HIL_TCP]
        closed = flat[:, _HIL_GRIP] / 255.0 > 0.5
        d = box - tcp
        xy, dz = d[:, :2].norm(dim=-1), d[:, 2]
        holding = closed & (xy < 2 * self.tolerance) & (dz.abs() < 2 * self.tolerance)
        at_box = (xy < self.tolerance) & (dz.abs() < self.tolerance)
        low = tcp[:, 2] < self.carry - 0.02
        # not holding: rise first, then above the box, then down to it, then close in place
        reach = d.clone()
        reach[:, :2] = torch.where((low & (xy >= self.tolerance))[:, None], torch.zeros_like(d[:, :2]), d[:, :2])
        reach[:, 2] = torch.where(xy < self.tolerance, dz, self.carry - tcp[:, 2])
        reach = torch.where(at_box[:, None], torch.zeros_like(reach), reach)
        # holding: rise to the carrying height, then above the pad, then down until the box rests
        e = pad - box[:, :2]
        over = e.norm(dim=-1) < 0.5 * self.placed
        carry = torch.zeros_like(d)
        carry[:, :2] = torch.where((low & ~over)[:, None], torch.zeros_like(e), e)
        carry[:, 2] = torch.where(over, 0.02 - box[:, 2], self.carry - tcp[:, 2])
        release = holding & over & (box[:, 2] < 0.025)
        target = torch.where(holding[:, None], carry, reach)
        grip = torch.where((holding & ~release) | (at_box & ~closed), 1.0, -1.0)
        grip = torch.where(on_pad.all(-1), -1.0, grip)
        target = torch.where(on_pad.all(-1)[:, None], torch.zeros_like(target), target)
        return torch.cat([_hil_move(target, self.gain), grip[:, None]], dim=-1).reshape(*obs.shape[:-1], 4)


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
