"""Where the networks run: one ``device`` setting, with the envs, buffers and files on the CPU.

The data path crosses devices at three places only, and nowhere else:

- deployment: :class:`OnDevice` wraps the adapter's chunk policy (base + noise source, or
  residual, or SAC actor) and moves the observation in and the chunk and noise out;
- training: each adapter moves its sampled batch to :attr:`Adapter.device
  <fdtorchrl.algorithms.base.Adapter.device>` before the loss;
- inversion: :class:`~fdtorchrl.inversion.transform.ActionInversion` inverts on the base's
  device and writes the targets back where the corrections live.

Every random draw of the library is made by a CPU :class:`torch.Generator` and then moved,
so a session draws the same noise on any device. Envs, replay buffers (memory-mapped),
checkpoints and exports stay on the CPU. TorchRL's collector can move a whole policy
(``policy_device``), but the deployed policy also holds the operator and the gate, which
read the env's CPU tensors (a scripted expert steps NumPy): only the networks move here.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

CPU = torch.device("cpu")


def check_device(name: str) -> torch.device:
    """``torch.device(name)``, or a one-line ``ValueError`` for a name torch does not parse or a device this machine lacks."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:<index>', got {name!r} ({err})") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} asked for, but torch.cuda.is_available() is False on this machine (torch {torch.__version__})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r} asked for, but this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif device.type not in ("cpu", "mps"):
        raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:<index>' or 'mps', got {name!r}")
    return device


def module_device(module: nn.Module) -> torch.device:
    """The device of ``module``'s first parameter or buffer (the CPU for a module with none)."""
    for t in module.parameters():
        return t.device
    for t in module.buffers():
        return t.device
    return CPU


class OnDevice(TensorDictModuleBase):
    """Runs ``module`` on ``device``: its ``in_keys`` are moved there, its ``out_keys`` back to the caller's device.

    Args:
        module: a TensorDict module (e.g. a :class:`~fdtorchrl.policies.steered.SteeredPolicy`).
        device: where it runs.
    """

    def __init__(self, module: TensorDictModuleBase, device: torch.device | str):
        super().__init__()
        self.module, self.device = module, torch.device(device)
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        home = td.get(self.in_keys[0]).device
        out = self.module(td.select(*self.in_keys).to(self.device))
        for key in self.out_keys:
            td.set(key, out.get(key).to(home))
        return td


def on_device(module: TensorDictModuleBase, device: torch.device | str) -> TensorDictModuleBase:
    """``module`` itself on the CPU (nothing to cross), else :class:`OnDevice`."""
    return module if torch.device(device) == CPU else OnDevice(module, device)


def to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor in its dicts, lists and tuples moved to the CPU (for files)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj
