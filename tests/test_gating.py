import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from fdtorchrl import keys
from fdtorchrl.operators.base import Operator
from fdtorchrl.operators.gating import AnyGate, DisagreementGate, RandomStepGate
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.policies.steered import ChunkExecutor


def _td(step, proposed, expert):
    n = len(step)
    return TensorDict(
        {keys.STEP_COUNT: torch.tensor(step)[:, None], keys.PROPOSED_ACTION: torch.tensor(proposed), keys.EXPERT_ACTION: torch.tensor(expert)}, [n]
    )


def test_disagreement_gate_fires_above_threshold_only():
    gate = DisagreementGate(threshold=0.5, min_step=2)
    td = _td([5, 5, 1], [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], [[0.3, 0.3], [0.6, 0.0], [1.0, 1.0]])
    assert gate(td).tolist() == [False, True, False]  # 0.42 < 0.5; 0.6 > 0.5; too early


def test_random_step_gate_fires_once_at_its_drawn_step():
    gate = RandomStepGate(low=3, high=10, generator=torch.Generator().manual_seed(0))
    fired = torch.zeros(4, 20, dtype=torch.bool)
    state = {}
    for t in range(20):  # the drawn step is carried in the tensordict, as an env's primer carries it
        td = _td([t] * 4, [[0.0]] * 4, [[0.0]] * 4).update(state)
        fired[:, t] = gate(td)
        state = {keys.TAKEOVER_AT: td.get(keys.TAKEOVER_AT)}
    assert (fired.sum(1) == 1).all()
    at = fired.float().argmax(1)
    assert ((at >= 3) & (at < 10)).all()
    with pytest.raises(ValueError, match="low < high"):
        RandomStepGate(low=5, high=5)


def test_any_gate_is_the_union():
    g = AnyGate(DisagreementGate(threshold=0.5), DisagreementGate(threshold=2.0))
    assert g(_td([0, 0], [[0.0], [0.0]], [[1.0], [0.1]])).tolist() == [True, False]


class ConstantChunks(TensorDictModuleBase):
    """Chunks whose actions count up: chunk c has actions 100*c + h."""

    def __init__(self, horizon):
        super().__init__()
        self.in_keys, self.out_keys = [keys.OBS], [keys.ACTION_CHUNK, keys.NOISE]
        self.horizon, self.calls = horizon, 0

    def forward(self, td):
        n = td.batch_size[0]
        chunk = (100.0 * self.calls + torch.arange(self.horizon, dtype=torch.float32))[None, :, None].expand(n, -1, 1)
        self.calls += 1
        td.set(keys.ACTION_CHUNK, chunk.clone())
        td.set(keys.NOISE, torch.zeros(n, self.horizon, 1))
        return td


class MinusOne(Operator):
    def act(self, obs):
        return -torch.ones(obs.shape[0], 1)


def _carry(prev, t):
    """The next step's input: a new observation and step count, the per-env state of ``prev`` carried over."""
    state = prev.select(keys.ACTION_CHUNK, keys.NOISE, keys.CHUNK_OFFSET, keys.TAKEOVER_LEFT, keys.TAKEOVER_AT, strict=False)
    return TensorDict({keys.OBS: torch.zeros(1, 3), keys.STEP_COUNT: torch.tensor([[t]])}, [1]).update(state)


def test_executor_plays_chunk_prefix_then_replans():
    ex = ChunkExecutor(ConstantChunks(horizon=4), execute_steps=2)
    actions, starts = [], []
    td = TensorDict({}, [1])
    for t in range(5):
        td = ex(_carry(td, t))
        actions.append(td[keys.ACTION].item())
        starts.append(td[keys.CHUNK_START].item())
    assert actions == [0.0, 1.0, 100.0, 101.0, 200.0]
    assert starts == [True, False, True, False, True]


def test_takeover_lasts_its_span_then_hands_back_with_a_fresh_chunk():
    policy = InterventionPolicy(
        ChunkExecutor(ConstantChunks(horizon=4), execute_steps=4), MinusOne(), RandomStepGate(low=1, high=2), takeover_steps=3
    )
    out = []
    td = TensorDict({}, [1])
    for t in range(7):
        td = policy(_carry(td, t))
        out.append((td[keys.ACTION].item(), td[keys.INTERVENED].item()))
    assert [iv for _, iv in out] == [False, True, True, True, False, False, False]
    assert [a for a, iv in out if iv] == [-1.0, -1.0, -1.0]
    # after hand-back at t=4 the executor starts a new chunk (first action 100*c + 0)
    assert out[4][0] % 100 == 0 and out[5][0] == out[4][0] + 1
