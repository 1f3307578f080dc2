"""Scripted experts: MetaWorld ships one hand-written policy per task."""
from __future__ import annotations

import importlib

import numpy as np
import torch

from fdtorchrl.operators.base import Operator


class MetaWorldExpert(Operator):
    """MetaWorld's scripted policy for ``task`` as an operator (batched over envs).

    Args:
        task: MetaWorld v3 task name, e.g. ``"assembly-v3"``.
    """

    def __init__(self, task: str):
        try:
            policies = importlib.import_module("metaworld.policies")
        except ImportError as err:  # pragma: no cover - depends on the install
            raise ImportError("MetaWorldExpert needs the package 'metaworld' (`pip install metaworld`)") from err
        if task not in policies.ENV_POLICY_MAP:
            raise ValueError(f"MetaWorld has no scripted policy for task {task!r}; known: {sorted(policies.ENV_POLICY_MAP)}")
        self.task = task
        self._policy = policies.ENV_POLICY_MAP[task]()

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(-1, obs.shape[-1]).detach().cpu().double().numpy()
        actions = np.stack([self._policy.get_action(o) for o in flat]).astype(np.float32)
        return torch.from_numpy(actions).reshape(*obs.shape[:-1], -1).clamp(-1.0, 1.0)
