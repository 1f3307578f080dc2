"""Losses plug in: a registry by name, every loss_* term summed and logged, TorchRL keys and target parameters."""
import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from fdtorchrl import keys
from fdtorchrl.algorithms import build, make_config
from fdtorchrl.modules.noise_policy import make_noise_policy
from fdtorchrl.objectives import LOSSES, FlowDAggerLoss, register_loss, sum_losses
from fdtorchrl.policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy

from conftest import LinearFieldPolicy
from docs_blocks import doc_block

LOSS_PAGE = "how-to/extend.md"


@pytest.fixture
def readme_loss():
    """The docs' "Add a loss" block (docs/how-to/extend.md), run as written; unregistered afterwards."""
    namespace: dict = {}
    exec(compile(doc_block(LOSS_PAGE, "loss-recipe"), f"docs/{LOSS_PAGE}", "exec"), namespace)
    yield namespace
    LOSSES.unregister("flowdagger_typical")


def _flowdagger(base, seed=0, **config):
    """A FlowDAgger adapter on ``base`` with 12 exact corrections and 12 autonomous chunks, seeded."""
    torch.manual_seed(seed)
    cfg = make_config("flowdagger", **{"updates_per_episode": 5, "batch_size": 8, "hidden": 16, "max_noise_sq_norm": None, **config})
    adapter = build("flowdagger", base, obs_dim=3, config=cfg)
    g = torch.Generator().manual_seed(seed + 1)
    obs = torch.randn(12, 3, generator=g)
    adapter.buffers.extend_interventions(TensorDict({keys.OBS: obs, keys.EXPERT_CHUNK: base.sample(obs, torch.randn(12, *base.noise_shape, generator=g))}, [12]))
    adapter.buffers.extend_autonomous(TensorDict({keys.OBS: torch.randn(12, 3, generator=g), keys.NOISE_TARGET: torch.randn(12, *base.noise_shape, generator=g)}, [12]))
    return adapter


def _weights(module):
    return [p.detach().clone() for p in module.parameters()]


def test_readme_add_a_loss_trains_its_extra_term(readme_loss, monkeypatch):
    base = LinearFieldPolicy(rate=-1.0)
    plain, typical = _flowdagger(base), _flowdagger(base, loss="flowdagger_typical")
    assert type(typical.loss) is readme_loss["TypicalFlowDAggerLoss"]
    m_plain, m_typical = plain.update(), typical.update()
    assert readme_loss["LOSS_TYPICAL"] not in m_plain
    assert m_typical["updates"] == 5 and m_typical[readme_loss["LOSS_TYPICAL"]] > 0 and m_typical[keys.LOSS_NOISE] > 0  # both terms, logged
    moved = [(a - b).abs().max().item() for a, b in zip(_weights(plain.noise_policy), _weights(typical.noise_policy))]
    assert max(moved) > 1e-6  # the extra term changed the trained weights

    monkeypatch.setattr(readme_loss["TypicalFlowDAggerLoss"], "weight", 0.0)
    silent = _flowdagger(base, loss="flowdagger_typical")
    silent.update()
    assert all(torch.equal(a, b) for a, b in zip(_weights(plain.noise_policy), _weights(silent.noise_policy)))  # ... and only it


def test_an_unknown_loss_name_fails_when_the_config_is_built():
    with pytest.raises(ValueError, match=r"unknown loss 'l1'; known: \[.*'flowdagger'.*\]"):
        make_config("flowdagger", loss="l1")


def test_register_loss_refuses_a_taken_name_and_a_non_loss():
    with pytest.raises(ValueError, match="'flowdagger' is already registered"):
        register_loss("flowdagger")(type("Other", (FlowDAggerLoss,), {}))
    with pytest.raises(TypeError, match="must be a torchrl LossModule subclass"):
        register_loss("not_a_loss")(torch.nn.MSELoss)
    assert "not_a_loss" not in LOSSES


def test_flowdagger_loss_declares_its_keys_and_set_keys_renames_them():
    loss = FlowDAggerLoss(make_noise_policy(3, (2, 2), hidden=8, depth=1))
    assert set(loss._AcceptedKeys.__dataclass_fields__) == {"observation", "noise_target", "noise"}
    obs, target = torch.randn(5, 3), torch.randn(5, 2, 2)
    loss.noise_policy_params.get(("module", "mlp", "2", "weight")).data.normal_()  # a non-zero prediction
    expected = loss(TensorDict({keys.OBS: obs, keys.NOISE_TARGET: target}, [5]))[keys.LOSS_NOISE]
    loss.set_keys(observation="obs", noise_target="w_star")
    assert loss.in_keys[:2] == ["obs", "w_star"]
    renamed = loss(TensorDict({"obs": obs, "w_star": target}, [5]))[keys.LOSS_NOISE]  # no "observation" in the batch
    assert torch.equal(renamed, expected)
    with pytest.raises(KeyError):
        loss(TensorDict({keys.OBS: obs, keys.NOISE_TARGET: target}, [5]))
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(action="a")


def test_sum_losses_sums_every_loss_term_and_reports_each_scalar():
    a, b = torch.tensor(2.0, requires_grad=True), torch.tensor(3.0, requires_grad=True)
    total, terms = sum_losses(TensorDict({"loss_a": a * 1.0, "loss_b": b * b, "alpha": torch.tensor(0.5), "pred": torch.ones(4)}, []))
    total.backward()
    assert float(total.detach()) == 11.0 and terms == {"loss_a": 2.0, "loss_b": 9.0, "alpha": 0.5}
    assert a.grad == 1.0 and b.grad == 6.0
    with pytest.raises(ValueError, match="loss term 'loss_v' must be a scalar, got shape \\(3,\\)"):
        sum_losses(TensorDict({"loss_v": torch.ones(3)}, []))
    with pytest.raises(ValueError, match="no loss_\\* entry"):
        sum_losses(TensorDict({"alpha": torch.tensor(1.0)}, []))


def test_ema_is_the_losss_target_parameters_under_soft_update_and_resumes():
    base = LinearFieldPolicy(rate=-1.0)
    adapter = _flowdagger(base, ema_decay=0.9, updates_per_episode=1)
    assert isinstance(adapter.target_update, SoftUpdate) and adapter.deployed is not adapter.noise_policy
    target = adapter.loss.target_noise_policy_params
    shared = {name: p.data_ptr() == target.get(tuple(name.split("."))).data_ptr() for name, p in adapter.deployed.named_parameters()}
    assert all(shared.values())  # the deployed module's weights are the target parameters
    before = _weights(adapter.deployed)
    adapter.update()
    for ema, old, new in zip(_weights(adapter.deployed), before, _weights(adapter.noise_policy)):
        torch.testing.assert_close(ema, 0.9 * old + 0.1 * new)
    assert not all(torch.equal(a, b) for a, b in zip(before, _weights(adapter.deployed)))

    resumed = _flowdagger(base, seed=5, ema_decay=0.9, updates_per_episode=1)
    saved = io.BytesIO()
    torch.save(adapter.state_dict(), saved)  # as a session checkpoint does (no tensor shared with the live adapter)
    saved.seek(0)
    resumed.load_state_dict(torch.load(saved, weights_only=True))
    assert all(torch.equal(a, b) for a, b in zip(_weights(adapter.deployed), _weights(resumed.deployed)))
    torch.manual_seed(7)
    adapter.update()
    torch.manual_seed(7)
    resumed.update()
    assert all(torch.equal(a, b) for a, b in zip(_weights(adapter.deployed), _weights(resumed.deployed)))  # the EMA state went through state_dict


def test_without_ema_the_trained_module_is_deployed():
    adapter = _flowdagger(LinearFieldPolicy(rate=-1.0))
    assert adapter.target_update is None and adapter.deployed is adapter.noise_policy


def _fm_base():
    torch.manual_seed(0)
    return FlowMatchingPolicy(FlowMatchingConfig(obs_dim=5, action_dim=2, horizon=4, hidden=16, cond_dim=8, depth=1)).freeze()


@pytest.mark.parametrize(("algorithm", "terms"), [("sft", [keys.LOSS_GENERATIVE]), ("lora_dagger", [keys.LOSS_GENERATIVE]), ("residual_dagger", [keys.LOSS_RESIDUAL])])
def test_supervised_baselines_return_their_loss_terms(algorithm, terms):
    adapter = build(algorithm, _fm_base(), obs_dim=5, config=make_config(algorithm, updates_per_episode=3, batch_size=8))
    g = torch.Generator().manual_seed(2)
    data = {keys.OBS: torch.randn(16, 5, generator=g), keys.EXPERT_CHUNK: torch.randn(16, 4, 2, generator=g)}
    data[keys.BASE_CHUNK] = torch.zeros(16, 4, 2)
    data[keys.RESIDUAL_TARGET] = data[keys.EXPERT_CHUNK]
    adapter.buffer.extend(TensorDict(data, [16]))
    metrics = adapter.update()
    assert metrics["updates"] == 3 and all(metrics[t] > 0 for t in terms)


def test_dsrl_trains_and_logs_every_sac_loss_term():
    adapter = build("dsrl", _fm_base(), obs_dim=5, config=make_config("dsrl", updates_per_episode=2, batch_size=8, learning_starts=8, hidden=16))
    g = torch.Generator().manual_seed(4)
    flags = torch.zeros(16, 1, dtype=torch.bool)
    next_ = {keys.OBS: torch.randn(16, 5, generator=g), keys.REWARD: torch.rand(16, 1, generator=g), keys.DONE: flags, keys.TERMINATED: flags, keys.TRUNCATED: flags}
    adapter.buffer.extend(TensorDict({keys.OBS: torch.randn(16, 5, generator=g), keys.ACTION: torch.rand(16, 8, generator=g) * 2 - 1, keys.NEXT: next_}, [16]))
    alpha_before = adapter.loss.log_alpha.detach().clone()
    metrics = adapter.update()
    assert {"loss_actor", "loss_qvalue", "loss_alpha", "alpha"} <= set(metrics)
    assert not torch.equal(alpha_before, adapter.loss.log_alpha.detach())  # loss_alpha was in the summed total


def test_the_prediction_uses_the_loss_parameters_whether_or_not_the_module_holds_them():
    import copy

    torch.manual_seed(0)
    policy = make_noise_policy(3, (2, 2))
    loss = FlowDAggerLoss(policy)
    with torch.no_grad():
        for p in policy.parameters():  # in place: the module's parameters are the loss's
            p.normal_()
    batch = TensorDict({"observation": torch.randn(5, 3), "noise_target": torch.randn(5, 2, 2)}, [5])
    direct = loss.predict(batch)
    assert loss._holds_own_params()  # the fast path: no swap
    assert torch.equal(direct, policy(TensorDict({"observation": batch["observation"]}, [5]))["noise"])
    assert direct.abs().sum() > 0
    twin = copy.deepcopy(loss)  # the copy's module no longer holds its loss's tensors
    with torch.no_grad():
        for p in twin.noise_policy.parameters():  # the module's own weights, not the loss's
            p.add_(1.0)
    assert not twin._holds_own_params()
    torch.testing.assert_close(twin.predict(batch), direct)
    first = policy.module.mlp[0]
    first.weight = torch.nn.Parameter(first.weight.detach() + 1.0)  # one tensor replaced on the module alone
    assert not loss._holds_own_params()
    torch.testing.assert_close(loss.predict(batch), direct)
    loss.double()  # cast: the loss lists its (new) tensors again rather than the float32 ones it listed before
    assert {t.dtype for t in loss._leaves() if t is not None} == {torch.float64}
    torch.testing.assert_close(loss.predict(batch.double()), direct.double(), atol=1e-4, rtol=1e-4)  # float64 of the same weights


def test_every_algorithms_loss_is_a_torchrl_loss_module_with_set_keys():
    """Every trained algorithm's loss is a TorchRL LossModule reading its keys through set_keys (DSRL's is TorchRL's SACLoss)."""
    from torchrl.objectives import LossModule

    from fdtorchrl.objectives import GenerativeLoss, ResidualLoss

    base = FlowMatchingPolicy(FlowMatchingConfig(obs_dim=3, action_dim=2, horizon=4, num_steps=4, hidden=16, depth=1)).freeze()
    kinds = {"flowdagger": FlowDAggerLoss, "sft": GenerativeLoss, "lora_dagger": GenerativeLoss, "residual_dagger": ResidualLoss, "dsrl": LossModule}
    for name, kind in kinds.items():
        adapter = build(name, base, obs_dim=3, config=make_config(name, batch_size=8))
        assert isinstance(adapter.loss, LossModule) and isinstance(adapter.loss, kind), name
    loss = build("residual_dagger", base, obs_dim=3, config=make_config("residual_dagger", batch_size=8)).loss
    batch = TensorDict({"obs": torch.randn(6, 3), "base_chunk": torch.zeros(6, 4, 2), "residual_target": torch.ones(6, 4, 2)}, [6])
    with pytest.raises(KeyError):
        loss(batch)  # "observation" is not there
    loss.set_keys(observation="obs")
    assert loss(batch)["loss_residual"] > 0
