import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers import Sampler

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
    steering = adapter.actor.noise_source  # deployed by a switch that weight sync carries, not by a module swap
    assert steering.policy is adapter.deployed and bool(steering.use_policy)


def _filled(tmp_path, n_int, n_auto, batch_size):
    buffers = DualReplayBuffer(None, batch_size=batch_size, directory=tmp_path / "buffers")
    g = torch.Generator().manual_seed(1)
    data = {keys.OBS: torch.randn(n_int, 3, generator=g), keys.NOISE_TARGET: torch.randn(n_int, 4, 2, generator=g), keys.EXPERT_CHUNK: torch.randn(n_int, 4, 2, generator=g)}
    buffers.extend_interventions(TensorDict(data, [n_int]))
    buffers.extend_autonomous(TensorDict({keys.OBS: torch.randn(n_auto, 3, generator=g), keys.NOISE_TARGET: torch.randn(n_auto, 4, 2, generator=g)}, [n_auto]))
    return buffers


def _chi_square_bound(df, z=4.0):
    """Upper ``z``-sigma quantile of a chi-square with ``df`` degrees of freedom (Wilson-Hilferty)."""
    return df * (1 - 2 / (9 * df) + z * (2 / (9 * df)) ** 0.5) ** 3


def _one_at_a_time(buffers, n):
    return [buffers.sample() for _ in range(n)]


def _in_blocks(buffers, n):
    return list(buffers.batches(n, max_bytes=64 * 64 * 20))  # a small byte budget: blocks of a few batches (76-byte rows here), a shorter last one


@pytest.mark.parametrize("draw", [_one_at_a_time, _in_blocks], ids=["sample", "batches"])
def test_sampled_rows_exist_in_their_buffers_and_cover_each_uniformly(tmp_path, draw):
    buffers = _filled(tmp_path, 40, 60, batch_size=64)
    counts = [torch.zeros(40), torch.zeros(60)]
    batches = draw(buffers, 300)
    assert len(batches) == 300
    for batch in batches:
        ids, rows = batch.get(keys.BUFFER_IDS), batch.get((keys.INDEX, keys.INDEX))
        assert ids.tolist() == [0] * 32 + [1] * 32
        for b, rb in enumerate((buffers.interventions, buffers.autonomous)):
            stored = rb.storage[rows[ids == b]]
            assert torch.equal(batch[keys.OBS][ids == b], stored[keys.OBS])
            assert torch.equal(batch[keys.NOISE_TARGET][ids == b], stored[keys.NOISE_TARGET])
            counts[b] += torch.bincount(rows[ids == b], minlength=len(counts[b]))
    for c in counts:
        expected = c.sum() / len(c)
        chi2 = float(((c - expected) ** 2 / expected).sum())
        assert chi2 < _chi_square_bound(len(c) - 1), f"row counts {c.tolist()} are not uniform (chi2 = {chi2:.1f})"


def test_sampling_is_the_draws_of_torchrls_ensemble_from_the_global_rng(tmp_path):
    from torchrl.data import ReplayBufferEnsemble

    buffers = _filled(tmp_path, 40, 60, batch_size=16)
    ensemble = ReplayBufferEnsemble(buffers.interventions, buffers.autonomous, sample_from_all=True, batch_size=16)
    torch.manual_seed(7)
    ours = [buffers.sample() for _ in range(3)]
    torch.manual_seed(7)
    theirs = [ensemble.sample().reshape(-1) for _ in range(3)]
    for a, b in zip(ours, theirs):
        for key in (keys.OBS, keys.NOISE_TARGET, (keys.INDEX, keys.INDEX), keys.BUFFER_IDS):
            assert torch.equal(a.get(key), b.get(key)), key


def test_a_block_of_batches_is_one_ensemble_sample_dealt_out_in_order(tmp_path):
    from torchrl.data import ReplayBufferEnsemble

    buffers = _filled(tmp_path, 40, 60, batch_size=16)
    ensemble = ReplayBufferEnsemble(buffers.interventions, buffers.autonomous, sample_from_all=True, batch_size=5 * 16)
    torch.manual_seed(3)
    block = buffers.sample(num_batches=5)
    torch.manual_seed(3)
    theirs = ensemble.sample()  # [2, 40]: 40 intervention rows, then 40 autonomous rows
    assert block.batch_size == torch.Size([5, 16])
    for i in range(5):
        for key in (keys.OBS, keys.NOISE_TARGET, (keys.INDEX, keys.INDEX), keys.BUFFER_IDS):
            expected = torch.cat([theirs[b].get(key)[8 * i : 8 * (i + 1)] for b in (0, 1)])
            assert torch.equal(block[i].get(key), expected), (i, key)


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_a_bad_number_of_batches_is_refused(tmp_path, bad):
    buffers = _filled(tmp_path, 4, 4, batch_size=8)
    with pytest.raises(ValueError, match="num_batches must be a positive int"):
        buffers.sample(num_batches=bad)


def test_rows_rewritten_or_appended_after_a_sample_are_read(tmp_path):
    buffers = _filled(tmp_path, 4, 4, batch_size=8)
    buffers.sample()
    more = TensorDict({keys.OBS: torch.full((4, 3), 7.0), keys.NOISE_TARGET: torch.full((4, 4, 2), 7.0)}, [4])
    buffers.extend_autonomous(more)  # the buffer grows
    seen = torch.cat([buffers.sample()[keys.NOISE_TARGET][4:] for _ in range(20)])
    assert (seen == 7.0).all(1).all(1).any()
    buffers.interventions.empty()  # as FlowDAgger.reinvert does, then the same number of new rows
    refill = TensorDict({keys.OBS: torch.zeros(4, 3), keys.NOISE_TARGET: torch.full((4, 4, 2), -3.0), keys.EXPERT_CHUNK: torch.zeros(4, 4, 2)}, [4])
    buffers.extend_interventions(refill)
    assert (buffers.sample()[keys.NOISE_TARGET][:4] == -3.0).all()


class ProportionalSampler(Sampler):
    """A prioritized TorchRL sampler in plain torch (``PrioritizedSampler`` needs TorchRL's C++ extension):
    rows drawn in proportion to their priority (1 when written), with the importance weight ``(p / min p) ** -1``."""

    def __init__(self, capacity):
        self.priority = torch.zeros(capacity)

    def add(self, index):
        self.priority[index] = 1.0

    def extend(self, index):
        self.priority[index] = 1.0

    def sample(self, storage, batch_size):
        p = self.priority[: len(storage)]
        index = torch.multinomial(p, batch_size, replacement=True)
        return index, {"priority_weight": p.min() / p[index]}

    def update_priority(self, index, priority, *, storage=None):
        self.priority[index] = torch.as_tensor(priority, dtype=torch.float)

    def _empty(self):
        self.priority.zero_()

    def state_dict(self):
        return {"priority": self.priority.clone()}

    def load_state_dict(self, state_dict):
        self.priority.copy_(state_dict["priority"])

    def dumps(self, path):
        torch.save(self.state_dict(), Path(path).with_suffix(".pt"))

    def loads(self, path):
        self.load_state_dict(torch.load(Path(path).with_suffix(".pt"), weights_only=True))


def _torchrl_prioritized(capacity):
    from torchrl.data.replay_buffers import PrioritizedSampler

    try:
        return PrioritizedSampler(capacity, alpha=1.0, beta=1.0)
    except RuntimeError as err:  # its segment trees live in TorchRL's C++ extension, which may not load against this torch
        pytest.skip(f"TorchRL's PrioritizedSampler cannot be built here: {err}")


@pytest.mark.parametrize("make_sampler", [_torchrl_prioritized, ProportionalSampler], ids=["PrioritizedSampler", "plain_torch"])
def test_a_prioritized_intervention_buffer_keeps_its_weights_and_takes_priorities_back(make_sampler):
    torch.manual_seed(0)
    np.random.seed(0)  # TorchRL's PrioritizedSampler draws from numpy
    buffers = DualReplayBuffer(None, batch_size=32, capacity=64, samplers=(make_sampler(64), None))
    g = torch.Generator().manual_seed(2)
    buffers.extend_interventions(TensorDict({keys.OBS: torch.randn(10, 3, generator=g), keys.NOISE_TARGET: torch.randn(10, 4, 2, generator=g)}, [10]))
    buffers.extend_autonomous(TensorDict({keys.OBS: torch.randn(100, 3, generator=g), keys.NOISE_TARGET: torch.randn(100, 4, 2, generator=g)}, [100]))
    block = buffers.sample(num_batches=20)  # 320 intervention draws: every one of the 10 rows is drawn
    assert block.batch_size == torch.Size([20, 32]) and torch.allclose(block["priority_weight"], torch.ones(20, 32))  # equal priorities, uniform draws
    rows = block[keys.INDEX, keys.INDEX]
    td_error = torch.where(rows == 3, 1000.0, 1e-3)  # row 3 of the interventions becomes the one to replay
    block.set("td_error", td_error)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the autonomous rows (a RandomSampler) are skipped, not warned about
        buffers.update_tensordict_priority(block)
    for _ in range(10):
        batch = buffers.sample()
        ids, rows, weight = batch[keys.BUFFER_IDS], batch[keys.INDEX, keys.INDEX], batch["priority_weight"]
        assert ids.tolist() == [0] * 16 + [1] * 16  # still 50/50
        assert (rows[:16] == 3).sum() >= 15  # drawn about 10^6 times as often as any other row
        torch.testing.assert_close(weight[:16][rows[:16] == 3], torch.full_like(weight[:16][rows[:16] == 3], 1e-6), rtol=1e-3, atol=0)
        assert (weight[16:] == 1).all()  # a uniform draw needs no correction
        assert len(set(rows[16:].tolist())) > 8  # the autonomous buffer is still uniform
    buffers.update_priority(batch[keys.INDEX], torch.where(rows == 3, 1e-3, 1.0))  # and back: row 3 is now the rarest
    assert not (buffers.sample()[keys.INDEX, keys.INDEX][:16] == 3).all()
    with pytest.raises(ValueError, match=r"priority must hold one value per sampled row, of shape \(32,\), got \(31,\)"):
        buffers.update_priority(batch[keys.INDEX], torch.ones(31))
