"""Why FlowDAgger loses SR on the DDIM Lift base: what a finished run's corrections, targets and noise policy look like.

    python benchmarks/lift_diagnosis.py RUN_DIR [RUN_DIR ...]     # finished lift_ddim.py cells
    python benchmarks/lift_diagnosis.py RUN_DIR --fixed-noise     # also the frozen base's SR with w = 0

Reads a session directory (nothing is written into it) and prints, per run: where the
takeovers start (episode step, which action dimension made the gap), how the stored
corrections invert (reconstruction error, ``||w*||^2 / d``, which of them the default filters
drop, by phase and by step), per action dimension how far the typical (projected) target
lands from the expert chunk (arm xyz vs gripper), and what the trained noise policy outputs
on the states the policy visits by itself (``||pi(s)||^2 / d``, and how far the base's chunk
at ``pi(s)`` is from the expert's there, against N(0, I) draws). Used for the diagnosis in
benchmarks/README.md; the numbers come from training episodes, never evaluation seeds.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from harness import ZeroNoise
from fdtorchrl import keys


def q(x: torch.Tensor) -> str:
    x = x.double().flatten()
    if x.numel() == 0:
        return "-"
    qs = torch.quantile(x, torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)).tolist()
    return f"p10 {qs[0]:.3g} / p50 {qs[1]:.3g} / p90 {qs[2]:.3g}"


@torch.no_grad()
def diagnose(run_dir: Path, *, fixed_noise: bool) -> dict:
    from fdtorchrl.operators.scripted import LiftExpert
    from fdtorchrl.session import Session

    session = Session.open(run_dir, progress=False)
    try:
        ad, base = session.adapter, session.base
        out: dict = {"run": run_dir.name}
        raw = ad.corrections[:]
        obs, chunks, proposed = raw.get(keys.OBS), raw.get(keys.EXPERT_CHUNK), raw.get(keys.PROPOSED_ACTION)
        ep, step = raw.get(keys.EPISODE), raw.get(keys.STEP)
        n = chunks.shape[0]
        out["corrections"] = n
        # takeover starts: the first chunk of each episode starts at the gate's step
        first = torch.tensor([int((ep == e).nonzero()[0]) for e in ep.unique()])
        gap = (proposed[first, 0] - chunks[first, 0]).abs()
        out["takeover_step"] = q(step[first].float())
        out["takeover_gap_arm_l2"] = q(gap[:, :3].norm(dim=-1))
        out["takeover_gap_gripper"] = q(gap[:, 3])
        out["takeover_gripper_share"] = float((gap[:, 3] ** 2 / gap.pow(2).sum(-1).clamp_min(1e-12)).mean())
        out["takeover_gripper_flip"] = float((gap[:, 3] > 1.0).float().mean())
        # invert every correction with the run's inversion, nothing dropped
        td = raw.clone()
        ad.inversion.invert(td)
        err, sq, conv = td.get(keys.RECON_ERROR), td.get(keys.NOISE_SQ_NORM), td.get(keys.INV_CONVERGED)
        cfg = ad.config
        drop_sq = sq > cfg.max_noise_sq_norm if cfg.max_noise_sq_norm is not None else torch.zeros(n, dtype=torch.bool)
        drop_err = err > cfg.max_recon_error if cfg.max_recon_error is not None else torch.zeros(n, dtype=torch.bool)
        out["recon_error"] = q(err)
        out["noise_sq_norm"] = q(sq)
        out["converged"] = float(conv.float().mean())
        out["atypical_frac"] = float((sq > 3).float().mean())
        out["dropped_frac"] = float((drop_sq | drop_err).float().mean())
        out["dropped_recon_only_frac"] = float((drop_err & ~drop_sq).float().mean())
        grip = chunks[..., 3]
        phases = {"gripper open (approach)": (grip < 0).all(-1), "gripper switches": (grip < 0).any(-1) & (grip > 0).any(-1), "gripper closed (grasp/lift)": (grip > 0).all(-1)}
        out["by_phase"] = {k: {"n": int(m.sum()), "atypical": float((sq[m] > 3).float().mean()) if m.any() else None, "sq_norm_p50": float(sq[m].median()) if m.any() else None} for k, m in phases.items()}
        edges = [0, 10, 20, 30, 40, 60, 80]
        out["by_step"] = {f"{a}-{b}": {"n": int(((step >= a) & (step < b)).sum()), "atypical": float((sq[(step >= a) & (step < b)] > 3).float().mean()) if ((step >= a) & (step < b)).any() else None} for a, b in zip(edges[:-1], edges[1:])}
        # per dimension: where the typical (radially projected to ||w||^2/d = 3) target lands
        w = td.get(keys.NOISE_TARGET)
        proj = w * (3.0 / sq.clamp_min(1e-30)).clamp(max=1.0).sqrt()[:, None, None]
        recon = base.sample(obs, proj.float())
        dim_err = (recon - chunks).pow(2).mean(1)  # [N, A]
        out["projected_dim_mse"] = {name: float(dim_err[sq > 3, i].mean()) if (sq > 3).any() else None for i, name in enumerate(["x", "y", "z", "gripper"])}
        # what the base proposes from N(0, I) at the correction states, per dimension
        g = torch.Generator().manual_seed(123)
        rand = base.sample(obs, torch.randn(chunks.shape, generator=g))
        out["random_noise_dim_mse_at_corrections"] = {name: float((rand - chunks)[..., i].pow(2).mean()) for i, name in enumerate(["x", "y", "z", "gripper"])}
        # the noise policy on the states the policy visited by itself
        auto = ad.buffers.autonomous[: len(ad.buffers.autonomous)] if len(ad.buffers.autonomous) else None
        expert = LiftExpert()
        for name, states in (("autonomous states", None if auto is None else auto.get(keys.OBS)), ("correction states", obs)):
            if states is None:
                continue
            pi = ad.deployed(TensorDictLike(states)).get(keys.NOISE)
            d = pi[0].numel()
            a_pi = base.sample(states, pi)
            a_rand = base.sample(states, torch.randn(pi.shape, generator=g))
            e = expert.act(states)
            out[f"pi_on_{name}"] = {
                "n": int(states.shape[0]),
                "pi_sq_norm": q(pi.flatten(1).pow(2).sum(1) / d),
                "gap_to_expert_first_action_pi": q((a_pi[:, 0] - e).norm(dim=-1)),
                "gap_to_expert_first_action_randn": q((a_rand[:, 0] - e).norm(dim=-1)),
                "gripper_wrong_sign_pi": float(((a_pi[:, 0, 3] > 0) != (e[:, 3] > 0)).float().mean()),
                "gripper_wrong_sign_randn": float(((a_rand[:, 0, 3] > 0) != (e[:, 3] > 0)).float().mean()),
            }
        if fixed_noise:
            from fdtorchrl.policies.steered import SteeredPolicy

            out["base_sr_zero_noise"] = session.evaluation.run(SteeredPolicy(base, ZeroNoise(base.noise_shape))).success_rate
        episodes = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
        out["kept_dropped_per_episode"] = [(e.get("kept"), e.get("dropped")) for e in episodes[:10]]
        return out
    finally:
        session.close()


def TensorDictLike(obs: torch.Tensor):
    from tensordict import TensorDict

    return TensorDict({keys.OBS: obs}, batch_size=[obs.shape[0]])


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("runs", nargs="+")
    p.add_argument("--fixed-noise", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    from harness import quiet

    quiet()
    for r in args.runs:
        print(json.dumps(diagnose(Path(r), fixed_noise=args.fixed_noise), indent=1, default=str), flush=True)


if __name__ == "__main__":
    main()
