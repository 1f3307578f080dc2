"""A generalist base on many tasks: evaluate any deployed policy on each task of its task set.

The base and its adapted policies see the task through the conditioning the task's env
appends (:func:`fdtorchrl.experiment.task_env`); evaluating on a held-out task is the same
:class:`~fdtorchrl.evaluation.Evaluation` on that task's env, so what adapting on one task
does to the others is measured on the same fixed initial states as the adapted task.
"""

from __future__ import annotations

import gc

import torch

from fdtorchrl.collection import generators_kept
from fdtorchrl.evaluation import Evaluation
from fdtorchrl.experiment import ExperimentConfig, task_env
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import SteeredPolicy
from fdtorchrl.randomness import reseed

__all__ = ["base_actor", "evaluate_tasks", "task_evaluation"]


def base_actor(base: GenerativePolicy, seed: int) -> SteeredPolicy:
    """The frozen base deployed as a session deploys it: N(0, I) noise from a generator seeded ``seed``."""
    return SteeredPolicy(base, StandardNormalNoise(base.noise_shape, generator=torch.Generator().manual_seed(seed)))


def task_evaluation(cfg: ExperimentConfig, base: GenerativePolicy, task: str, *, episodes: int | None = None, seed: int | None = None) -> Evaluation:
    """The :class:`Evaluation` of ``task``'s env (conditioned for ``cfg``'s base), ``cfg``'s episodes and seed unless given."""
    return Evaluation(
        task_env(cfg, task),
        base,
        episodes=episodes or cfg.eval_episodes,
        seed=cfg.eval_seed if seed is None else seed,
        execute_steps=cfg.execute_steps,
        max_steps=cfg.max_episode_steps,
    )


def evaluate_tasks(
    cfg: ExperimentConfig,
    base: GenerativePolicy,
    tasks,
    actor=None,
    *,
    episodes: int | None = None,
    seed: int | None = None,
) -> dict[str, list[bool]]:
    """Each task's evaluation successes of ``actor`` (default: the frozen base, :func:`base_actor`), one env at a time.

    Every task starts from the same random state: the policy's generators
    (:func:`~fdtorchrl.randomness.reseed`, the first one with the evaluation's seed, as the
    frozen base's is) and torch's global one are seeded per task, and put back afterwards.
    A task's result therefore does not depend on which tasks were evaluated before it, and
    an actor that leaves the base's N(0, I) draw alone (a closed prior-preserving gate)
    gets exactly the frozen base's draws.
    """
    out = {}
    for task in tasks:
        evaluation = task_evaluation(cfg, base, task, episodes=episodes, seed=seed)
        try:
            policy = actor if actor is not None else base_actor(base, evaluation.seed)
            with generators_kept(policy):
                torch.manual_seed(evaluation.seed)
                reseed(policy, evaluation.seed)
                out[task] = list(evaluation.run(policy).successes)
        finally:
            evaluation.close()
            del evaluation
            gc.collect()  # a closed batch of MetaWorld envs sits in reference cycles: ~30 MB per env until collected
    return out
