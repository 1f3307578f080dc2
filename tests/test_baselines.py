"""Every registered algorithm on a tiny real env: its update ran, what should move moved, the base did not."""
import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.algorithms import ALGORITHMS, build, make_config
from fdtorchrl.algorithms.residual import ResidualDAggerConfig
from fdtorchrl.session import run
from fdtorchrl.io import safe_torch_load
from fdtorchrl.modules.lora import LoRALinear, add_lora
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy

from test_end_to_end import tiny_config

TINY = {"updates_per_episode": 4, "batch_size": 16}


def _base_unchanged(tmp_path) -> bool:
    cached = safe_torch_load(next((tmp_path / "cache").glob("base-*.pt")))["state_dict"]
    saved = safe_torch_load(tmp_path / "run" / "base.pt")["state_dict"]
    return set(cached) == set(saved) and all(torch.equal(cached[k], saved[k]) for k in cached)


@pytest.mark.parametrize("name", ["sft", "lora_dagger", "residual_dagger", "dsrl"])
@pytest.mark.slow
def test_baseline_update_runs_moves_its_parameters_and_leaves_the_base_frozen(tmp_path, name):
    steps = 300 if name == "sft" else 60  # SFT learns from successful demonstrations only
    algo = {**TINY, "learning_starts": 1, "reward": "dense"} if name == "dsrl" else dict(TINY)
    cfg = tiny_config(tmp_path, algorithm=name, algo=algo, max_episode_steps=steps, eval_episodes=1)
    if name == "dsrl":  # the actor run() builds: same seed, built right after seeding
        stand_in = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=39, action_dim=4, horizon=4, hidden=32, depth=1))
        torch.manual_seed(cfg.seed)
        init_actor = build("dsrl", stand_in, obs_dim=39, config=make_config("dsrl", **algo)).actor_net.state_dict()
    metrics = run(cfg)
    assert metrics["totals"]["updates"] == 3 * 4
    assert _base_unchanged(tmp_path)
    run_dir = tmp_path / "run"
    if name == "sft":  # every weight of the copy moved away from the base's
        tuned = safe_torch_load(run_dir / "sft_policy.pt")["state_dict"]
        base = safe_torch_load(run_dir / "base.pt")["state_dict"]
        weights = [k for k in base if k.endswith("weight")]
        assert all(not torch.equal(tuned[k], base[k]) for k in weights)
        assert metrics["totals"]["intervened_episodes"] == 0  # demonstrations, not takeovers
    elif name == "lora_dagger":  # the zero-initialised B factors moved
        state = safe_torch_load(run_dir / "lora.pt")["state_dict"]
        assert any(k.endswith("lora_b") for k in state)
        assert all(state[k].abs().sum() > 0 for k in state if k.endswith("lora_b"))
        assert not any(k.endswith("linear.weight") for k in state)  # only adapters are saved
    elif name == "dsrl":  # the SAC actor moved from its initialisation (same seed, same shapes)
        state = safe_torch_load(run_dir / "dsrl_actor.pt")["state_dict"]
        assert metrics["totals"]["autonomous"] > 0 and metrics["totals"]["intervened_episodes"] == 0
        weights = [k for k in state if k.endswith("weight")]
        assert weights and all(not torch.equal(state[k], init_actor[k]) for k in weights)
    else:  # the zero-initialised output layer of the residual moved
        state = safe_torch_load(run_dir / "residual.pt")["state_dict"]
        last = [k for k in state if k.endswith("weight")][-1]
        assert state[last].abs().sum() > 0


def _tiny_base():
    torch.manual_seed(0)
    return FlowMatchingPolicy(FlowMatchingConfig(obs_dim=5, action_dim=2, horizon=3, hidden=16, cond_dim=8, depth=1)).freeze()


def test_lora_starts_as_the_identity_and_trains_only_its_adapters():
    net = _tiny_base().net
    x = torch.randn(4, net[0].in_features)
    before = net(x)
    params = add_lora(net, rank=2, alpha=4.0)
    assert all(isinstance(m, LoRALinear) for m in net if not isinstance(m, torch.nn.SiLU))
    torch.testing.assert_close(net(x), before)
    trainable = [p for p in net.parameters() if p.requires_grad]
    assert len(trainable) == len(params) == 2 * sum(isinstance(m, LoRALinear) for m in net)
    with pytest.raises(ValueError, match="rank must be >= 1, got 0"):
        LoRALinear(torch.nn.Linear(3, 3), rank=0, alpha=1.0)


def test_residual_policy_starts_at_the_base_chunk():
    base = _tiny_base()
    adapter = build("residual_dagger", base, obs_dim=5, config=ResidualDAggerConfig(hidden=8, depth=1))
    td = adapter.actor(TensorDict({keys.OBS: torch.randn(3, 5)}, [3]))
    torch.testing.assert_close(td.get(keys.ACTION_CHUNK), td.get(keys.BASE_CHUNK))
    torch.testing.assert_close(td.get(keys.BASE_CHUNK), base.sample(td.get(keys.OBS), td.get(keys.NOISE)))


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_registered_name_builds_an_adapter_from_its_config(name):
    adapter = build(name, _tiny_base(), obs_dim=5, config=make_config(name))
    assert adapter.collects in ("intervention", "autonomous", "demonstration")
    td = adapter.actor(TensorDict({keys.OBS: torch.randn(2, 5)}, [2]))
    assert td.get(keys.ACTION_CHUNK).shape == (2, 3, 2)
