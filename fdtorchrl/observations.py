"""What an observation is: a vector, or a TensorDict of named entries.

``td["observation"]`` is either

* a float tensor ``[*B, D]``: one vector (MetaWorld's 39-d state, a generalist's state with
  its task one-hot), the one-key case; or
* a TensorDict of batch ``[*B]`` whose entries are named after LeRobot's features, with the
  ``observation.`` prefix dropped and dots as nesting:

  ========================================  ==========================================  =================================
  fdtorchrl key                             LeRobot feature                             value
  ========================================  ==========================================  =================================
  ``("observation", "state")``              ``observation.state``                       float32 ``[*B, S]``
  ``("observation", "images", camera)``     ``observation.images.<camera>``             uint8 ``[*B, 3, H, W]`` in 0..255
  ``("observation", "environment_state")``  ``observation.environment_state``           float32 ``[*B, E]``
  ``("observation", "task")``               ``task``                                    one ``str`` per sample
  ========================================  ==========================================  =================================

  TorchRL's names map in the same way: a ``"pixels"`` entry is ``("observation", "images", "pixels")``
  and the vector ``"observation"`` beside it is ``("observation", "state")``
  (:func:`torchrl_names`). The language instruction lives inside the observation, so that
  everything that carries ``"observation"`` carries it too.

Images stay uint8 wherever they are carried or stored (4x smaller than float32); a base converts
them to floats inside its encoder. The simulator's full state, which a scripted teacher reads and the
policy never does, is ``"privileged_state"`` beside the observation, not inside it.

An env declares its observation with its specs (``env.full_observation_spec["observation"]``, a
``Composite`` for a dict); a base declares what it reads as :attr:`~fdtorchrl.policies.base.GenerativePolicy.observation_spec`.
:func:`check_observation` compares a value with a spec and names the first problem.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, TensorSpec

from fdtorchrl import keys

Observation = torch.Tensor | TensorDictBase


def is_dict(obs) -> bool:
    """True for a multi-modal observation (a TensorDict), False for a vector."""
    return isinstance(obs, TensorDictBase)


def batch_shape(obs: Observation) -> torch.Size:
    """The batch dims of an observation: all but the last of a vector, a TensorDict's ``batch_size``."""
    return obs.batch_size if is_dict(obs) else obs.shape[:-1]


def flatten_batch(obs: Observation, batch_dims: int) -> Observation:
    """``obs`` with its ``batch_dims`` leading dims flattened into one."""
    if is_dict(obs):
        return obs.reshape(-1) if batch_dims != 1 else obs
    return obs.reshape(-1, *obs.shape[batch_dims:])


def leaves(obs: Observation) -> dict:
    """The tensors of an observation by key (``"observation"`` for a vector; nested keys for a dict; strings left out)."""
    if not is_dict(obs):
        return {keys.OBS: obs}
    return {key: value for key, value in obs.items(include_nested=True, leaves_only=True) if isinstance(value, torch.Tensor)}


def finite_rows(obs: Observation) -> torch.Tensor:
    """``[N]`` bool for a ``[N]`` observation: every float entry of the row is finite (integer images always are)."""
    n = batch_shape(obs)[0]
    ok = torch.ones(n, dtype=torch.bool)
    for value in leaves(obs).values():
        if value.is_floating_point():
            ok &= torch.isfinite(value[:, None] if value.ndim == 1 else value.flatten(1)).all(1)  # not reshape(n, -1): ambiguous for n = 0
    return ok


def stored(obs: Observation) -> Observation:
    """Detached, float entries as float32, integer entries (images) as they are: what a buffer keeps."""

    def cast(x: torch.Tensor) -> torch.Tensor:
        x = x.detach()
        return x.to(torch.float32) if x.is_floating_point() else x

    if is_dict(obs):
        return obs.apply(cast)
    return cast(obs)


def nbytes(obs: Observation) -> int:
    """Bytes of an observation's tensors."""
    return sum(v.numel() * v.element_size() for v in leaves(obs).values())


def obs_dim(spec: TensorSpec) -> int | None:
    """The size of a vector observation's (unbatched) spec; ``None`` for a dict (a ``Composite``)."""
    return None if isinstance(spec, Composite) else int(spec.shape[-1])


def describe(spec: TensorSpec, batch_dims: int = 0) -> str:
    """A spec in words: ``float32 [39]``, or ``{state: float32 [4], images.corner: uint8 [3, 64, 64]}``."""
    if not isinstance(spec, Composite):
        return f"{str(spec.dtype).removeprefix('torch.')} {list(spec.shape[batch_dims:])}"
    parts = [f"{_name(k)}: {describe(v, batch_dims)}" for k, v in spec.items(include_nested=True, leaves_only=True)]
    return "{" + ", ".join(parts) + "}"


def _name(key) -> str:
    return ".".join(key) if isinstance(key, tuple) else str(key)


def is_image_key(key) -> bool:
    """True for ``("images", camera)`` (and a key nested under ``"images"``)."""
    return isinstance(key, tuple) and len(key) >= 2 and key[0] == keys.IMAGES


def check_observation(obs, spec: TensorSpec, *, name: str = "observation", batch_dims: int | None = None, values: bool = True) -> None:
    """Raise one ``ValueError`` naming the key and what was expected unless ``obs`` fits ``spec`` (unbatched).

    Checked: a vector or a TensorDict as the spec says; every key of the spec present, with its
    dtype and per-sample shape; images uint8 ``[3, H, W]`` (an HWC image, a float image, another size
    named as such); with ``values``, no NaN or inf in any float entry. Keys the spec does not name are allowed.
    """
    if isinstance(spec, Composite):
        if not is_dict(obs):
            raise ValueError(f"{name} is {_what(obs)}, expected a TensorDict {describe(spec)}")
        nb = obs.batch_dims if batch_dims is None else batch_dims
        for key, leaf in spec.items(include_nested=True, leaves_only=True):
            value = obs.get(key, None)
            label = f"{name}[{_name(key)!r}]"
            if value is None:
                raise ValueError(f"{label} is missing (the observation holds {sorted(_name(k) for k in obs.keys(True, True))}), expected {describe(leaf)}")
            _check_leaf(value, leaf, label, nb, image=is_image_key(key), values=values)
        return
    if is_dict(obs):
        raise ValueError(f"{name} is a TensorDict of {sorted(_name(k) for k in obs.keys(True, True))}, expected a vector {describe(spec)}")
    nb = (obs.ndim - len(spec.shape)) if batch_dims is None and isinstance(obs, torch.Tensor) else (batch_dims or 0)
    _check_leaf(obs, spec, name, nb, image=False, values=values)


def _what(value) -> str:
    if isinstance(value, torch.Tensor):
        return f"a {str(value.dtype).removeprefix('torch.')} tensor of shape {list(value.shape)}"
    return f"a {type(value).__name__}"


def _check_leaf(value, spec: TensorSpec, label: str, batch_dims: int, *, image: bool, values: bool = True) -> None:
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{label} is {_what(value)}, expected a torch tensor {describe(spec)}")
    shape, want = list(value.shape[batch_dims:]), list(spec.shape)
    if image:
        if len(shape) == 3 and shape[-1] == 3 and shape[0] != 3 and shape[:2] == want[1:]:
            raise ValueError(f"{label} has shape {shape} (HWC), expected CHW {want}: permute it, e.g. with torchrl.envs.ToTensorImage or .permute(2, 0, 1)")
        if value.is_floating_point():
            scale = "in [0, 255]" if value.numel() and float(value.max()) > 1.0 else "in [0, 1]"
            raise ValueError(f"{label} is a {str(value.dtype).removeprefix('torch.')} image {scale}, expected uint8 in 0..255 (images are kept as bytes)")
    if shape != want:
        raise ValueError(f"{label} has shape {shape} per sample, expected {want}")
    if value.dtype != spec.dtype:
        raise ValueError(f"{label} has dtype {value.dtype}, expected {spec.dtype}")
    if values and value.is_floating_point() and value.numel() and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{label} holds a NaN or inf; expected finite values")


def torchrl_names(env):
    """``env`` with TorchRL's names moved into the observation dict: ``"pixels"`` -> ``("observation", "images", "pixels")``,
    a vector ``"observation"`` beside it -> ``("observation", "state")`` (TorchRL's ``RenameTransform``)."""
    from torchrl.envs import Compose, RenameTransform

    spec = env.full_observation_spec
    if "pixels" not in spec.keys():
        return env
    moves = [("pixels", (keys.OBS, keys.IMAGES, "pixels"))]
    if keys.OBS in spec.keys() and not isinstance(spec[keys.OBS], Composite):
        moves = [(keys.OBS, "_fdtorchrl_state"), ("pixels", "_fdtorchrl_pixels"), ("_fdtorchrl_state", (keys.OBS, keys.STATE)), ("_fdtorchrl_pixels", (keys.OBS, keys.IMAGES, "pixels"))]
    return env.append_transform(Compose(*[RenameTransform([a], [b], create_copy=False) for a, b in moves]))


def spec_to_plain(spec: TensorSpec) -> dict:
    """A dict observation's spec as plain JSON-able values, ``{"images/corner": ["uint8", [3, 64, 64]], ...}``
    (:func:`spec_from_plain` rebuilds it): what a checkpoint records of the observation it was trained on."""
    items = spec.items(include_nested=True, leaves_only=True) if isinstance(spec, Composite) else [(keys.OBS, spec)]
    return {"/".join(k) if isinstance(k, tuple) else k: [str(v.dtype).removeprefix("torch."), [int(d) for d in v.shape]] for k, v in items}


_DTYPES = {"float32": torch.float32, "float64": torch.float64, "uint8": torch.uint8, "int64": torch.int64, "bool": torch.bool}


def spec_from_plain(plain) -> Composite:
    """The ``Composite`` :func:`spec_to_plain` described; a ``ValueError`` naming the entry for anything else."""
    from torchrl.data import Bounded, Unbounded

    if not isinstance(plain, dict) or not plain:
        raise ValueError(f"an observation spec should be a non-empty dict of key -> [dtype, shape], got {str(plain)[:80]}")
    spec = Composite()
    for name, entry in plain.items():
        ok = isinstance(name, str) and 0 < len(name) <= 200 and isinstance(entry, (list, tuple)) and len(entry) == 2 and entry[0] in _DTYPES
        ok = ok and isinstance(entry[1], (list, tuple)) and len(entry[1]) <= 4 and all(isinstance(d, int) and not isinstance(d, bool) and 0 < d <= 4096 for d in entry[1])
        if not ok:
            raise ValueError(f"observation spec entry {str(name)[:80]!r} is {str(entry)[:80]}, expected [dtype in {sorted(_DTYPES)}, shape of at most 4 dims in 1..4096]")
        dtype, shape = _DTYPES[entry[0]], tuple(entry[1])
        leaf = Bounded(0, 255, shape, dtype=torch.uint8) if dtype == torch.uint8 else Unbounded(shape, dtype=dtype)
        spec[tuple(name.split("/"))] = leaf
    return spec
