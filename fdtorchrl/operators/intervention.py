"""The policy that runs during adaptation: the deployed policy with an operator who may take over."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from fdtorchrl import keys
from fdtorchrl.operators.base import Gate, Operator
from fdtorchrl.policies.steered import ChunkExecutor


class InterventionPolicy(TensorDictModuleBase):
    """Deploy ``executor``; where ``gate`` fires, the operator acts for ``takeover_steps`` steps.

    Every step writes ``"proposed_action"`` (the policy's action), ``"expert_action"``
    (the operator's) and ``"intervened"``; ``"action"`` is the expert's where
    intervened. When the operator hands back, the executor replans from the
    current state.

    Args:
        executor: the deployed policy (:class:`~fdtorchrl.policies.steered.ChunkExecutor`).
        operator: who acts on a takeover.
        gate: when to take over.

    Keyword Args:
        takeover_steps: steps the operator keeps control (``None``: until the episode ends).
    """

    def __init__(self, executor: ChunkExecutor, operator: Operator, gate: Gate, *, takeover_steps: int | None):
        super().__init__()
        if takeover_steps is not None and takeover_steps < 1:
            raise ValueError(f"takeover_steps must be >= 1 or None, got {takeover_steps}")
        self.executor = executor
        self.operator = operator
        self.gate = gate
        self.takeover_steps = takeover_steps
        self.in_keys = [keys.OBS, keys.STEP_COUNT]
        self.out_keys = [keys.ACTION, keys.NOISE, keys.CHUNK_START, keys.PROPOSED_ACTION, keys.EXPERT_ACTION, keys.INTERVENED]
        self._left: torch.Tensor | None = None

    def reset_state(self) -> None:
        self.executor.reset_state()
        self._left = None

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size[0]
        started = td.get(keys.STEP_COUNT).reshape(n) == 0
        if self._left is None or self._left.shape[0] != n:
            self._left = torch.zeros(n, dtype=torch.long)
            started = torch.ones(n, dtype=torch.bool)
        if started.any():
            self._left[started] = 0
            self.operator.reset(started)
            self.gate.reset(started)
        td = self.executor(td)
        proposed = td.get(keys.ACTION)
        expert = self.operator.act(td.get(keys.OBS)).to(proposed)
        td.set(keys.PROPOSED_ACTION, proposed)
        td.set(keys.EXPERT_ACTION, expert)
        take = self.gate(td) & (self._left == 0)
        self._left[take] = self.takeover_steps if self.takeover_steps is not None else torch.iinfo(torch.long).max
        intervened = self._left > 0
        self._left[intervened] -= 1
        self.executor.replan(intervened)  # hand-back (or takeover) restarts the policy from the current state
        td.set(keys.ACTION, torch.where(intervened[:, None], expert, proposed))
        td.set(keys.INTERVENED, intervened[:, None])
        return td
