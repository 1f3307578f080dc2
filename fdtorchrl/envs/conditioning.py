"""Task conditioning of a generalist base: a vector appended to ``"observation"`` (or its ``"state"``).

A generalist base is one policy for many tasks that sees which task it is doing
through its observation: :class:`AppendConditioning` (a TorchRL transform) appends a
fixed vector (a task one-hot of a :class:`TaskSet`, or any vector of the user's) to
``"observation"``, so the base reads it through its normal ``encode(obs)``, whatever
its family. :data:`TASK_SETS` names the task sets a base can be pretrained on
(``PretrainConfig(tasks="mt17")``), each task with its demo count and role.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from fdtorchrl import keys
from fdtorchrl.limits import closest, cut

__all__ = ["ADAPT_TASKS", "HELD_OUT_TASKS", "TASK_SETS", "AppendConditioning", "TaskSet", "task_set"]

#: the paper's twelve adaptation tasks (Table 1)
ADAPT_TASKS = (
    "assembly-v3",
    "bin-picking-v3",
    "box-close-v3",
    "coffee-pull-v3",
    "dial-turn-v3",
    "door-lock-v3",
    "hammer-v3",
    "hand-insert-v3",
    "lever-pull-v3",
    "pick-place-v3",
    "soccer-v3",
    "stick-push-v3",
)
#: the paper's five held-out tasks (Table 5)
HELD_OUT_TASKS = ("door-open-v3", "drawer-close-v3", "faucet-open-v3", "plate-slide-v3", "push-v3")


class AppendConditioning(Transform):
    """Appends ``vector`` to ``"observation"`` (on reset and step, with the spec widened to match).

    Args:
        vector: the conditioning, ``[C]`` (a task one-hot, a language embedding, ...).

    Keyword Args:
        key: the vector entry it is appended to: ``"observation"``, or
            ``("observation", "state")`` for a camera observation.

    Examples:
        >>> from fdtorchrl.envs import make_env
        >>> env = make_env("hammer-v3", max_episode_steps=5)
        >>> env.append_transform(AppendConditioning(torch.tensor([0.0, 1.0])))  # doctest: +ELLIPSIS
        TransformedEnv(...)
        >>> env.reset()["observation"].shape
        torch.Size([41])
    """

    vector: torch.Tensor  # buffers (register_buffer): their types for the type checker

    def __init__(self, vector, *, key=keys.OBS):
        super().__init__(in_keys=[key], out_keys=[key])
        vector = torch.as_tensor(vector, dtype=torch.float32)
        if vector.ndim != 1 or vector.numel() < 1 or not torch.isfinite(vector).all():
            raise ValueError(f"the conditioning must be a finite non-empty vector [C], got shape {list(vector.shape)}")
        self.register_buffer("vector", vector)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, self.vector.to(obs).expand(*obs.shape[:-1], -1)], dim=-1)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        key = self.in_keys[0]
        old = observation_spec[key]
        shape = (*old.shape[:-1], old.shape[-1] + self.vector.numel())
        observation_spec[key] = Unbounded(shape=shape, dtype=old.dtype, device=old.device)
        return observation_spec


@dataclass(frozen=True)
class TaskSet:
    """The tasks a generalist base is pretrained on, each with its scripted-demo count.

    Attributes:
        name: names the cached base.
        demos: ``{task: demos}`` in one-hot order.
        held_out: the tasks no method adapts on (evaluated to see what adapting elsewhere costs).
        train_steps: pretraining gradient steps (``PretrainConfig.train_steps=None`` takes these).
    """

    name: str
    demos: dict[str, int]
    held_out: tuple[str, ...] = ()
    train_steps: int = 10_000

    def __post_init__(self):
        bad = {t: n for t, n in self.demos.items() if not isinstance(n, int) or n < 1}
        if not self.demos or bad:
            raise ValueError(f"task set {self.name!r} needs at least one task and demos >= 1 per task, got {bad or self.demos}")
        unknown = [t for t in self.held_out if t not in self.demos]
        if unknown:
            raise ValueError(f"held-out tasks {unknown} are not in task set {self.name!r}")

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self.demos)

    def role(self, task: str) -> str:
        return "held_out" if task in self.held_out else "adapt"

    def one_hot(self, task: str) -> torch.Tensor:
        """The conditioning of ``task``: its one-hot over :attr:`tasks`."""
        if task not in self.demos:
            raise ValueError(f"task {cut(task)} is not in task set {self.name!r}; {closest(task, self.demos)}")
        vec = torch.zeros(len(self.demos))
        vec[self.tasks.index(task)] = 1.0
        return vec


# Demo counts chosen on the base's own SR (benchmarks/generalist_base.py) so that most adaptation
# tasks leave room to adapt and the held-out tasks are nearly saturated: sharing data lifts every task.
_MT17_DEMOS = {
    "assembly-v3": 5,
    "bin-picking-v3": 3,
    "box-close-v3": 5,
    "coffee-pull-v3": 2,
    "dial-turn-v3": 5,
    "door-lock-v3": 2,
    "hammer-v3": 2,
    "hand-insert-v3": 5,
    "lever-pull-v3": 5,
    "pick-place-v3": 5,
    "soccer-v3": 5,
    "stick-push-v3": 2,
    **dict.fromkeys(HELD_OUT_TASKS, 20),
}
TASK_SETS: dict[str, TaskSet] = {"mt17": TaskSet("mt17", _MT17_DEMOS, held_out=HELD_OUT_TASKS)}


def task_set(spec: str) -> TaskSet:
    """The task set ``spec`` names: a key of :data:`TASK_SETS`, or ``"task:demos,task:demos,..."``."""
    if spec in TASK_SETS:
        return TASK_SETS[spec]
    if ":" not in spec:
        raise ValueError(f"tasks must name a task set {sorted(TASK_SETS)} or spell 'task:demos,task:demos', got {spec!r}")
    demos = {}
    for part in spec.split(","):
        task, _, count = part.partition(":")
        try:
            demos[task.strip()] = int(count)
        except ValueError:
            raise ValueError(f"tasks entry {part!r} must be 'task:demos' with an integer count") from None
    return TaskSet("custom-" + _short_hash(spec), demos)


def _short_hash(text: str) -> str:
    import hashlib

    return hashlib.sha1(text.encode()).hexdigest()[:8]
