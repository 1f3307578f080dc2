"""The fast tier's guard (a pytest plugin, loaded by ``conftest.py``): ``python -m pytest -m "not slow"`` fails when
one test module's tests not marked ``slow`` take more than ``FAST_TIER_MODULE_LIMIT_S`` seconds of CPU time.

CPU time, not wall time: this process's user+system time (``os.times()``, all its threads) plus that of the child
processes it waited for, over each test's setup, call and teardown. A loaded machine stretches wall time, not the
work a test does, so the check means the same at load 1 and load 8. Work in processes the test does not wait for
(Ray workers, a server it kills) is not counted: such tests are slow anyway and are marked ``slow``.

The check runs only when the ``-m`` expression says ``not slow``; the full run (``python -m pytest tests``, as
``.ci/run`` runs it) is not affected. The limit is the ini option ``fast_tier_module_limit_s``
(``-o fast_tier_module_limit_s=40`` on a machine much slower than the one it was chosen on).
"""
from __future__ import annotations

import os
import time

import pytest

FAST_TIER_MODULE_LIMIT_S = 20.0
"""CPU seconds a test module's unmarked tests may take together in the fast tier."""

_SPENT = pytest.StashKey[dict]()
_OVER = pytest.StashKey[list]()


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _fast_tier(config: pytest.Config) -> bool:
    return "not slow" in " ".join((config.option.markexpr or "").split())


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addini("fast_tier_module_limit_s", f"CPU seconds a test module's tests not marked slow may take in a "
                  f"`-m \"not slow\"` run (default {FAST_TIER_MODULE_LIMIT_S:g})", default=str(FAST_TIER_MODULE_LIMIT_S))


def pytest_configure(config: pytest.Config) -> None:
    config.stash[_SPENT] = {}
    config.stash[_OVER] = []


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem):
    if not _fast_tier(item.config) or item.get_closest_marker("slow") is not None:
        return (yield)
    cpu, wall = _cpu_s(), time.perf_counter()
    try:
        return (yield)
    finally:
        spent = item.config.stash[_SPENT].setdefault(item.nodeid.split("::")[0], [0.0, 0.0])
        spent[0] += _cpu_s() - cpu
        spent[1] += time.perf_counter() - wall


def pytest_sessionfinish(session: pytest.Session) -> None:
    config = session.config
    if not _fast_tier(config):
        return
    limit = float(config.getini("fast_tier_module_limit_s"))
    over = [(module, cpu, wall) for module, (cpu, wall) in sorted(config.stash[_SPENT].items()) if cpu > limit]
    config.stash[_OVER] = over
    if over and session.exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, config: pytest.Config) -> None:
    limit = float(config.getini("fast_tier_module_limit_s"))
    for module, cpu, wall in config.stash[_OVER]:
        terminalreporter.write_line(
            f"FAST TIER TOO SLOW: {module}: its tests not marked slow took {cpu:.1f} s CPU ({wall:.1f} s wall), "
            f"over the {limit:g} s limit: mark its heavy tests @pytest.mark.slow", red=True, bold=True)
