import pytest

from fdtorchrl.algorithms import ALGORITHMS, build, make_config
from fdtorchrl.algorithms.flowdagger import FlowDAgger, FlowDAggerConfig
from fdtorchrl.algorithms.frozen import FrozenBase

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
    with pytest.raises(ValueError, match=r"FlowDAggerConfig.lr must be a finite number in \(0, 10.0\], got -1"):
        make_config("flowdagger", lr=-1)
