"""Load what a run directory holds back into Python."""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from fdtorchrl.checkpoints import check_noise_policy, check_session
from fdtorchrl.io import CHECKPOINT, CONFIG, RunDirError, read_json, refuse_links, safe_torch_load
from fdtorchrl.modules.noise_policy import GatedNoise, StandardNormalNoise, gate_from_state, noise_policy_shell
from fdtorchrl.policies import load_policy
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import SteeredPolicy

log = logging.getLogger(__name__)


def load_noise_policy(path: str | Path) -> TensorDictModule:
    """A noise policy saved by a FlowDAgger run (``noise_policy.pt``), in eval mode."""
    return _noise_policy(path, safe_torch_load(path))


def _noise_policy(path: str | Path, ckpt: dict) -> TensorDictModule:
    check_noise_policy(path, ckpt)  # keys, sizes against its tensors, finite weights: before anything is built
    policy = noise_policy_shell(ckpt)
    policy.module.load_state_dict(ckpt["state_dict"])
    return policy.eval()


def load_run(run_dir: str | Path, *, generator: torch.Generator | None = None, base: GenerativePolicy | None = None) -> tuple[GenerativePolicy, TensorDictModule, SteeredPolicy]:
    """``(base, noise_policy, steered_policy)`` from a FlowDAgger run directory.

    ``steered_policy(td)`` reads ``"observation"`` and writes ``"noise"`` and
    ``"action_chunk"``: ``a = base.sample(s, pi_w(s))``; for a run with a steering gate
    (``steer_gate`` ``"task"`` or ``"density"``) the gated noise, as the run evaluated it, with
    ``generator`` drawing the N(0, I) noise where the gate is closed (default: torch's global one).

    Every file must be this run's: ``base.pt`` the base ``session.pt`` was written for, and
    ``noise_policy.pt`` written by the run whose id ``session.pt`` (without one, ``metrics.json``)
    records; a file of another run is refused. ``base``: the run's base when it is a user's own
    (no ``base.pt`` is saved for a family fdtorchrl does not know); it must be the one the run adapted. A file of a run from before run ids were recorded
    loads with a warning that its origin cannot be checked.
    """
    run_dir = Path(run_dir)
    refuse_links(run_dir)  # no file is read through a link out of the run directory
    run_id, fingerprint, record = _run_record(run_dir)
    given = base is not None
    base = base.freeze() if given else load_policy(run_dir / "base.pt").freeze()
    if fingerprint is not None and base.fingerprint() != fingerprint:
        if given:
            raise ValueError(f"the base given is {base.fingerprint()}, but {record} was written for base {fingerprint}: pass the base this run adapted")
        raise RunDirError(run_dir / "base.pt", f"is base {base.fingerprint()}, but {record} was written for base {fingerprint}: it is another run's base")
    path = run_dir / "noise_policy.pt"
    ckpt = safe_torch_load(path)
    written_by = check_noise_policy(path, ckpt).get("run_id")
    if written_by is not None and run_id is not None and written_by != run_id:
        raise RunDirError(path, f"was written by run {written_by}, but {record} records run {run_id}: it is another run's file")
    if written_by is None or run_id is None:
        log.warning("%s: its origin cannot be checked (%s records no run id: written before run ids were recorded); loading it anyway", path, path.name if written_by is None else record)
    noise_policy, steered = _steer(base, path, ckpt, generator)
    gate = _steer_gate(run_dir)
    if gate != "always" and steered.noise_source is noise_policy:  # a gated run from before noise_policy.pt saved its gate
        raise RunDirError(
            run_dir / "noise_policy.pt", f"the run steered through a {gate!r} gate that this file does not hold; Session.open(run_dir).adapter.actor refits it from the run's corrections"
        )
    return base, noise_policy, steered


def _run_record(run_dir: Path) -> tuple[str | None, str | None, Path]:
    """``(run id, base fingerprint, file)`` the run directory records: its ``session.pt`` (checked), else its ``metrics.json``'s run id."""
    from fdtorchrl.session import FORMAT

    if (run_dir / CHECKPOINT).exists():
        state = check_session(run_dir / CHECKPOINT, safe_torch_load(run_dir / CHECKPOINT), FORMAT)
        return state.get("run_id"), state["base_fingerprint"], run_dir / CHECKPOINT
    metrics = read_json(run_dir / "metrics.json") if (run_dir / "metrics.json").is_file() else {}
    run_id = metrics.get("run_id") if isinstance(metrics, dict) else None
    return (run_id if isinstance(run_id, str) else None), None, run_dir / "metrics.json"


def _steer_gate(run_dir: Path) -> str:
    """The ``steer_gate`` a run's ``config.json`` names (``"always"`` without one)."""
    cfg = read_json(run_dir / CONFIG) if (run_dir / CONFIG).is_file() else {}
    algo = cfg.get("algo") if isinstance(cfg, dict) else None
    return algo.get("steer_gate", "always") if isinstance(algo, dict) else "always"


def steer(base: GenerativePolicy, noise_policy_path: str | Path, *, generator: torch.Generator | None = None) -> tuple[TensorDictModule, SteeredPolicy]:
    """``(noise_policy, steered_policy)`` for ``base``; a noise policy trained on another base is refused.

    A noise policy saved with a steering gate steers through it (:class:`GatedNoise`): where the
    gate is closed the noise is an N(0, I) draw from ``generator`` (default: torch's global one).
    One saved before its first update deploys those draws everywhere, as its run did.
    """
    return _steer(base, noise_policy_path, safe_torch_load(noise_policy_path), generator)


def _steer(base: GenerativePolicy, noise_policy_path: str | Path, ckpt: dict, generator: torch.Generator | None) -> tuple[TensorDictModule, SteeredPolicy]:
    noise_policy = _noise_policy(noise_policy_path, ckpt)
    if tuple(noise_policy.module.noise_shape) != tuple(base.noise_shape):
        raise ValueError(f"noise policy outputs {noise_policy.module.noise_shape}, but the base expects noise of shape {base.noise_shape}")
    trained_on = ckpt.get("base_fingerprint")
    if trained_on is not None and trained_on != base.fingerprint():
        raise ValueError(f"{noise_policy_path} was trained on base {trained_on}, not on this base ({base.fingerprint()})")
    noise = noise_policy
    if ckpt.get("updates") == 0:  # never trained: the run deployed the base's own N(0, I) draws, not the zero-initialised network
        noise = StandardNormalNoise(base.noise_shape, generator=generator)
    elif "gate" in ckpt:
        try:
            gate = gate_from_state(ckpt["gate"], noise_policy.module.obs_norm, ckpt["obs_dim"])
        except ValueError as err:
            raise RunDirError(noise_policy_path, str(err)) from None
        noise = GatedNoise(StandardNormalNoise(base.noise_shape, generator=generator), noise_policy, gate)
    return noise_policy, SteeredPolicy(base, noise)
