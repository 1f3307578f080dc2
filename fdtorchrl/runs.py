"""Load what a run directory holds back into Python."""
from __future__ import annotations

from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from fdtorchrl.io import CONFIG, RunDirError, read_json, refuse_links, safe_torch_load
from fdtorchrl.modules.noise_policy import GatedNoise, StandardNormalNoise, gate_from_state, make_noise_policy
from fdtorchrl.policies import load_policy
from fdtorchrl.policies.base import GenerativePolicy
from fdtorchrl.policies.steered import SteeredPolicy


def load_noise_policy(path: str | Path) -> TensorDictModule:
    """A noise policy saved by a FlowDAgger run (``noise_policy.pt``), in eval mode."""
    return _noise_policy(safe_torch_load(path))


def _noise_policy(ckpt: dict) -> TensorDictModule:
    head = {"head": "pca", "k": ckpt["k"]} if ckpt.get("head") == "pca" else {}
    policy = make_noise_policy(ckpt["obs_dim"], tuple(ckpt["noise_shape"]), hidden=ckpt["hidden"], depth=ckpt["depth"], **head)
    policy.module.load_state_dict(ckpt["state_dict"])
    return policy.eval()


def load_run(run_dir: str | Path, *, generator: torch.Generator | None = None) -> tuple[GenerativePolicy, TensorDictModule, SteeredPolicy]:
    """``(base, noise_policy, steered_policy)`` from a FlowDAgger run directory.

    ``steered_policy(td)`` reads ``"observation"`` and writes ``"noise"`` and
    ``"action_chunk"``: ``a = base.sample(s, pi_w(s))``; for a run with a steering gate
    (``steer_gate`` ``"task"`` or ``"density"``) the gated noise, as the run evaluated it, with
    ``generator`` drawing the N(0, I) noise where the gate is closed (default: torch's global one).
    """
    run_dir = Path(run_dir)
    refuse_links(run_dir)  # no file is read through a link out of the run directory
    base = load_policy(run_dir / "base.pt").freeze()
    noise_policy, steered = steer(base, run_dir / "noise_policy.pt", generator=generator)
    gate = _steer_gate(run_dir)
    if gate != "always" and steered.noise_source is noise_policy:  # a gated run from before noise_policy.pt saved its gate
        raise RunDirError(run_dir / "noise_policy.pt", f"the run steered through a {gate!r} gate that this file does not hold; "
                          "Session.open(run_dir).adapter.actor refits it from the run's corrections")
    return base, noise_policy, steered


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
    ckpt = safe_torch_load(noise_policy_path)
    noise_policy = _noise_policy(ckpt)
    if tuple(noise_policy.module.noise_shape) != tuple(base.noise_shape):
        raise ValueError(f"noise policy outputs {noise_policy.module.noise_shape}, but the base expects noise of shape {base.noise_shape}")
    trained_on = ckpt.get("base_fingerprint")
    if trained_on is not None and trained_on != base.fingerprint():
        raise ValueError(f"{noise_policy_path} was trained on base {trained_on}, not on this base ({base.fingerprint()})")
    noise = noise_policy
    if ckpt.get("updates") == 0:  # never trained: the run deployed the base's own N(0, I) draws, not the zero-initialised network
        noise = StandardNormalNoise(base.noise_shape, generator=generator)
    elif "gate" in ckpt:
        gate = gate_from_state(ckpt["gate"], noise_policy.module.obs_norm, ckpt["obs_dim"])
        noise = GatedNoise(StandardNormalNoise(base.noise_shape, generator=generator), noise_policy, gate)
    return noise_policy, SteeredPolicy(base, noise)
