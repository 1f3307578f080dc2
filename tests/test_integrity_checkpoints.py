"""Crafted checkpoints: every base.pt, noise_policy.pt and session.pt is checked
before anything is built from it, each problem one RunDirError naming the file; load_run takes only this run's files."""
import dataclasses
import logging
import shutil

import pytest
import torch

from fdtorchrl.session import run
from fdtorchrl.io import RunDirError, atomic_json_dump, safe_torch_load
from fdtorchrl.policies import load_policy
from fdtorchrl.runs import load_noise_policy, load_run
from fdtorchrl.session import Session
from tiny import tiny_config


@pytest.fixture
def no_big_layer(monkeypatch):
    """Fail any real (not meta-device) ``nn.Linear`` of more than 10^8 weights before it is allocated."""
    real = torch.nn.Linear.__init__

    def guarded(self, in_features, out_features, *args, **kwargs):
        if in_features * out_features > 10**8 and torch.get_default_device().type != "meta":
            raise AssertionError(f"a {out_features} x {in_features} layer was allocated from a checkpoint's sizes")
        real(self, in_features, out_features, *args, **kwargs)

    monkeypatch.setattr(torch.nn.Linear, "__init__", guarded)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two finished tiny runs on the same (cached) base: ``a`` and ``b``."""
    tmp = tmp_path_factory.mktemp("runs")
    cfg = tiny_config(tmp, episodes=1, eval_every=1, eval_episodes=1, eval_in_background=False)
    run(cfg)
    run(dataclasses.replace(cfg, run_dir=str(tmp / "b")))
    return tmp / "run", tmp / "b"


def test_a_base_pt_with_a_huge_hidden_is_refused_without_allocating(tmp_path, metaworld_base, no_big_layer):
    ckpt = metaworld_base.checkpoint()
    ckpt["config"]["hidden"] = 200_000  # 160 GB of weights if built
    torch.save(ckpt, tmp_path / "base.pt")
    with pytest.raises(RunDirError, match=r"base\.pt: state_dict\['encoder.0.weight'\] is a torch.float32 tensor of shape \[16, 39\], the network needs .* \[200000, 39\]"):
        load_policy(tmp_path / "base.pt")


def test_a_noise_policy_pt_with_a_huge_hidden_is_refused_without_allocating(tmp_path, metaworld_base, no_big_layer):
    from fdtorchrl.algorithms import build, make_config

    ckpt = build("flowdagger", metaworld_base, obs_dim=39, config=make_config("flowdagger", hidden=16)).checkpoints()["noise_policy"]
    ckpt["hidden"] = 200_000
    torch.save(ckpt, tmp_path / "noise_policy.pt")
    with pytest.raises(RunDirError, match=r"noise_policy\.pt: state_dict\['mlp.0.weight'\] .* \[200000, 39\]"):
        load_noise_policy(tmp_path / "noise_policy.pt")


def test_a_list_as_base_pt_is_refused_naming_the_file(tmp_path):
    torch.save([1, 2, 3], tmp_path / "base.pt")
    with pytest.raises(RunDirError, match=r"base\.pt: the checkpoint should be a dict, got list"):
        load_policy(tmp_path / "base.pt")


def test_a_noise_policy_pt_of_only_a_state_dict_is_refused_naming_its_missing_keys(tmp_path):
    torch.save({"state_dict": {}}, tmp_path / "noise_policy.pt")
    with pytest.raises(RunDirError, match=r"noise_policy\.pt: the checkpoint: missing key\(s\) \['obs_dim', 'noise_shape', 'hidden', 'depth'\]"):
        load_noise_policy(tmp_path / "noise_policy.pt")


def test_a_session_pt_of_only_its_format_is_refused_naming_the_file(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    atomic_json_dump(dataclasses.asdict(tiny_config(tmp_path)), run_dir / "config.json")
    torch.save({"format": 1}, run_dir / "session.pt")
    with pytest.raises(RunDirError, match=r"session\.pt: the checkpoint: missing key\(s\) \['episode', .*'adapter'\]"):
        Session.open(run_dir)


@pytest.mark.slow
def test_a_session_pt_with_a_negative_counter_or_an_episode_past_the_config_is_refused(runs, tmp_path):
    for key, change in [("'num_updates'\\] is -1", lambda s: s["adapter"]["counters"].update(num_updates=-1)), ("records episode 9, past the config's episodes \\(1\\)", lambda s: s.update(episode=9))]:
        run_dir = tmp_path / "run"
        shutil.rmtree(run_dir, ignore_errors=True)
        shutil.copytree(runs[0], run_dir)
        state = safe_torch_load(run_dir / "session.pt")
        change(state)
        torch.save(state, run_dir / "session.pt")
        with pytest.raises(RunDirError, match=rf"session\.pt: .*{key}"):
            Session.open(run_dir)


def test_an_adapter_state_that_does_not_fit_is_one_line(metaworld_base):
    from fdtorchrl.algorithms import build, make_config

    adapter = build("flowdagger", metaworld_base, obs_dim=39, config=make_config("flowdagger", hidden=16))
    state = adapter.state_dict()
    state["objects"]["noise_policy"]["module.mlp.0.weight"] = torch.zeros(3, 3)
    with pytest.raises(ValueError, match=r"^the adapter's 'noise_policy'\['module.mlp.0.weight'\] is a torch.float32 tensor of shape \[3, 3\], the network needs .* \[16, 39\]$"):
        adapter.load_state_dict(state)


@pytest.mark.slow
def test_load_run_refuses_a_noise_policy_pt_of_another_run_on_the_same_base(runs):
    a, b = runs
    assert safe_torch_load(a / "base.pt")["state_dict"].keys() == safe_torch_load(b / "base.pt")["state_dict"].keys()
    shutil.copy(b / "noise_policy.pt", a / "noise_policy.pt.b")
    (a / "noise_policy.pt").rename(a / "noise_policy.pt.a")
    (a / "noise_policy.pt.b").rename(a / "noise_policy.pt")
    try:
        with pytest.raises(RunDirError, match=r"noise_policy\.pt: was written by run [0-9a-f]{16}, but .*session\.pt records run [0-9a-f]{16}: it is another run's file"):
            load_run(a)
    finally:
        (a / "noise_policy.pt.a").replace(a / "noise_policy.pt")


@pytest.mark.slow
def test_load_run_takes_its_own_run_also_after_a_resume_and_warns_on_a_file_without_a_run_id(runs, caplog):
    a, _ = runs
    run_id = safe_torch_load(a / "session.pt")["run_id"]
    assert safe_torch_load(a / "noise_policy.pt")["run_id"] == run_id
    Session.open(a).run()  # finished: resumed, it writes its files again under the same run id
    assert safe_torch_load(a / "noise_policy.pt")["run_id"] == run_id
    with caplog.at_level(logging.WARNING, logger="fdtorchrl.runs"):
        load_run(a)
    assert "origin cannot be checked" not in caplog.text
    ckpt = safe_torch_load(a / "noise_policy.pt")
    del ckpt["run_id"]  # a file from before run ids were recorded
    torch.save(ckpt, a / "noise_policy.pt")
    with caplog.at_level(logging.WARNING, logger="fdtorchrl.runs"):
        load_run(a)
    assert "noise_policy.pt: its origin cannot be checked" in caplog.text
