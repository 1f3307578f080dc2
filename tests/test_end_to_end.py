"""A short run of the whole pipeline on a real MetaWorld task, with tiny settings."""
import json

import pytest
import torch

from fdtorchrl.session import run
from fdtorchrl.io import RunDirError, safe_torch_load
from fdtorchrl.pretrain import PretrainConfig
from tiny import tiny_config


@pytest.mark.slow
def test_flowdagger_run_trains_fills_both_buffers_and_keeps_base_frozen(tmp_path):
    metrics = run(tiny_config(tmp_path))
    totals = metrics["totals"]
    assert totals["updates"] == 12  # 3 episodes x 4 optimiser steps
    assert totals["intervened_episodes"] == 3 and totals["intervened_steps"] == 36
    assert totals["kept"] > 0 and totals["autonomous"] > 0  # both buffers filled
    assert totals["kept"] + totals["dropped"] == totals["corrections"]

    run_dir = tmp_path / "run"
    on_disk = json.loads((run_dir / "metrics.json").read_text())
    assert [e["episode"] for e in on_disk["evaluations"]] == [0, 3]
    assert (run_dir / "success_rate.png").stat().st_size > 0

    # the noise policy moved away from its zero-initialised output layer ...
    noise_sd = safe_torch_load(run_dir / "noise_policy.pt")["state_dict"]
    last = [k for k in noise_sd if k.endswith("weight")][-1]
    assert noise_sd[last].abs().sum() > 0
    # ... and the base policy is bit-for-bit the cached one
    cached = safe_torch_load(next((tmp_path / "cache").glob("base-*.pt")))["state_dict"]
    saved = safe_torch_load(run_dir / "base.pt")["state_dict"]
    assert all(torch.equal(cached[k], saved[k]) for k in cached)


@pytest.mark.slow
def test_load_run_restores_the_steered_policy(tmp_path):
    from tensordict import TensorDict

    from fdtorchrl.runs import load_run

    run(tiny_config(tmp_path, episodes=1, eval_every=1, eval_episodes=1))
    base, noise_policy, policy = load_run(tmp_path / "run")
    td = policy(TensorDict({"observation": torch.randn(3, 39)}, [3]))
    assert td["action_chunk"].shape == (3, *base.noise_shape)
    expected = base.sample(td["observation"], noise_policy(td.select("observation"))["noise"])
    torch.testing.assert_close(td["action_chunk"], expected)


@pytest.mark.slow
def test_load_run_of_a_gated_run_steers_through_the_gate_it_saved(tmp_path):
    import dataclasses

    from tensordict import TensorDict

    from fdtorchrl.runs import load_run

    cfg = tiny_config(tmp_path, episodes=1, eval_every=1, eval_episodes=1)
    run(dataclasses.replace(cfg, algo={**cfg.algo, "steer_gate": "density"}))
    saved = safe_torch_load(tmp_path / "run" / "noise_policy.pt")["gate"]
    assert saved["kind"] == "density" and saved["states"].shape[0] > 0  # fitted on the run's corrections
    base, noise_policy, policy = load_run(tmp_path / "run", generator=torch.Generator().manual_seed(7))
    far = torch.full((3, 39), 1e3)  # no correction near: the gate is closed, the noise is the base's own N(0, I) draw
    noise = policy(TensorDict({"observation": far}, [3]))["noise"]
    assert torch.equal(noise, torch.randn(3, *base.noise_shape, generator=torch.Generator().manual_seed(7)))
    assert not torch.equal(noise, noise_policy(TensorDict({"observation": far}, [3]))["noise"])

    ckpt = safe_torch_load(tmp_path / "run" / "noise_policy.pt")  # a gated run written before the gate was saved
    del ckpt["gate"]
    torch.save(ckpt, tmp_path / "run" / "noise_policy.pt")
    with pytest.raises(RunDirError, match="steered through a 'density' gate that this file does not hold"):
        load_run(tmp_path / "run")


@pytest.mark.slow
def test_load_run_of_a_run_that_never_updated_deploys_the_bases_own_noise(tmp_path):
    import dataclasses

    from tensordict import TensorDict

    from fdtorchrl.runs import load_run

    cfg = tiny_config(tmp_path, episodes=1, eval_every=1, eval_episodes=1)
    metrics = run(dataclasses.replace(cfg, updates_per_episode=0))
    assert metrics["totals"]["updates"] == 0
    base, noise_policy, policy = load_run(tmp_path / "run", generator=torch.Generator().manual_seed(3))
    obs = torch.randn(3, 39)
    noise = policy(TensorDict({"observation": obs}, [3]))["noise"]
    assert torch.equal(noise, torch.randn(3, *base.noise_shape, generator=torch.Generator().manual_seed(3)))  # as the run evaluated it
    assert not torch.equal(noise, noise_policy(TensorDict({"observation": obs}, [3]))["noise"])  # not the zero-initialised network


@pytest.mark.slow
def test_pretraining_is_deterministic_for_a_seed_and_cached(tmp_path, monkeypatch):
    import fdtorchrl.pretrain as pretrain
    from fdtorchrl.pretrain import load_or_pretrain, pretrain_base

    cfg = PretrainConfig(num_demos=2, train_steps=20, hidden=16, depth=1, batch_size=16, seed=3)
    a, b = pretrain_base(cfg, progress=False), pretrain_base(cfg, progress=False)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    c = pretrain_base(PretrainConfig(**{**cfg.__dict__, "seed": 4}), progress=False)
    assert not torch.equal(a.net[0].weight, c.net[0].weight)
    cached = load_or_pretrain(cfg, cache_dir=tmp_path, progress=False)
    assert len(list(tmp_path.glob("base-*.pt"))) == 1
    monkeypatch.setattr(pretrain, "pretrain_base", lambda *a, **k: pytest.fail("retrained instead of loading the cache"))
    again = load_or_pretrain(cfg, cache_dir=tmp_path, progress=False)
    assert all(torch.equal(x, y) for x, y in zip(cached.state_dict().values(), again.state_dict().values()))


@pytest.mark.slow
def test_a_run_is_reproducible_whether_or_not_the_base_was_cached(tmp_path):
    first = run(tiny_config(tmp_path, run_dir=str(tmp_path / "a")))  # pretrains the base
    second = run(tiny_config(tmp_path, run_dir=str(tmp_path / "b")))  # loads it from the cache
    assert first["totals"] == second["totals"]
    a = safe_torch_load(tmp_path / "a" / "noise_policy.pt")["state_dict"]
    b = safe_torch_load(tmp_path / "b" / "noise_policy.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_run_logs_metrics_with_torchrl_csv_logger(tmp_path):
    run(tiny_config(tmp_path, episodes=2, eval_every=1, eval_episodes=1))
    scalars = tmp_path / "run" / "logs" / "assembly-v3-flowdagger-s0" / "scalars"
    assert len((scalars / "eval" / "success_rate.csv").read_text().strip().splitlines()) == 3  # base + 2 evaluations
    assert len((scalars / "train" / "loss_noise.csv").read_text().strip().splitlines()) == 2  # one per episode


def test_unknown_or_missing_logger_is_named(tmp_path):
    with pytest.raises(ValueError, match="logger must be one of \\['csv', 'tensorboard', 'wandb'\\] or '', got 'mlflow'"):
        run(tiny_config(tmp_path, logger="mlflow", episodes=0))
