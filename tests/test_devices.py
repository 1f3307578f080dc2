"""The ``device`` setting: networks on the device, data and files on the CPU, the same draws anywhere."""
import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.algorithms.base import build, make_config
from fdtorchrl.devices import OnDevice, check_device, on_device
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.io import safe_torch_load
from fdtorchrl.modules.noise_policy import StandardNormalNoise
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.policies.steered import SteeredPolicy
from fdtorchrl.session import CHECKPOINT, Session
from tiny import tiny_config

# every device this machine has: the test runs on the CPU everywhere and on a GPU where there is one
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _tensors(v)


@pytest.mark.parametrize("name", ["tpu", "cuda:x", "gpu0"])
def test_an_unknown_device_is_refused_in_one_line_naming_it(name):
    with pytest.raises(ValueError, match=repr(name)[1:-1]) as err:
        ExperimentConfig(device=name)
    assert "\n" not in str(err.value)


def test_a_cuda_device_this_machine_lacks_is_refused():
    missing = "cuda" if not torch.cuda.is_available() else f"cuda:{torch.cuda.device_count()}"
    with pytest.raises(ValueError, match=missing):
        check_device(missing)


def test_on_device_moves_inputs_and_outputs_and_leaves_the_cpu_path_untouched(linear_policy):
    actor = SteeredPolicy(linear_policy, StandardNormalNoise(linear_policy.noise_shape, generator=torch.Generator().manual_seed(0)))
    assert on_device(actor, "cpu") is actor  # nothing to cross: no wrapper, no copy
    wrapped = OnDevice(SteeredPolicy(linear_policy, StandardNormalNoise(linear_policy.noise_shape, generator=torch.Generator().manual_seed(0))), DEVICES[-1])
    obs = torch.randn(5, 3)
    direct = actor(TensorDict({keys.OBS: obs}, [5]))
    td = wrapped(TensorDict({keys.OBS: obs, "kept": torch.ones(5)}, [5]))
    assert td.get(keys.ACTION_CHUNK).device == obs.device and "kept" in td.keys()
    torch.testing.assert_close(td.get(keys.NOISE), direct.get(keys.NOISE))  # CPU generators: the same draws on any device
    torch.testing.assert_close(td.get(keys.ACTION_CHUNK), direct.get(keys.ACTION_CHUNK))


@pytest.mark.parametrize("algorithm", ["flowdagger", "residual_dagger", "dsrl", "sft"])
def test_adapter_to_moves_every_network_and_trains_there(linear_policy, algorithm):
    device = torch.device(DEVICES[-1])
    algo = {"updates_per_episode": 2, "batch_size": 4} | ({"learning_starts": 1} if algorithm == "dsrl" else {})
    base = linear_policy if algorithm != "sft" else FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, hidden=8, depth=1, cond_dim=8))  # sft needs a training_loss
    adapter = build(algorithm, base, obs_dim=3, config=make_config(algorithm, **algo)).to(device)
    modules = [v for v in vars(adapter).values() if isinstance(v, torch.nn.Module)]
    assert modules and all(t.device == device for m in modules for t in [*m.parameters(), *m.buffers()])
    assert adapter.device == device


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.slow
def test_a_session_runs_on_the_device_and_writes_cpu_files(tmp_path, device):
    cfg = tiny_config(tmp_path, device=device)
    session = Session.create(cfg)
    metrics = session.run()
    assert metrics["totals"]["updates"] > 0  # learning steps ran on the device
    assert session.base.device.type == torch.device(device).type
    assert all(p.device.type == torch.device(device).type for p in session.adapter.noise_policy.parameters())
    for name in (CHECKPOINT, "noise_policy.pt", "base.pt"):
        tensors = list(_tensors(safe_torch_load(tmp_path / "run" / name)))
        assert tensors and all(t.device.type == "cpu" for t in tensors), name
    if device == "cpu":  # the default and an explicit CPU are one code path: the same numbers
        again = Session.create(tiny_config(tmp_path, run_dir=str(tmp_path / "default"))).run()
        assert [e["successes"] for e in again["evaluations"]] == [e["successes"] for e in metrics["evaluations"]]
        assert again["totals"] == metrics["totals"]


@pytest.mark.slow
def test_resume_can_move_a_session_to_another_device(tmp_path):
    cfg = tiny_config(tmp_path, episodes=2, eval_every=2)
    Session.create(cfg).run()
    session = Session.open(tmp_path / "run", device=DEVICES[-1])
    assert session.cfg.device == DEVICES[-1] and session.adapter.device == torch.device(DEVICES[-1])
    session.close()
