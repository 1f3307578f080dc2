import pytest

from fdtorchrl.algorithms import ALGORITHMS, build, make_config
from fdtorchrl.algorithms.flowdagger import FlowDAgger, FlowDAggerConfig
from fdtorchrl.algorithms.frozen import FrozenBase
from fdtorchrl.config import apply_overrides
from fdtorchrl.experiment import ExperimentConfig

from conftest import LinearFieldPolicy


def test_registry_builds_the_bundle_for_each_name():
    base = LinearFieldPolicy(rate=-1.0)
    assert isinstance(build("flowdagger", base, obs_dim=3), FlowDAgger)
    assert isinstance(build("frozen", base, obs_dim=3), FrozenBase)
    assert {"flowdagger", "frozen"} <= set(ALGORITHMS)


def test_unknown_algorithm_lists_known_ones():
    with pytest.raises(KeyError, match=r"unknown algorithm 'sac'.*'flowdagger', 'frozen'"):
        build("sac", LinearFieldPolicy(rate=-1.0), obs_dim=3)


def test_make_config_applies_overrides_and_refuses_unknown_fields():
    cfg = make_config("flowdagger", lr=3e-4, inverter_kwargs={"num_iters": 7})
    assert isinstance(cfg, FlowDAggerConfig) and cfg.lr == 3e-4 and cfg.inverter_kwargs == {"num_iters": 7}
    with pytest.raises(TypeError, match="no field"):
        make_config("flowdagger", learning_rate=1.0)
    with pytest.raises(ValueError, match="lr must be > 0, got -1"):
        make_config("flowdagger", lr=-1)


def test_cli_overrides_reach_nested_configs():
    cfg = apply_overrides(ExperimentConfig(), ["--episodes", "7", "--base.num_demos", "3", "--algo.lr", "0.001", "--takeover_steps", "none", "--progress", "false", "--random_takeover", "5,50"])
    assert cfg.episodes == 7 and cfg.base.num_demos == 3 and cfg.algo == {"lr": 0.001}
    assert cfg.takeover_steps is None and cfg.progress is False and cfg.random_takeover == (5, 50)
    with pytest.raises(ValueError, match="unknown option --episode"):
        apply_overrides(ExperimentConfig(), ["--episode", "3"])
    with pytest.raises(ValueError, match="--episodes expects int, got 'many'"):
        apply_overrides(ExperimentConfig(), ["--episodes", "many"])
    with pytest.raises(ValueError, match="gate must be"):
        apply_overrides(ExperimentConfig(), ["--gate", "sometimes"])
