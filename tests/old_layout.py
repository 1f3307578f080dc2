"""Buffer checkpoints of the OLD LAYOUT (written before 2026-12-23), as fdtorchrl wrote them then, to show they still load.

The old layout was TorchRL's ``ReplayBuffer.state_dict()`` (its storage's tensors dropped on disk) with
``"fdtorchrl"`` beside it on disk; :func:`fdtorchrl.data.storage._from_torchrl_layout` reads it.
"""
from torchrl.data import ReplayBuffer

from fdtorchrl.data.buffers import DualReplayBuffer
from fdtorchrl.data.storage import buffer_state


def old_buffer_state(rb: ReplayBuffer, *, layouts: bool = True) -> dict:
    """What ``buffer_state(rb)`` returned before 2026-12-23 (``layouts=False``: before layouts were recorded)."""
    state = dict(rb.state_dict())
    state.pop("_transforms", None)
    info = buffer_state(rb)["fdtorchrl"]
    if info["dir"] is not None:
        state["_storage"] = {**state["_storage"], "_storage": {}}
        if layouts and rb.storage.initialized:
            state["fdtorchrl"] = {k: info[k] for k in ("dir", "layout", "rows", "wrapped", "sha256")}
    return state


def old_adapter_state(adapter, **kwargs) -> dict:
    """``adapter.state_dict()`` with every buffer's state in the old layout."""
    state = adapter.state_dict()
    for name, obj in adapter.stateful().items():
        if isinstance(obj, ReplayBuffer):
            state["objects"][name] = old_buffer_state(obj, **kwargs)
        elif isinstance(obj, DualReplayBuffer):
            state["objects"][name] = {"interventions": old_buffer_state(obj.interventions, **kwargs), "autonomous": old_buffer_state(obj.autonomous, **kwargs)}
    return state
