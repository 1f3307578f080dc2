"""The scripted expert's own success rate under each operator model (fdtorchrl.operators.imperfect).

Levels are chosen so each model alone leaves the expert's SR in [0.5, 0.95].

Setups (MetaWorld v3, 300-step episodes ending on success, initial states from seeds 0..N-1):

* action models (noise, bias, sloppy): the imperfect expert drives the env all episode.
* lag, attention: a random-action policy (uniform in [-1, 1]^4, so its gripper too) is deployed and
  the imperfect expert takes over through the disagreement gate (threshold 0.5, the default),
  for ``takeover_steps=16`` (the default). That gate fires on nearly every random action, so a
  perfect operator re-takes control the step it hands back and the random policy never acts:
  every step the policy acts is the operator model's doing (k lagged steps per takeover; the
  unnoticed firings before each one).
* hand_back: the same random policy; the expert takes over once, at step 0 (a random-step gate in
  [0, 1)), for ``takeover_steps=150`` (a recovery that, in full, is the whole task), and hands back
  after the fraction ``f`` of it; the random policy then runs to the end. Under a gate that fires
  again at once (the disagreement gate above) an early hand-back costs takeovers, not success.

Run: ``python benchmarks/operator_models.py [--episodes 20] [--tasks ...]`` (a few minutes on 2 cores).
"""
from __future__ import annotations

import time

import harness
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.envs.metaworld import MetaWorldTask
from fdtorchrl.operators import DisagreementGate, InterventionPolicy, RandomStepGate, scripted_expert
from fdtorchrl.operators.imperfect import apply_operator_model

TASKS = ["assembly-v3", "hammer-v3", "dial-turn-v3", "lever-pull-v3", "box-close-v3", "stick-push-v3"]  # method_comparison's
HORIZON = 300

#: name -> (operator_model, setup); setup: "expert" (it drives), "refire" (random policy, disagreement gate), "once" (one takeover at step 0)
MODELS = {
    "expert": ({}, "expert"),
    "noise": ({"noise": [0.5, 0.5, 0.5, 0.1]}, "expert"),  # assembly fails from 0.3 on all four dims, and at 0.5 on x, y, z alone
    "bias": ({"bias": [0.1, -0.1, 0.0, 0.0]}, "expert"),
    "sloppy": ({"sloppy": [0.7, 0.7, 0.7, 1.0], "wobble": [0.1, 0.1, 0.1, 0.0], "wobble_period": 50}, "expert"),  # at 0.6 assembly and stick-push stall
    "gated": ({}, "refire"),
    "lag": ({"lag": 4}, "refire"),
    "attention": ({"attention": 0.15}, "refire"),
    "once": ({}, "once"),
    "hand_back": ({"hand_back": 0.5}, "once"),
}
SETUPS = {"refire": 16, "once": 150}  # takeover_steps

NOTES = """Rows "expert", "gated" and "once" are each setup with no model: the SR a model's row is compared with.
The mean hides per-task cliffs: assembly fails under position noise at 0.5 (and at 0.3 on all four dims), a slower
expert (scale 0.6 on x, y, z) stalls on assembly and stick-push even in 600 steps (0.8 succeeds; 0.7 is used),
and box-close fails once the expert hands back at half of a 150-step recovery. Levels were picked from 8-episode
sweeps of 2-3 levels each (noise 0.3 / 0.5 / 0.8 / 1.0, bias 0.1 / 0.2 / 0.3, sloppy 0.35-0.7, lag 2 / 4,
attention 0.5 / 0.3 / 0.15, hand_back 0.5 / 0.3)."""


class RandomPolicy(torch.nn.Module):
    """A deployed policy that acts uniformly at random in [-1, 1]^A (a stand-in for a bad base)."""

    in_keys, out_keys = [keys.OBS], [keys.ACTION, keys.NOISE, keys.CHUNK_START]

    def __init__(self, action_dim: int = 4, seed: int = 0):
        super().__init__()
        self.action_dim, self.gen = action_dim, torch.Generator().manual_seed(seed)

    def replan(self, td, mask):
        pass

    def forward(self, td):
        n = td.batch_size[0]
        td.set(keys.ACTION, torch.rand(n, self.action_dim, generator=self.gen) * 2 - 1)
        td.set(keys.NOISE, torch.zeros(n, 1, self.action_dim))
        td.set(keys.CHUNK_START, torch.ones(n, 1, dtype=torch.bool))
        return td


def episode(env, policy, operator, seed: int) -> tuple[bool, int]:
    """``(success, steps)`` of one episode; ``policy`` ``None``: the operator drives alone."""
    obs, _ = env.reset(seed=seed)
    carry = {}
    if policy is None:
        operator.reset(torch.ones(1, dtype=torch.bool))
    for t in range(HORIZON):
        o = torch.as_tensor(obs)[None]
        if policy is None:
            action = operator.act(o)[0]
        else:
            td = TensorDict({keys.OBS: o, keys.STEP_COUNT: torch.tensor([[t]]), **carry}, [1])
            td = policy(td)
            carry = {k: td.get(k) for k in (keys.TAKEOVER_LEFT, keys.TAKEOVER_AT) if k in td.keys()}
            action = td.get(keys.ACTION)[0]
        obs, _, terminated, truncated, info = env.step(action.numpy())
        if terminated or truncated:
            return bool(info["success"][0]), t + 1
    return False, HORIZON


def measure(task: str, spec: dict, setup: str, episodes: int, seed: int = 0) -> float:
    env = MetaWorldTask(task, max_episode_steps=HORIZON)
    bounds = ActionBounds(torch.from_numpy(env.action_space.low), torch.from_numpy(env.action_space.high))  # the env's: the models clamp to them
    wins = 0
    for i in range(episodes):
        expert = scripted_expert(task)
        if setup == "expert":
            op, _, _ = apply_operator_model(spec, expert, DisagreementGate(threshold=0.0), None, seed=seed + 3, bounds=bounds)
            policy = None
        else:
            gate = DisagreementGate(threshold=0.5) if setup == "refire" else RandomStepGate(low=0, high=1, generator=torch.Generator().manual_seed(1))
            op, gate, steps = apply_operator_model(spec, expert, gate, SETUPS[setup], seed=seed + 3 + 7919 * i, bounds=bounds)
            policy = InterventionPolicy(RandomPolicy(seed=seed + i), op, gate, takeover_steps=steps, bounds=bounds)
        success, _ = episode(env, policy, op, seed=seed + i)
        wins += success
    env.close()
    return wins / episodes


def table(d: dict) -> str:
    tasks, out = d["tasks"], d["operators"]
    rows = ["| model | params | setup | expert SR | " + " | ".join(t.removesuffix("-v3") for t in tasks) + " |", "|---|---|---|---|" + "---|" * len(tasks)]
    rows += [f"| {name} | `{r['params']}` | {r['setup']} | {r['expert_sr']:.2f} | " + " | ".join(f"{v:.2f}" for v in r["per_task"].values()) + " |" for name, r in out.items()]
    doc = __doc__.split("\n\n", 1)[1].rsplit("\n\nRun:", 1)[0]
    return (f"# The scripted expert's success rate under each operator model\n\n{d['episodes']} episodes per task, {len(tasks)} tasks, "
            f"{d['seconds']:.0f} s.\n\n{doc}\n\n" + "\n".join(rows) + f"\n\n{NOTES}")


def main(argv=None) -> None:
    p = harness.parser(__doc__, "operator-models")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--tasks", nargs="*", default=TASKS)
    p.add_argument("--models", nargs="*", default=list(MODELS))
    args = harness.parse(p, smoke={"episodes": 1, "tasks": TASKS[:1], "models": ["expert", "lag"]}, argv=argv)
    out, start = {}, time.time()
    for name in args.models:
        spec, setup = MODELS[name]
        per_task = {t: measure(t, spec, setup, args.episodes) for t in args.tasks}
        out[name] = {"params": spec, "setup": setup, "expert_sr": sum(per_task.values()) / len(per_task), "per_task": per_task}
        print(f"{name:10s} {out[name]['expert_sr']:.2f} {per_task} ({time.time() - start:.0f} s)", flush=True)
    harness.write("operator_models", {"episodes": args.episodes, "tasks": args.tasks, "horizon": HORIZON, "operators": out, "seconds": time.time() - start})


if __name__ == "__main__":
    main()
