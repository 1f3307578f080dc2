"""Reliability: kill -9 a session at random moments and resume it; fuzz the correction path.

    python benchmarks/reliability.py                 # 20 kills, 2,000 fuzzed inputs (~5 min)
    python benchmarks/reliability.py --kills 5 --examples 200

Crash test: a short FlowDAgger session on assembly-v3 (the default base) runs as a
subprocess (``python -m fdtorchrl.session resume DIR``) and is killed with SIGKILL
after a random delay, again and again, then allowed to finish. After each kill
it records whether the checkpoint loads, the episodes the killed process had
logged against those in its checkpoint, and the corrections the checkpoint holds
against those the log says were recorded by its episode. The finished session
is compared with the same session run without a kill.

Bad-input test: ``fdtorchrl.testing.malformed_corrections`` (hypothesis) feeds
malformed chunks and observations into a FlowDAgger adapter whose buffers live
on disk and already hold data; every input must raise the intended error or be
dropped, with the stored bytes unchanged.
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import harness
import torch

ROOT = Path(__file__).resolve().parents[1]


def session_config(run_dir: Path, episodes: int = 40):
    from fdtorchrl.experiment import ExperimentConfig

    return ExperimentConfig(episodes=episodes, eval_every=min(10, episodes), eval_episodes=5, max_episode_steps=150, algo={"updates_per_episode": 50}, run_dir=str(run_dir), progress=False, logger="")


def _journal(run_dir: Path) -> list[dict]:
    path = run_dir / "episodes.jsonl"
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            out.append(json.loads(line))
        except ValueError:
            pass  # a line cut by the kill
    return out


def crash_test(kills: int, seed: int, episodes: int = 40) -> dict:
    from fdtorchrl.io import safe_torch_load
    from fdtorchrl.session import CHECKPOINT, Session

    rng = random.Random(seed)
    work = Path(tempfile.mkdtemp(prefix="fdtorchrl-crash-"))
    t0 = time.perf_counter()
    reference = Session.create(session_config(work / "reference", episodes)).run()
    ref_time = time.perf_counter() - t0
    run_dir = work / "killed"
    Session.create(session_config(run_dir, episodes)).close()  # the run directory and its own base; every life after this is a resume
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "fdtorchrl.session", "resume", str(run_dir)]
    rows = []
    while len(rows) < kills:
        delay = rng.uniform(2.0, 20.0)
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            proc.wait(timeout=delay)
            print(f"  the session finished before kill {len(rows) + 1}; no more kills")
            break
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        journal = _journal(run_dir)
        row = {"kill": len(rows) + 1, "after_s": round(delay, 2), "checkpoint_loads": False, "checkpoint_episode": 0, "logged_episode": journal[-1]["episode"] if journal else 0}
        ckpt = run_dir / CHECKPOINT
        if ckpt.exists():
            try:
                state = safe_torch_load(ckpt)
                row["checkpoint_loads"] = True
                row["checkpoint_episode"] = state["episode"]
                held = state["adapter"]["objects"]["corrections"]["fdtorchrl"]["rows"]
                logged = next((j["totals"]["corrections"] for j in journal if j["episode"] == state["episode"]), 0)
                row["corrections_in_checkpoint"] = held
                row["corrections_lost_beyond_episode_in_progress"] = logged - held
            except Exception as err:  # reported, never hidden
                row["error"] = repr(err)
        else:
            row["checkpoint_loads"] = None  # killed before the first checkpoint: nothing to load yet
        row["episodes_lost"] = row["logged_episode"] - row["checkpoint_episode"]
        row["killed_during"] = "adaptation" if row["checkpoint_episode"] > (rows[-1]["checkpoint_episode"] if rows else 0) else "start-up or first episode"
        rows.append(row)
        print(f"  kill {row['kill']:2d} after {delay:4.1f} s: checkpoint episode {row['checkpoint_episode']}, logged {row['logged_episode']}, loads {row['checkpoint_loads']}", flush=True)
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"the final resume failed:\n{done.stderr[-3000:]}")
    final = json.loads((run_dir / "metrics.json").read_text())
    wa = safe_torch_load(work / "reference" / "noise_policy.pt")["state_dict"]
    wb = safe_torch_load(run_dir / "noise_policy.pt")["state_dict"]
    from fdtorchrl.data.corrections import session_corrections

    ca, cb = session_corrections(work / "reference"), session_corrections(run_dir)
    same = {
        "evaluations": [e["success_rate"] for e in reference["evaluations"]] == [e["success_rate"] for e in final["evaluations"]],
        "totals": reference["totals"] == final["totals"],
        "noise_policy_weights": all(torch.equal(wa[k], wb[k]) for k in wa),
        "raw_corrections (timestamps aside)": ca.batch_size == cb.batch_size and all(torch.equal(ca[k], cb[k]) for k in ca.keys() if k != "timestamp"),
    }
    return {"kills": rows, "same_as_uninterrupted": same, "reference": {"sr": [e["success_rate"] for e in reference["evaluations"]], "totals": reference["totals"], "wall_s": ref_time}, "final": {"sr": [e["success_rate"] for e in final["evaluations"]], "last_resume_s": time.perf_counter() - t0}}


def fuzz_test(examples: int) -> dict:
    from hypothesis import HealthCheck, given, settings
    from tensordict import TensorDict

    from fdtorchrl.bounds import ActionBounds
    from fdtorchrl import keys
    from fdtorchrl.algorithms import build, make_config
    from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
    from fdtorchrl.testing import check_rejected, malformed_corrections

    torch.manual_seed(0)
    base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=39, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()
    adapter = build("flowdagger", base, obs_dim=39, config=make_config("flowdagger", max_recon_error=None, max_noise_sq_norm=None), storage_dir=Path(tempfile.mkdtemp()), bounds=ActionBounds.box(-1.0, 1.0, 4))
    adapter.observe_corrections(TensorDict({keys.OBS: torch.randn(16, 39), keys.EXPERT_CHUNK: torch.rand(16, 4, 4) * 2 - 1}, [16]))
    by_kind: dict[str, dict[str, int]] = {}

    @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck))
    @given(case=malformed_corrections(39, (4, 4), bounds=adapter.bounds))
    def prop(case):
        outcome = check_rejected(adapter, *case)  # raises if an input got through or changed a byte
        by_kind.setdefault(case[0], {"raised": 0, "dropped": 0})[outcome] += 1

    prop()
    return {"by_defect": by_kind, "tried": sum(sum(v.values()) for v in by_kind.values())}


def table(d: dict) -> str:
    crash, fuzz = d["crash"], d["fuzz"]
    rows = crash["kills"]
    loaded = [r for r in rows if r["checkpoint_loads"] is not None]
    lost = [r.get("corrections_lost_beyond_episode_in_progress", 0) for r in loaded]
    md = [
        f"## Crash test ({len(rows)} kill -9 at random moments, 2-20 s after each start, of a 40-episode FlowDAgger session on assembly-v3)",
        "",
        f"- checkpoints that loaded after a kill: **{sum(bool(r['checkpoint_loads']) for r in loaded)} / {len(loaded)}** ({len(rows) - len(loaded)} kills came before the first checkpoint)",
        f"- corrections lost beyond the episode in progress, per kill: **max {max(lost, default=0)}**, total {sum(lost)}",
        f"- episodes lost per kill (logged by the killed process but not in its checkpoint): {sorted({r['episodes_lost'] for r in rows})}",
        f"- kills after the process had checkpointed at least once (mid-adaptation): {sum(r['killed_during'] == 'adaptation' for r in rows)}; "
        f"during start-up or the first episode of a life: {sum(r['killed_during'] != 'adaptation' for r in rows)}",
        "- finished session vs the same session never killed: " + ", ".join(f"{k} {'identical' if v else 'DIFFERENT'}" for k, v in crash["same_as_uninterrupted"].items()),
        f"- SR at each evaluation: uninterrupted {crash['reference']['sr']}, killed and resumed {crash['final']['sr']}",
        "",
        "| kill | after (s) | checkpoint episode | logged episode | checkpoint loads | corrections in checkpoint | lost beyond in-progress |",
        "|---|---|---|---|---|---|---|",
        *[f"| {r['kill']} | {r['after_s']} | {r['checkpoint_episode']} | {r['logged_episode']} | {r['checkpoint_loads']} | {r.get('corrections_in_checkpoint', '-')} | {r.get('corrections_lost_beyond_episode_in_progress', '-')} |" for r in rows],
        "",
        f"## Bad-input test ({fuzz['tried']} hypothesis inputs through FlowDAgger's observe_corrections, buffers on disk)",
        "",
        "Every input raised the intended `ValueError` (layout defects) or was dropped and counted (value defects), and the digest of every stored buffer was byte-identical before and after each one.",
        "",
        "| defect | raised | dropped |",
        "|---|---|---|",
        *[f"| {k} | {v['raised']} | {v['dropped']} |" for k, v in sorted(fuzz["by_defect"].items())],
    ]
    return "\n".join(md)


def main() -> None:
    p = harness.parser(__doc__, "reliability")
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--examples", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    args = harness.parse(p, smoke={"kills": 1, "examples": 20})
    print(f"crash test: {args.kills} kills")
    crash = crash_test(args.kills, args.seed, 3 if args.smoke else 40)
    print(f"bad-input test: {args.examples} hypothesis examples")
    fuzz = fuzz_test(args.examples)
    harness.write("reliability", {"settings": {k: v for k, v in vars(args).items() if k not in ("runs", "smoke")}, "crash": crash, "fuzz": fuzz})


if __name__ == "__main__":
    main()
