"""The policy that runs during adaptation: the deployed policy with an operator who may take over."""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.operators.base import Gate, Operator
from fdtorchrl.policies.steered import ChunkExecutor
from fdtorchrl.randomness import generators


def operator_view(td: TensorDictBase):
    """What an operator acts on: the simulator's full state (``"privileged_state"``) where the env reports
    one (a pixel env's scripted teacher reads the state the policy does not), else the observation."""
    privileged = td.get(keys.PRIVILEGED, None)
    return privileged if privileged is not None else td.get(keys.OBS)


class InterventionPolicy(TensorDictModuleBase):
    """Deploy ``executor``; where ``gate`` fires, the operator acts for ``takeover_steps`` steps.

    Every step writes ``"proposed_action"`` (the policy's action), ``"expert_action"``
    (the operator's), ``"intervened"`` and ``"timestamp"``; ``"action"`` is the expert's where
    intervened. The steps the operator still holds control for are per-env state in the
    tensordict (``"takeover_left"``), like the executor's. The operator's actions are checked here, where they enter: a wrong
    shape, a NaN / inf or an action outside ``bounds`` raises a ``ValueError``
    naming the env, the value and the dim, before the step runs. When the operator hands back, the executor replans from the
    current state.

    Args:
        executor: the deployed policy (:class:`~fdtorchrl.policies.steered.ChunkExecutor`).
        operator: who acts on a takeover.
        gate: when to take over.

    Keyword Args:
        takeover_steps: steps the operator keeps control (``None``: until the gate's
            :meth:`~fdtorchrl.operators.base.Gate.release` or the episode's end).
        bounds: the operator's actions must lie in these (:class:`~fdtorchrl.bounds.ActionBounds`, the env's action
            spec's: the session passes them; ``None``: only finite values are checked); the gate gets them too
            (:meth:`~fdtorchrl.operators.base.Gate.set_bounds`).
        clock: wall-clock source of ``"timestamp"``.
    """

    def __init__(self, executor: ChunkExecutor, operator: Operator, gate: Gate, *, takeover_steps: int | None, bounds: ActionBounds | None = None, clock=time.time):
        super().__init__()
        if takeover_steps is not None and takeover_steps < 1:
            raise ValueError(f"takeover_steps must be >= 1 or None, got {takeover_steps}")
        self.executor = executor
        self.operator = operator
        self.gate = gate
        self.takeover_steps = takeover_steps
        self.bounds = bounds
        self.clock = clock
        if bounds is not None and gate is not operator:  # a device or an imperfect operator is its own gate: its set_bounds had them
            gate.set_bounds(bounds)
        self.in_keys = [*executor.in_keys, keys.TAKEOVER_LEFT]
        self.out_keys = [*executor.out_keys, keys.PROPOSED_ACTION, keys.EXPERT_ACTION, keys.INTERVENED, keys.TIMESTAMP, keys.TAKEOVER_LEFT]

    def generators(self) -> list[torch.Generator]:
        """The executor's generators, then the gate's and the operator's (:mod:`fdtorchrl.randomness`)."""
        return generators(self.executor, self.gate, self.operator)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        started = td.get(keys.STEP_COUNT).reshape(n) == 0
        left = td.get(keys.TAKEOVER_LEFT, None)
        if left is None:  # no state carried yet: every env starts here
            left, started = torch.zeros(n, dtype=torch.long), torch.ones(n, dtype=torch.bool)
        left = torch.where(started, 0, left.reshape(n).long())
        if started.any():
            self.operator.reset(started)
            if self.gate is not self.operator:  # a device or a replay is both: reset it once
                self.gate.reset(started)
        td = self.executor(td)
        proposed = td.get(keys.ACTION)
        expert = self.operator.act(operator_view(td))
        self._check(expert, proposed)
        expert = expert.to(proposed)
        td.set(keys.PROPOSED_ACTION, proposed)
        td.set(keys.EXPERT_ACTION, expert)
        td.set(keys.TIMESTAMP, torch.full((n,), self.clock(), dtype=torch.float64))
        intervened, left = control_step(self.gate, td, left, self.takeover_steps)
        self.executor.replan(td, intervened)  # hand-back (or takeover) restarts the policy from the current state
        td.set(keys.ACTION, torch.where(intervened[:, None], expert, proposed))
        td.set(keys.INTERVENED, intervened[:, None])
        td.set(keys.TAKEOVER_LEFT, left[:, None])
        return td

    def _check(self, expert: torch.Tensor, proposed: torch.Tensor) -> None:
        check_operator_actions(type(self.operator).__name__, expert, proposed, self.bounds)


def control_step(gate: Gate, td: TensorDictBase, left: torch.Tensor, takeover_steps: int | None) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of who holds control: ``(intervened [B], steps left after this one [B])``.

    ``left`` ``[B]`` is how many steps the operator still holds control for (0: the policy has it).
    Where the operator holds it, the gate's :meth:`~fdtorchrl.operators.base.Gate.release` hands it back
    now; where the policy holds it, the gate may take over, for ``takeover_steps`` steps (``None``:
    until a release or the episode's end). ``td`` is what the gate reads (see :class:`Gate`).
    """
    left = torch.where(gate.release(td) & (left > 0), 0, left)
    take = gate(td) & (left == 0)
    left = torch.where(take, takeover_steps if takeover_steps is not None else torch.iinfo(torch.long).max, left)
    intervened = left > 0
    return intervened, left - intervened.long()


def check_operator_actions(name: str, expert, proposed: torch.Tensor, bounds: ActionBounds | None) -> None:
    """Raise a one-line ``ValueError`` unless ``expert`` is a float tensor of ``proposed``'s shape ``[B, A]``,
    finite and inside ``bounds`` (:class:`~fdtorchrl.bounds.ActionBounds`; ``None``: finite is enough); ``name`` says whose it is."""
    if not isinstance(expert, torch.Tensor) or expert.shape != proposed.shape:
        shape = list(expert.shape) if isinstance(expert, torch.Tensor) else type(expert).__name__
        raise ValueError(f"{name}.act returned {shape}, expected a tensor of shape [B, A] = {list(proposed.shape)}")
    if not expert.is_floating_point():
        raise ValueError(f"{name}.act returned dtype {expert.dtype}, expected a floating dtype")
    bounds = bounds if bounds is not None else ActionBounds.unbounded(proposed.shape[-1])
    if expert.shape[-1] != bounds.dim:
        raise ValueError(f"{name}.act returned actions of {expert.shape[-1]} dims, expected {bounds.dim}: the env's bounds are {bounds}")
    bad = ~bounds.contains(expert)
    if bad.any():
        b = int(bad.nonzero()[0, 0])
        raise ValueError(f"{name}.act returned {expert[b].tolist()} for env {b} ({bounds.problem(expert[b])}), expected finite actions in {bounds}")
