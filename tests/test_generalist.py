"""The generalist base: task conditioning, pretraining on a task set, held-out evaluation, prior-preserving steering."""

import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.envs import TaskEnv
from fdtorchrl.envs.conditioning import ADAPT_TASKS, HELD_OUT_TASKS, TASK_SETS, AppendConditioning, task_set
from fdtorchrl.experiment import ExperimentConfig, task_env
from fdtorchrl.generalist import evaluate_tasks
from fdtorchrl.modules.noise_policy import ConditioningGate, DensityGate, GatedNoise, StandardNormalNoise
from fdtorchrl.policies import FAMILIES, get_family, own_family
from fdtorchrl.pretrain import PIXEL_FAMILY, PretrainConfig, load_or_pretrain

TWO = "drawer-close-v3:1,push-v3:1"  # two tasks whose scripted experts succeed quickly


def tiny_generalist(**kw) -> PretrainConfig:
    return PretrainConfig(**{**dict(tasks=TWO, train_steps=20, hidden=32, depth=1, batch_size=32, max_episode_steps=100, action_noise=0.0), **kw})


def test_mt17_is_the_papers_tasks():
    ts = TASK_SETS["mt17"]
    assert set(ts.tasks) == set(ADAPT_TASKS) | set(HELD_OUT_TASKS) and len(ts.tasks) == 17
    assert ts.held_out == HELD_OUT_TASKS and ts.role("hammer-v3") == "adapt" and ts.role("push-v3") == "held_out"
    assert ts.one_hot("hammer-v3").sum() == 1 and ts.one_hot("hammer-v3")[ts.tasks.index("hammer-v3")] == 1
    with pytest.raises(ValueError, match="not in task set"):
        ts.one_hot("reach-v3")
    with pytest.raises(ValueError, match="task:demos"):
        task_set("nonsense")
    with pytest.raises(ValueError, match="not in task set"):
        ExperimentConfig(task="reach-v3", base=PretrainConfig(tasks="mt17"))


def test_digest_of_single_task_bases_is_unchanged_and_generalist_ignores_task():
    assert PretrainConfig().digest() == "1794a05cc0"  # the cache names of bases made before task sets existed
    assert PretrainConfig(train_steps=3000).digest() == PretrainConfig().digest()
    a, b = PretrainConfig(tasks="mt17", task="hammer-v3"), PretrainConfig(tasks="mt17", task="soccer-v3", num_demos=3)
    assert a.digest() == b.digest() and a.steps == TASK_SETS["mt17"].train_steps
    assert PretrainConfig(tasks="mt17", seed=1).digest() != a.digest()


def test_append_conditioning_transform_widens_observation_and_spec():
    env = TaskEnv("push-v3", max_episode_steps=5, conditioning=[0.0, 1.0, 0.5])()
    td = env.rollout(3)
    assert td.get(keys.OBS).shape == (3, 42) and env.observation_spec[keys.OBS].shape == (42,)
    assert torch.equal(td.get(keys.OBS)[:, -3:], torch.tensor([0.0, 1.0, 0.5]).expand(3, 3))
    assert torch.equal(td.get((keys.NEXT, keys.OBS))[:, -3:], torch.tensor([0.0, 1.0, 0.5]).expand(3, 3))
    assert TaskEnv("push-v3", conditioning=[1.0]).batched(2).reset().get(keys.OBS).shape == (2, 40)
    with pytest.raises(ValueError, match="finite non-empty vector"):
        AppendConditioning(torch.zeros(2, 2))


# every family pretrained here that a generalist can be: the pixel base is for one task (PretrainConfig
# refuses cameras with tasks), and LeRobot's adapters are loaded, not pretrained
GENERALIST_FAMILIES = sorted(f for f in FAMILIES if own_family(f) and f != PIXEL_FAMILY)


@pytest.mark.parametrize("family", GENERALIST_FAMILIES)
def test_conditioning_reaches_every_familys_encoder_and_changes_the_sample(family):
    ts = task_set(TWO)
    torch.manual_seed(0)
    policy = get_family(family).build(obs_dim=39 + len(ts.tasks), action_dim=4, horizon=4, num_steps=4, hidden=32, depth=1)
    obs = torch.randn(3, 39)
    a = torch.cat([obs, ts.one_hot("push-v3").expand(3, -1)], -1)
    b = torch.cat([obs, ts.one_hot("drawer-close-v3").expand(3, -1)], -1)
    assert not torch.allclose(policy.encode(a), policy.encode(b))
    noise = torch.randn(3, *policy.noise_shape)
    with torch.no_grad():
        assert not torch.allclose(policy.sample(a, noise), policy.sample(b, noise))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A cache holding the tiny generalist base, pretrained once for this module."""
    path = tmp_path_factory.mktemp("cache")
    load_or_pretrain(tiny_generalist(), cache_dir=path, progress=False)
    return path


def test_generalist_pretrains_on_every_task_with_its_one_hot_and_is_cached(cache):
    cfg = tiny_generalist()
    assert [p.name for p in cache.iterdir()] == [f"base-{cfg.name}-{cfg.digest()}.pt"]
    base = load_or_pretrain(cfg, cache_dir=cache, progress=False)
    assert base.config.obs_dim == 39 + 2
    # the normaliser saw both one-hots: each conditioning entry has mean ~ share of that task's chunks, std > 0
    assert (base.obs_norm.std[-2:] > 0.1).all() and torch.allclose(base.obs_norm.mean[-2:].sum(), torch.tensor(1.0))
    assert load_or_pretrain(cfg, cache_dir=cache, progress=False).fingerprint() == base.fingerprint()  # read back, not retrained
    assert len(list(cache.iterdir())) == 1


def test_held_out_evaluation_builds_each_tasks_conditioned_env(cache):
    cfg = ExperimentConfig(task="push-v3", base=tiny_generalist(), max_episode_steps=8, eval_episodes=2, cache_dir=str(cache), progress=False)
    base = load_or_pretrain(cfg.base, cache_dir=cache, progress=False)
    seen = {}

    class Spy(torch.nn.Module):  # the frozen base, recording which conditioning each task's env appended
        def __init__(self):
            super().__init__()
            self.inner = None

        def forward(self, td):
            seen.setdefault(self.task, td.get(keys.OBS)[..., -2:].clone())
            return self.inner(td)

    from fdtorchrl.generalist import base_actor

    spy = Spy()
    out = {}
    for task in ("drawer-close-v3", "push-v3"):
        spy.task, spy.inner = task, base_actor(base, 0)
        spy.in_keys, spy.out_keys = spy.inner.in_keys, spy.inner.out_keys
        out.update(evaluate_tasks(cfg, base, [task], actor=spy))
    assert set(out) == {"drawer-close-v3", "push-v3"} and all(len(v) == 2 for v in out.values())
    ts = cfg.base.task_set
    for task in out:
        assert torch.equal(seen[task], ts.one_hot(task).expand_as(seen[task]))
    assert task_env(cfg).conditioning == tuple(ts.one_hot("push-v3").tolist())


def test_held_out_evaluation_draws_the_frozen_bases_noise_in_any_task_order(cache):
    from fdtorchrl.generalist import base_actor
    from fdtorchrl.policies.steered import SteeredPolicy

    cfg = ExperimentConfig(task="drawer-close-v3", base=tiny_generalist(), max_episode_steps=8, eval_episodes=2, cache_dir=str(cache), progress=False)
    base = load_or_pretrain(cfg.base, cache_dir=cache, progress=False)
    ts = cfg.base.task_set
    drawer = torch.cat([torch.zeros(3, 39), ts.one_hot("drawer-close-v3").expand(3, -1)], -1)
    gen = torch.Generator().manual_seed(123)  # not the evaluation's seed: evaluate_tasks reseeds it per task
    gated = SteeredPolicy(base, GatedNoise(StandardNormalNoise(base.noise_shape, generator=gen), ConstantNoise(), ConditioningGate(2).fit(drawer)))
    before = gen.get_state()

    def noise_of(actor, tasks):  # every noise the actor wrote on push, in order
        seen = []

        class Recorder(torch.nn.Module):
            in_keys, out_keys = actor.in_keys, actor.out_keys

            def __init__(self):
                super().__init__()
                self.inner = actor

            def forward(self, td):
                td = self.inner(td)
                if self.task == "push-v3":
                    seen.append(td.get(keys.NOISE).clone())
                return td

        rec = Recorder()
        for task in tasks:
            rec.task = task
            evaluate_tasks(cfg, base, [task], actor=rec)
        return torch.cat(seen)

    alone, after_drawer = noise_of(gated, ["push-v3"]), noise_of(gated, ["drawer-close-v3", "push-v3"])
    frozen = noise_of(base_actor(base, cfg.eval_seed), ["push-v3"])
    assert frozen.shape[0] >= 2 and torch.equal(alone, after_drawer)  # the order of the tasks does not move the draws
    assert torch.equal(alone, frozen)  # the closed gate: the frozen base's own draws, not the actor's generator's
    assert torch.equal(gen.get_state(), before)  # and the actor's generator is put back


def test_scripted_expert_ignores_the_conditioning():
    from fdtorchrl.operators.scripted import MetaWorldExpert

    obs = TaskEnv("push-v3", max_episode_steps=5)().reset().get(keys.OBS)[None]
    expert = MetaWorldExpert("push-v3")
    assert torch.equal(expert.act(obs), expert.act(torch.cat([obs, torch.ones(1, 17)], -1)))


# --- prior-preserving steering --------------------------------------------------------------
class ConstantNoise(torch.nn.Module):
    in_keys, out_keys = [keys.OBS], [keys.NOISE]

    def forward(self, td):
        td.set(keys.NOISE, torch.full((*td.batch_size, 4, 4), 7.0))
        return td


def _obs(cond, n=5):
    return torch.cat([torch.randn(n, 39), torch.as_tensor(cond, dtype=torch.float32).expand(n, -1)], -1)


@pytest.mark.parametrize("gate_name", ["task", "density"])
def test_a_closed_gate_returns_exactly_the_frozen_bases_draws(gate_name):
    adapted, held_out = [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]
    if gate_name == "task":
        gate = ConditioningGate(3).fit(_obs(adapted, 20))
    else:
        norm = torch.nn.Identity()
        gate = DensityGate(norm, radius=0.1).fit(_obs(adapted, 20) * 0.01)  # corrections near 0: any unit-scale state is far
    gated = GatedNoise(StandardNormalNoise((4, 4), generator=torch.Generator().manual_seed(3)), ConstantNoise(), gate)
    frozen = StandardNormalNoise((4, 4), generator=torch.Generator().manual_seed(3))
    for _ in range(3):  # the generators stay in step over calls
        obs = _obs(held_out) + 10.0 * (gate_name == "density")
        assert (gate(obs) == 0).all()
        got = gated(TensorDict({keys.OBS: obs}, [5])).get(keys.NOISE)
        assert torch.equal(got, frozen(TensorDict({keys.OBS: obs}, [5])).get(keys.NOISE))
    if gate_name == "task":  # open where the conditioning is the adapted task's: the policy's noise
        assert torch.equal(gated(TensorDict({keys.OBS: _obs(adapted)}, [5])).get(keys.NOISE), torch.full((5, 4, 4), 7.0))


def test_density_gate_blends_between_radius_and_twice_it():
    gate = DensityGate(torch.nn.Identity(), radius=1.0).fit(torch.zeros(1, 4))
    obs = torch.tensor([[0.5, 0.5, 0.5, 0.5], [1.5, 1.5, 1.5, 1.5], [3.0, 3.0, 3.0, 3.0]])  # RMS distances 0.5, 1.5, 3
    assert torch.allclose(gate(obs), torch.tensor([1.0, 0.5, 0.0]))


def test_flowdagger_task_gate_steers_only_on_the_corrected_tasks_conditioning():
    ts = task_set(TWO)
    torch.manual_seed(0)
    base = get_family("flow_matching").build(obs_dim=41, action_dim=4, horizon=4, num_steps=4, hidden=32, depth=1).freeze()
    cfg = make_config("flowdagger", steer_gate="task", gate_cond_dim=2, max_recon_error=None, max_noise_sq_norm=None, updates_per_episode=3, batch_size=8, hidden=16)
    adapter = build("flowdagger", base, obs_dim=41, config=cfg)
    push, drawer = ts.one_hot("push-v3"), ts.one_hot("drawer-close-v3")
    obs = torch.cat([torch.randn(8, 39), push.expand(8, -1)], -1)
    chunks = torch.rand(8, 4, 4) * 0.5
    adapter.observe_corrections(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: chunks}, [8]))
    assert adapter.update()["updates"] == 3
    other = torch.cat([torch.randn(4, 39), drawer.expand(4, -1)], -1)
    assert (adapter.gate(obs) == 1).all() and (adapter.gate(other) == 0).all()
    frozen = StandardNormalNoise((4, 4), generator=torch.Generator())
    frozen.generator.set_state(adapter.gaussian.generator.get_state())  # the frozen base's draws from here on
    got = adapter.actor(TensorDict({keys.OBS: other}, [4])).get(keys.NOISE)
    assert torch.equal(got, frozen(TensorDict({keys.OBS: other}, [4])).get(keys.NOISE))
    with pytest.raises(ValueError, match="gate_cond_dim"):
        make_config("flowdagger", steer_gate="task")
    with pytest.raises(ValueError, match="steer_gate"):
        make_config("flowdagger", steer_gate="sometimes")


@pytest.mark.parametrize("gate_name", ["task", "density"])
def test_a_gated_noise_policy_loads_back_steering_through_its_fitted_gate(tmp_path, gate_name):
    from fdtorchrl.runs import steer

    torch.manual_seed(0)
    base = get_family("flow_matching").build(obs_dim=41, action_dim=4, horizon=4, num_steps=4, hidden=32, depth=1).freeze()
    base.obs_norm.std.fill_(0.01)  # the density gate measures in these units: a state 0.1 off a correction is 10 std away, closed
    cfg = make_config("flowdagger", steer_gate=gate_name, gate_cond_dim=2, max_recon_error=None, max_noise_sq_norm=None, updates_per_episode=3, batch_size=8, hidden=16)
    adapter = build("flowdagger", base, obs_dim=41, config=cfg)
    corrected = torch.cat([torch.randn(8, 39), torch.tensor([1.0, 0.0]).expand(8, -1)], -1)
    adapter.observe_corrections(TensorDict({keys.OBS: corrected, keys.EXPERT_CHUNK: torch.rand(8, 4, 4) * 0.5}, [8]))
    assert adapter.update()["updates"] == 3
    elsewhere = torch.cat([torch.randn(4, 39) + 100.0, torch.tensor([0.0, 1.0]).expand(4, -1)], -1)  # another task, far from every correction
    assert (adapter.gate(corrected) == 1).all() and (adapter.gate(elsewhere) == 0).all()
    torch.save(adapter.checkpoints()["noise_policy"], tmp_path / "noise_policy.pt")

    noise_policy, steered = steer(base, tmp_path / "noise_policy.pt", generator=torch.Generator().manual_seed(5))
    frozen = StandardNormalNoise((4, 4), generator=torch.Generator().manual_seed(5))
    closed = steered(TensorDict({keys.OBS: elsewhere}, [4])).get(keys.NOISE)
    assert torch.equal(closed, frozen(TensorDict({keys.OBS: elsewhere}, [4])).get(keys.NOISE))  # the base's own draws where it was not corrected
    opened = steered(TensorDict({keys.OBS: corrected}, [8])).get(keys.NOISE)
    assert torch.allclose(opened, adapter.deployed(TensorDict({keys.OBS: corrected}, [8])).get(keys.NOISE))
    assert not torch.allclose(opened, frozen(TensorDict({keys.OBS: corrected}, [8])).get(keys.NOISE))
    if gate_name == "density":  # the reloaded gate normalises as the trained one: closed 10 std off the corrections
        off = corrected + 0.1
        assert (adapter.gate(off) == 0).all()
        got = steered(TensorDict({keys.OBS: off}, [8])).get(keys.NOISE)
        assert torch.equal(got, frozen(TensorDict({keys.OBS: off}, [8])).get(keys.NOISE))

    tampered = torch.load(tmp_path / "noise_policy.pt", weights_only=True)
    tampered["gate"]["kind"] = "always-open"
    torch.save(tampered, tmp_path / "tampered.pt")
    with pytest.raises(ValueError, match="unknown steering gate 'always-open'"):
        steer(base, tmp_path / "tampered.pt")


def test_a_steering_gate_refuses_worker_backends():
    ExperimentConfig(algo={"steer_gate": "task", "gate_cond_dim": 17})  # the direct backend: fine
    with pytest.raises(ValueError, match="steer_gate='task'.*needs backend='direct', got 'process'"):
        ExperimentConfig(backend="process", workers=2, algo={"steer_gate": "task", "gate_cond_dim": 17})


def test_the_default_steer_gate_is_the_density_gate_for_a_generalist_and_ungated_otherwise():
    assert make_config("flowdagger").steer_gate == "auto"
    assert ExperimentConfig().algo_config().steer_gate == "always"  # a single-task base: no prior to keep
    generalist = ExperimentConfig(task="push-v3", base=tiny_generalist())
    assert generalist.algo_config().steer_gate == "density"
    assert generalist.resolved().algo == {"steer_gate": "density"}  # what config.json records
    ungated = ExperimentConfig(task="push-v3", base=tiny_generalist(), algo={"steer_gate": "always"})
    assert ungated.algo_config().steer_gate == "always" and ungated.resolved() is ungated  # the ungated method stays available by name
    assert ExperimentConfig(task="push-v3", base=tiny_generalist(), algorithm="sft").resolved().algo == {}  # an algorithm without the setting
    with pytest.raises(ValueError, match=r"steer_gate='auto' picks 'density' for the generalist base .*needs backend='direct'.*--algo.steer_gate always"):
        ExperimentConfig(task="push-v3", base=tiny_generalist(), backend="process", workers=2)
    ExperimentConfig(task="push-v3", base=tiny_generalist(), backend="process", workers=2, algo={"steer_gate": "always"})  # ungated: any backend


def test_a_config_json_written_before_the_auto_default_reads_as_ungated(tmp_path):
    import dataclasses
    import json

    from fdtorchrl.experiment import load_config_json

    old = dataclasses.asdict(ExperimentConfig(task="push-v3", base=tiny_generalist()))  # algo {}: the default was "always" then
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert load_config_json(tmp_path / "config.json")["algo"] == {"steer_gate": "always"}
    new = dataclasses.asdict(ExperimentConfig(task="push-v3", base=tiny_generalist()).resolved())
    (tmp_path / "config.json").write_text(json.dumps(new))
    assert load_config_json(tmp_path / "config.json")["algo"] == {"steer_gate": "density"}


@pytest.mark.slow
def test_a_run_saved_with_the_default_gate_reloads_with_it(cache, tmp_path):
    import json

    from fdtorchrl.runs import load_run
    from fdtorchrl.session import Session

    cfg = ExperimentConfig(
        task="push-v3", base=tiny_generalist(), episodes=2, eval_every=2, eval_episodes=1, max_episode_steps=40, random_takeover=(0, 5), gate="random",
        takeover_steps=20, updates_per_episode=2, batch_size=8, cache_dir=str(cache), run_dir=str(tmp_path / "run"), progress=False,
        algo={"max_recon_error": None, "hidden": 16},
    )  # fmt: skip
    metrics = Session.create(cfg).run()
    assert metrics["totals"]["updates"] > 0 and metrics["totals"]["kept"] > 0  # it learned from corrections
    assert json.loads((tmp_path / "run" / "config.json").read_text())["algo"]["steer_gate"] == "density"
    assert metrics["algo_config"]["steer_gate"] == "density"
    _, noise_policy, steered = load_run(tmp_path / "run")
    assert isinstance(steered.noise_source, GatedNoise) and isinstance(steered.noise_source.gate, DensityGate)
