"""fdtorchrl: adapt a frozen generative robot policy from human interventions in its noise space (FlowDAgger).

What a recipe needs, by name::

    from fdtorchrl import ExperimentConfig, from_cli, run

    run(from_cli(ExperimentConfig(), ["--task", "hammer-v3", "--algo.lr", "3e-4"]))

Each name is imported from its module on first use, so ``import fdtorchrl`` stays
cheap and optional packages (robosuite, pynput, wandb) load only where they are used.
The subpackages (``fdtorchrl.policies``, ``.inversion``, ``.data``, ``.operators``,
``.modules``, ``.objectives``, ``.algorithms``, ``.envs``) export their own public names.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):  # headless: MuJoCo reads it at its first import
    os.environ["MUJOCO_GL"] = "egl"  # Mesa's EGL renders the task envs' cameras offscreen (fdtorchrl.envs.cameras)

from fdtorchrl import keys

#: public name -> the module that defines it.
_EXPORTS = {
    # the experiment and its session
    "ExperimentConfig": "fdtorchrl.experiment",
    "lift_config": "fdtorchrl.experiment",
    "run": "fdtorchrl.session",
    "resume": "fdtorchrl.session",
    "format_summary": "fdtorchrl.experiment",
    "Session": "fdtorchrl.session",
    "from_cli": "fdtorchrl.cli",
    "apply_overrides": "fdtorchrl.cli",
    # algorithms
    "ALGORITHMS": "fdtorchrl.algorithms",
    "Adapter": "fdtorchrl.algorithms",
    "build": "fdtorchrl.algorithms",
    "make_config": "fdtorchrl.algorithms",
    "register": "fdtorchrl.algorithms",
    # base policies and steering
    "GenerativePolicy": "fdtorchrl.policies",
    "SteeredPolicy": "fdtorchrl.policies",
    "FAMILIES": "fdtorchrl.policies",
    "load_policy": "fdtorchrl.policies",
    "PretrainConfig": "fdtorchrl.pretrain",
    "load_or_pretrain": "fdtorchrl.pretrain",
    # inversion, data, operators, envs, runs
    "ActionInversion": "fdtorchrl.inversion",
    "INVERTERS": "fdtorchrl.inversion",
    "DualReplayBuffer": "fdtorchrl.data",
    "Operator": "fdtorchrl.operators",
    "Gate": "fdtorchrl.operators",
    "InterventionPolicy": "fdtorchrl.operators",
    "scripted_expert": "fdtorchrl.operators",
    "make_env": "fdtorchrl.envs",
    "load_run": "fdtorchrl.runs",
}

__all__ = ["keys", *_EXPORTS]  # pyright: ignore[reportUnsupportedDunderAll] - built from _EXPORTS; type checkers read the `X as X` re-exports below


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'fdtorchrl' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # what static tools and IDEs see (`X as X`: a re-export, also for type checkers of code that uses fdtorchrl)
    from fdtorchrl.algorithms import ALGORITHMS as ALGORITHMS, Adapter as Adapter, build as build, make_config as make_config, register as register
    from fdtorchrl.cli import apply_overrides as apply_overrides, from_cli as from_cli
    from fdtorchrl.data import DualReplayBuffer as DualReplayBuffer
    from fdtorchrl.envs import make_env as make_env
    from fdtorchrl.experiment import ExperimentConfig as ExperimentConfig, format_summary as format_summary, lift_config as lift_config
    from fdtorchrl.inversion import INVERTERS as INVERTERS, ActionInversion as ActionInversion
    from fdtorchrl.operators import Gate as Gate, InterventionPolicy as InterventionPolicy, Operator as Operator, scripted_expert as scripted_expert
    from fdtorchrl.policies import FAMILIES as FAMILIES, GenerativePolicy as GenerativePolicy, SteeredPolicy as SteeredPolicy, load_policy as load_policy
    from fdtorchrl.pretrain import PretrainConfig as PretrainConfig, load_or_pretrain as load_or_pretrain
    from fdtorchrl.runs import load_run as load_run
    from fdtorchrl.session import Session as Session, resume as resume, run as run
