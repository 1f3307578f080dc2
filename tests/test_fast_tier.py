"""The fast tier's guard (tests/fast_tier.py): a `-m "not slow"` run fails, naming the module, when a module's unmarked
tests take more CPU time than the limit; slow-marked tests and the full run are not held to it. The limit is lowered
to 0.3 s here, so each fake module burns only ~0.5 s of CPU."""
from __future__ import annotations

import pytest

from fast_tier import FAST_TIER_MODULE_LIMIT_S

pytest_plugins = ["pytester"]

BURN = """
import time
import pytest

def burn(seconds):  # CPU time, not sleep: the guard counts CPU seconds
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass

{marker}
def test_heavy():
    burn(0.5)

def test_cheap():
    assert True
"""


def _run(pytester: pytest.Pytester, *args: str, marker: str = ""):
    pytester.makepyfile(test_fake=BURN.format(marker=marker))
    # hypothesis's plugin would import hypothesis in each inner run's summary (seconds): left out here
    return pytester.runpytest("-p", "fast_tier", "-p", "no:hypothesispytest", "-p", "no:cacheprovider",
                              "-o", "fast_tier_module_limit_s=0.3", *args)


def test_the_default_limit_is_twenty_seconds():
    assert FAST_TIER_MODULE_LIMIT_S == 20.0


def test_a_module_over_the_limit_fails_the_fast_tier_in_one_line_naming_it(pytester: pytest.Pytester):
    result = _run(pytester, "-m", "not slow")
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.assert_outcomes(passed=2)  # every test passed: the guard alone fails the run
    lines = [line for line in result.outlines if "FAST TIER TOO SLOW" in line]
    assert len(lines) == 1 and "test_fake.py" in lines[0] and "over the 0.3 s limit" in lines[0], result.outlines
    cpu = float(lines[0].split("took ")[1].split(" s CPU")[0])
    assert 0.5 <= cpu < 5.0


def test_slow_marked_tests_are_not_counted(pytester: pytest.Pytester):
    result = _run(pytester, "-m", "not slow", marker="@pytest.mark.slow")
    assert result.ret == pytest.ExitCode.OK
    result.assert_outcomes(passed=1, deselected=1)
    assert not [line for line in result.outlines if "FAST TIER TOO SLOW" in line]


def test_the_full_run_is_not_held_to_the_limit(pytester: pytest.Pytester):
    result = _run(pytester)
    assert result.ret == pytest.ExitCode.OK
    result.assert_outcomes(passed=2)
    assert not [line for line in result.outlines if "FAST TIER TOO SLOW" in line]
