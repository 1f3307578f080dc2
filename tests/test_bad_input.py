"""Bad input where data enters: named errors or counted drops, and nothing stored changes."""
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from tensordict import TensorDict

from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.bounds import ActionBounds
from fdtorchrl.operators.base import Operator
from fdtorchrl.operators.gating import RandomStepGate
from fdtorchrl.operators.intervention import InterventionPolicy
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from fdtorchrl.testing import LAYOUT_DEFECTS, VALUE_DEFECTS, check_rejected, malformed_corrections, stored_bytes
from tiny import ZeroExecutor

OBS_DIM, NOISE_SHAPE = 39, (4, 4)
BOUNDS = ActionBounds.box(-1.0, 1.0, 4)  # MetaWorld's, as a session reads them from its env


@pytest.fixture(scope="module")
def adapter(tmp_path_factory):
    torch.manual_seed(0)
    base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=OBS_DIM, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()
    config = make_config("flowdagger", max_recon_error=None, max_noise_sq_norm=None)
    fd = build("flowdagger", base, obs_dim=OBS_DIM, config=config, storage_dir=tmp_path_factory.mktemp("buffers"), bounds=BOUNDS)
    good = TensorDict({keys.OBS: torch.randn(8, OBS_DIM), keys.EXPERT_CHUNK: torch.rand(8, *NOISE_SHAPE) * 2 - 1}, [8])
    assert fd.observe_corrections(good)["kept"] == 8  # something stored that must not change
    return fd


def test_malformed_corrections_raise_or_are_dropped_and_stored_bytes_do_not_change(adapter):
    counts = {"raised": 0, "dropped": 0}

    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(case=malformed_corrections(OBS_DIM, NOISE_SHAPE, bounds=BOUNDS))
    def feed(case):
        counts[check_rejected(adapter, *case)] += 1  # raises if an input got through or changed a stored byte

    feed()
    assert counts["raised"] > 0 and counts["dropped"] > 0, counts  # both kinds of defect were generated


def test_a_mixed_batch_keeps_the_good_rows_only(adapter):
    chunks = torch.rand(5, *NOISE_SHAPE) * 2 - 1
    chunks[1, 0, 0] = float("nan")
    chunks[3, 2, 1] = 7.0
    n_before = len(adapter.corrections)
    prefix = adapter.corrections[:n_before].clone()
    out = adapter.observe_corrections(TensorDict({keys.OBS: torch.randn(5, OBS_DIM), keys.EXPERT_CHUNK: chunks}, [5]))
    assert out["rejected"] == 2 and len(adapter.corrections) == n_before + 3
    assert torch.equal(adapter.corrections[:n_before][keys.EXPERT_CHUNK], prefix[keys.EXPERT_CHUNK])
    assert torch.equal(adapter.corrections[n_before:][keys.EXPERT_CHUNK], chunks[[0, 2, 4]])


def test_defect_lists_are_disjoint_and_the_digest_sees_a_change(adapter):
    assert not set(LAYOUT_DEFECTS) & set(VALUE_DEFECTS)
    before = stored_bytes(adapter)
    adapter.observe_corrections(TensorDict({keys.OBS: torch.randn(1, OBS_DIM), keys.EXPERT_CHUNK: torch.zeros(1, *NOISE_SHAPE)}, [1]))
    assert stored_bytes(adapter) != before


class BadOperator(Operator):
    def __init__(self, action):
        self.action = action

    def act(self, obs):
        return self.action.expand(obs.shape[0], *self.action.shape[-1:]) if self.action.ndim else self.action


@pytest.mark.parametrize(
    "action, match",
    [
        (torch.tensor([0.1, float("nan"), 0.0, 0.0]), r"returned \[0.1.*nan.*for env 0 \(dim 1 is nan\), expected finite actions in \[-1, 1\] in each of its 4 dims$"),
        (torch.tensor([0.0, 0.0, 3.5, 0.0]), r"3.5.*\(dim 2 = 3.5 is outside \[-1, 1\]\), expected finite actions in \[-1, 1\]"),
        (torch.zeros(3), r"returned \[2, 3\], expected a tensor of shape \[B, A\] = \[2, 4\]"),
        (torch.zeros(4, dtype=torch.long), "dtype torch.int64, expected a floating dtype"),
    ],
)
def test_an_operator_action_is_checked_where_it_enters(action, match):
    policy = InterventionPolicy(ZeroExecutor(), BadOperator(action), RandomStepGate(low=0, high=1), takeover_steps=2, bounds=BOUNDS)
    td = TensorDict({keys.OBS: torch.zeros(2, OBS_DIM), keys.STEP_COUNT: torch.zeros(2, 1, dtype=torch.long)}, [2])
    with pytest.raises(ValueError, match=match):
        policy(td)


def test_flowdagger_refuses_a_base_whose_sampler_is_not_deterministic():
    from fdtorchrl.policies.base import NonInvertibleSamplerError

    class Noisy(FlowMatchingPolicy):  # claims to be deterministic, but adds fresh noise per sample
        def sample(self, obs, noise):
            return super().sample(obs, noise) + 1e-3 * torch.randn_like(noise)

    base = Noisy(FlowMatchingConfig(obs_dim=OBS_DIM, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()
    with pytest.raises(NonInvertibleSamplerError, match=r"Noisy.sample is not deterministic given its noise \(deterministic=True, two samples from the same noise differ by up to"):
        build("flowdagger", base, obs_dim=OBS_DIM)


def test_a_noise_policy_trained_on_another_base_is_refused(tmp_path):
    from fdtorchrl.runs import steer

    cfg = FlowMatchingConfig(obs_dim=OBS_DIM, action_dim=4, horizon=4, hidden=16, cond_dim=8, depth=1)
    base, other = FlowMatchingPolicy(cfg).freeze(), FlowMatchingPolicy(cfg).freeze()
    fd = build("flowdagger", base, obs_dim=OBS_DIM)
    torch.save(fd.checkpoints()["noise_policy"], tmp_path / "noise_policy.pt")
    steer(base, tmp_path / "noise_policy.pt")  # its own base: fine
    with pytest.raises(ValueError, match=r"was trained on base [0-9a-f]{16}, not on this base \([0-9a-f]{16}\)"):
        steer(other, tmp_path / "noise_policy.pt")
