"""Checks of a run directory's checkpoints (``base.pt``, ``noise_policy.pt``, ``session.pt``) before anything is built from them.

``torch.load(weights_only=True)`` runs no code, but what it returns may have any shape: a list, a
dict without its keys, sizes that describe a 160 GB network. Each file is checked against a small
schema (a spec is a function ``(value, where) -> problem or None``: :func:`of`, :func:`count`,
:func:`number`, :func:`tensor`, :func:`record`, :func:`mapping`, :func:`items`), and a network is
built from a checkpoint's sizes only once the network those sizes describe, built first on the
``meta`` device (no memory), holds exactly the tensors of the file (:func:`state_problem`): what
is allocated is what the file holds. Each problem is one :class:`~fdtorchrl.io.RunDirError`
naming the file and the key.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from fdtorchrl.io import RunDirError, dataclass_problem, safe_torch_load

Spec = Callable[[Any, str], "str | None"]


def check(path: str | Path, value: Any, spec: Spec, where: str = "the checkpoint") -> Any:
    """``value`` when it fits ``spec``, else :class:`RunDirError` naming ``path`` and what is wrong."""
    problem = spec(value, where)
    if problem:
        raise RunDirError(path, problem)
    return value


def cut(value: Any, n: int = 80) -> str:
    """``repr(value)``, cut to ``n`` characters."""
    text = repr(value) if not isinstance(value, torch.Tensor) else f"a {value.dtype} tensor of shape {list(value.shape)}"
    return text if len(text) <= n else text[: n - 3] + "..."


def of(*types: type) -> Spec:
    """An instance of ``types`` (a bool is not an int)."""

    def spec(v, where):
        if isinstance(v, types) and not (isinstance(v, bool) and bool not in types):
            return None
        return f"{where} is {cut(v)} ({type(v).__name__}), expected {' or '.join(t.__name__ for t in types)}"

    return spec


def number(lo: float = -math.inf, hi: float = math.inf, *, kind: tuple[type, ...] = (int, float)) -> Spec:
    """A finite number in ``[lo, hi]``."""

    def spec(v, where):
        problem = of(*kind)(v, where)
        if problem or (math.isfinite(v) and lo <= v <= hi):
            return problem
        return f"{where} is {cut(v)}, expected {'an int' if kind == (int,) else 'a finite number'} in [{lo}, {hi}]"

    return spec


def count(lo: int = 0, hi: float = math.inf) -> Spec:
    """An int in ``[lo, hi]``."""
    return number(lo, hi, kind=(int,))


def maybe(inner: Spec) -> Spec:
    return lambda v, where: None if v is None else inner(v, where)


def tensor(dtype: torch.dtype | None = None, shape: tuple[int, ...] | None = None, *, finite: bool = False) -> Spec:
    """A tensor (of ``dtype``, ``shape``; with ``finite``, no NaN or inf in a floating one)."""

    def spec(v, where):
        if not isinstance(v, torch.Tensor) or (dtype is not None and v.dtype != dtype) or (shape is not None and tuple(v.shape) != tuple(shape)):
            want = " ".join(x for x in (str(dtype or ""), f"{list(shape)}" if shape is not None else "") if x)
            return f"{where} is {cut(v)}, expected a {want + ' ' if want else ''}tensor"
        if finite and (v.is_floating_point() or v.is_complex()) and not bool(torch.isfinite(v).all()):
            return f"{where} holds NaN or infinite values"
        return None

    return spec


def record(fields: dict[str, Spec], optional: dict[str, Spec] | None = None, *, partial: bool = False) -> Spec:
    """A dict with every key of ``fields``, any of ``optional`` (and, ``partial``, others), each fitting its spec."""
    optional = optional or {}

    def spec(v, where):
        if not isinstance(v, Mapping):
            return f"{where} should be a dict, got {type(v).__name__}"
        missing = [k for k in fields if k not in v]
        extra = [] if partial else sorted((k for k in v if k not in fields and k not in optional), key=repr)
        if missing or extra:
            return f"{where}: " + "; ".join(p for p in (missing and f"missing key(s) {missing}", extra and f"unexpected key(s) {cut(extra)}") if p)
        for k, inner in {**fields, **optional}.items():
            problem = inner(v[k], f"{where}[{k!r}]") if k in v else None
            if problem:
                return problem
        return None

    return spec


def mapping(value: Spec, key: Spec = of(str)) -> Spec:
    """A dict whose every key fits ``key`` and value fits ``value``."""

    def spec(v, where):
        if not isinstance(v, Mapping):
            return f"{where} should be a dict, got {type(v).__name__}"
        return next((p for k, x in v.items() for p in (key(k, f"a key of {where}"), value(x, f"{where}[{cut(k, 40)}]")) if p), None)

    return spec


def items(inner: Spec, length: int | None = None) -> Spec:
    """A list (or tuple) whose every item fits ``inner`` (of ``length`` items)."""

    def spec(v, where):
        if not isinstance(v, (list, tuple)) or (length is not None and len(v) != length):
            return f"{where} is {cut(v)}, expected a list{f' of {length}' if length is not None else ''}"
        return next((p for i, x in enumerate(v) for p in [inner(x, f"{where}[{i}]")] if p), None)

    return spec


def state_problem(expected: Mapping[str, Any], got: Any, where: str = "state_dict") -> str | None:
    """What keeps ``got`` from loading into a module whose ``state_dict()`` is ``expected`` (same keys, shapes, dtypes), or ``None``."""
    if not isinstance(got, Mapping):
        return f"{where} should be a dict of tensors, got {type(got).__name__}"
    missing, extra = [k for k in expected if k not in got], sorted((k for k in got if k not in expected), key=repr)
    if missing or extra:
        return f"{where} does not match the network: missing {cut(missing)}, unexpected {cut(extra)}"
    for k, t in expected.items():
        if isinstance(t, torch.Tensor) and not (isinstance(got[k], torch.Tensor) and got[k].shape == t.shape and got[k].dtype == t.dtype):
            return f"{where}[{k!r}] is {cut(got[k])}, the network needs a {t.dtype} tensor of shape {list(t.shape)}"
    return None


def _on_meta(path: Path, build: Callable[[], torch.nn.Module], depth: Any, weights: Mapping, what: str) -> torch.nn.Module:
    """``build()`` on the meta device (no memory), refused in one line if it fails; ``depth`` is bounded by the file's tensors first."""
    if isinstance(depth, int) and depth > len(weights):  # a network of depth N holds at least N tensors: no module count beyond the file's
        raise RunDirError(path, f"depth {cut(depth)} in the checkpoint is more than the {len(weights)} tensors it holds")
    try:
        with torch.device("meta"):
            return build()
    except KeyError as err:
        raise RunDirError(path, f"the checkpoint: missing key {err.args[0]!r}") from None
    except (ValueError, TypeError, RuntimeError, OverflowError, MemoryError) as err:
        raise RunDirError(path, f"the sizes in the checkpoint do not describe a {what}: {str(err).splitlines()[0][:200] if str(err) else type(err).__name__}") from None


WEIGHTS = mapping(tensor(finite=True))


def load_policy_file(path: str | Path, cls: type | None = None, *, family: Callable[[str], type] | None = None):
    """The base policy saved at ``path``, checked before it is built: of class ``cls``, or of the class
    ``family(name)`` gives for the family the file names (:func:`fdtorchrl.policies.load_policy` passes
    the family registry's lookup; an unknown name raises ``KeyError``)."""
    path = Path(path)
    ckpt = check(path, safe_torch_load(path), record({"family": of(str), "config": of(dict), "state_dict": WEIGHTS}, partial=True))
    if cls is None:
        if family is None:
            raise TypeError("load_policy_file needs the policy class (cls) or a family lookup (family)")
        try:
            cls = family(ckpt["family"])
        except KeyError as err:
            raise RunDirError(path, f"the checkpoint's family: {err}") from None
    if ckpt["family"] != cls.family:
        raise RunDirError(path, f"the checkpoint holds a {cut(ckpt['family'])} policy, expected {cls.family!r}")
    if not hasattr(cls, "shell"):  # a user's family: its own from_checkpoint checks what it reads
        return cls.from_checkpoint(ckpt)
    config = ckpt["config"]
    problem = dataclass_problem(cls.config_class, config, "config.") or next(
        (f"config.{k} is {v!r}, expected a finite number" for k, v in config.items() if isinstance(v, float) and not math.isfinite(v)), None
    )
    if problem:
        raise RunDirError(path, problem)
    template = _on_meta(path, lambda: cls.shell(ckpt), config.get("depth"), ckpt["state_dict"], f"{cls.family} network").checkpoint()
    scalars = {k: number() if isinstance(v, float) else of(type(v)) for k, v in template.items() if k not in ("family", "config", "state_dict")}
    check(path, ckpt, record({"family": of(str), "config": of(dict), "state_dict": of(dict), **scalars}, {"run_id": maybe(of(str))}))  # the keys the family saves
    check(path, ckpt["state_dict"], lambda v, where: state_problem(template["state_dict"], v))
    return cls.from_checkpoint(ckpt)


NOISE_POLICY = record(
    {"state_dict": WEIGHTS, "obs_dim": count(1), "noise_shape": items(count(1), 2), "hidden": count(1), "depth": count(0)},
    {
        "head": lambda v, w: None if v in ("full", "pca") else f"{w} is {cut(v)}, expected 'full' or 'pca'",
        "k": count(1),
        "base_fingerprint": of(str),
        "updates": count(),
        "gate": of(dict),
        "run_id": maybe(of(str)),
        "encoder": lambda v, w: None if v in ("base_features", "own_conv", "state_mlp") else f"{w} is {cut(v)}, expected 'base_features', 'own_conv' or 'state_mlp'",
        "obs_spec": of(dict),
    },
)


def check_noise_policy(path: str | Path, ckpt: Any) -> dict:
    """``ckpt``, a loaded ``noise_policy.pt``, once its keys, sizes and tensors are those of the network it describes (finite weights)."""
    from fdtorchrl.modules.noise_policy import noise_policy_shell

    path = Path(path)
    check(path, ckpt, NOISE_POLICY)
    if ckpt.get("head") == "pca" and "k" not in ckpt:
        raise RunDirError(path, "the checkpoint: a 'pca' head without its key 'k'")
    if ckpt.get("encoder") == "own_conv" and "obs_spec" not in ckpt:
        raise RunDirError(path, "the checkpoint: an 'own_conv' encoder without its key 'obs_spec'")
    shell = _on_meta(path, lambda: noise_policy_shell(ckpt), ckpt["depth"], ckpt["state_dict"], "noise-policy network")
    check(path, ckpt["state_dict"], lambda v, where: state_problem(shell.module.state_dict(), v))
    return ckpt


def _session_schema() -> Spec:
    rng = tensor(torch.uint8, tuple(torch.get_rng_state().shape))
    return record(
        {
            "format": count(),
            "episode": count(),
            "wall_time_s": number(0),
            "totals": mapping(number(0)),
            "evals": items(record({"episode": count(), "success_rate": number(0, 1)}, {"intervened_episodes": count()}, partial=True)),
            "pending_evals": mapping(record({"state": mapping(tensor()), "generators": items(tensor(torch.uint8))}), key=count()),
            "base_fingerprint": of(str),
            "noise_shape": items(count(1)),
            "algorithm": of(str),
            "rng": record({"torch": rng, "gate": rng, "demos": rng, "train_env": maybe(of(list))}, {"operator": items(tensor(torch.uint8))}),
            "adapter": record({"counters": mapping(count()), "objects": of(dict)}),
        },
        {
            "run_id": maybe(of(str)),
            "pretrain": maybe(record({"origin": of(str), "s": number(0)})),
            "not_updated": count(),
            "start": maybe(record({"success_rate": number(0, 1), "successes": items(of(bool))}, {"intervened_episodes": count()})),
            "steps": of(dict),
            "eval_env": of(bool),
        },
    )


def check_session(path: str | Path, state: Any, fmt: int, episodes: int | None = None) -> Any:
    """``state``, a loaded ``session.pt`` (``None``: none), once it is a session checkpoint of format ``fmt``,
    its counters are counts and its episode is within the config's ``episodes``."""
    if state is None:
        return None
    check(path, state, record({"format": of(int)}, partial=True))
    if state["format"] != fmt:
        raise RunDirError(path, f"has format {cut(state['format'])}, expected {fmt}")
    check(path, state, _session_schema())
    if episodes is not None and state["episode"] > episodes:
        raise RunDirError(path, f"records episode {state['episode']}, past the config's episodes ({episodes})")
    return state
