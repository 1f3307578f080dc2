import pytest
import torch
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.data.buffers import DualReplayBuffer
from fdtorchrl.inversion.transform import ActionInversion

from conftest import LinearFieldPolicy


def _corrections(policy, n):
    obs = torch.randn(n, 3)
    noise = torch.randn(n, *policy.noise_shape)
    return TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: policy.sample(obs, noise)}, [n]), noise


def _autonomous(policy, n):
    return TensorDict({keys.OBS: torch.randn(n, 3), keys.NOISE_TARGET: torch.randn(n, *policy.noise_shape)}, [n])


class CountingInversion(ActionInversion):
    calls = 0

    def invert(self, td):
        type(self).calls += td.batch_size[0]
        return super().invert(td)


def test_inversion_runs_once_per_item_on_the_write_path():
    policy = LinearFieldPolicy(rate=-1.0)
    inversion = CountingInversion(policy, num_iters=30, max_recon_error=1e-6)
    buffers = DualReplayBuffer(inversion, batch_size=8)
    data, noise = _corrections(policy, 10)
    assert buffers.extend_interventions(data) == 10
    for _ in range(5):
        buffers.sample()
    assert CountingInversion.calls == 10  # inverted when written, never when sampled
    torch.testing.assert_close(buffers.interventions[:][keys.NOISE_TARGET], noise, rtol=0, atol=1e-5)


def test_every_batch_is_exactly_half_from_each_buffer():
    policy = LinearFieldPolicy(rate=-1.0)
    buffers = DualReplayBuffer(ActionInversion(policy, num_iters=20), batch_size=32)
    buffers.extend_interventions(_corrections(policy, 5)[0])  # few interventions ...
    buffers.extend_autonomous(_autonomous(policy, 500))  # ... many autonomous chunks
    for _ in range(20):
        batch = buffers.sample()
        ids = batch.get(("index", "buffer_ids"))
        assert batch.batch_size == torch.Size([32])
        assert int((ids == 0).sum()) == 16 and int((ids == 1).sum()) == 16


def test_empty_autonomous_buffer_samples_interventions_alone():
    policy = LinearFieldPolicy(rate=-1.0)
    buffers = DualReplayBuffer(ActionInversion(policy, num_iters=20), batch_size=8)
    with pytest.raises(RuntimeError, match="both replay buffers are empty"):
        buffers.sample()
    data, _ = _corrections(policy, 3)
    buffers.extend_interventions(data)
    batch = buffers.sample()
    assert batch.batch_size == torch.Size([8])
    assert keys.EXPERT_CHUNK in batch.keys()  # came from the intervention buffer


def test_empty_intervention_buffer_samples_autonomous_alone():
    policy = LinearFieldPolicy(rate=-1.0)
    buffers = DualReplayBuffer(ActionInversion(policy), batch_size=8)
    buffers.extend_autonomous(_autonomous(policy, 3))
    assert buffers.sample().batch_size == torch.Size([8])


def test_rejected_chunk_leaves_stored_data_untouched():
    policy = LinearFieldPolicy(rate=-1.0)
    buffers = DualReplayBuffer(ActionInversion(policy, num_iters=20), batch_size=8)
    data, _ = _corrections(policy, 4)
    buffers.extend_interventions(data)
    before = buffers.interventions[:].clone()
    bad, _ = _corrections(policy, 3)
    bad[keys.EXPERT_CHUNK][1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        buffers.extend_interventions(bad)
    wrong = TensorDict({keys.OBS: torch.randn(2, 3), keys.EXPERT_CHUNK: torch.randn(2, 5, 2)}, [2])
    with pytest.raises(ValueError, match="shape"):
        buffers.extend_interventions(wrong)
    after = buffers.interventions[:]
    assert len(buffers.interventions) == 4
    assert (before == after).all()


def test_odd_batch_size_is_refused():
    with pytest.raises(ValueError, match="even"):
        DualReplayBuffer(None, batch_size=7)


def test_flowdagger_update_moves_only_the_noise_policy_and_ema_lags_it():
    from fdtorchrl.algorithms import build, make_config

    base = LinearFieldPolicy(rate=-1.0)
    config = make_config("flowdagger", updates_per_episode=5, batch_size=8, ema_decay=0.9, max_noise_sq_norm=None)
    adapter = build("flowdagger", base, obs_dim=3, config=config)
    data, _ = _corrections(base, 6)
    adapter.buffers.extend_interventions(data)
    base_before = [p.clone() for p in base.parameters()]
    trained_before = [p.clone() for p in adapter.noise_policy.parameters()]
    metrics = adapter.update()
    assert metrics["updates"] == 5 and adapter.num_updates == 5
    assert all(torch.equal(a, b) for a, b in zip(base_before, base.parameters()))  # frozen, bit for bit
    trained = list(adapter.noise_policy.parameters())
    deployed = list(adapter.deployed.parameters())
    moved = lambda ps: sum((p - q).abs().sum().item() for p, q in zip(ps, trained_before))  # noqa: E731
    assert moved(trained) > 0
    assert 0 < moved(deployed) < moved(trained)  # the EMA follows, more slowly
    assert adapter.actor.noise_source is adapter.deployed
