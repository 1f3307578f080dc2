"""Random byte-level damage to any file of a small run directory: refused with a named file, or resumed to the same numbers."""
import dataclasses
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fdtorchrl.session import Session
from tiny import crash_on_update, tiny_config


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A reference session of 3 episodes, and the same session stopped after its second episode's checkpoint."""
    tmp = tmp_path_factory.mktemp("damage")
    cfg = tiny_config(tmp, episodes=3, eval_every=3, logger="", run_dir=str(tmp / "reference"))
    reference = Session.create(cfg).run()
    stopped = Session.create(dataclasses.replace(cfg, run_dir=str(tmp / "stopped")))
    crash_on_update(stopped, 3)
    with pytest.raises(KeyboardInterrupt):
        stopped.run()
    files = sorted(p.relative_to(tmp / "stopped") for p in (tmp / "stopped").rglob("*") if p.is_file() and p.name != "session.lock")
    return tmp, reference, files


damage = st.tuples(st.integers(0, 10_000), st.sampled_from(["flip", "truncate", "append"]), st.integers(0, 2**31 - 1))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damage=damage)
@pytest.mark.slow
def test_random_damage_is_refused_naming_a_file_or_resumes_to_the_same_numbers(runs, damage):
    tmp, reference, files = runs
    which, kind, where = damage
    run_dir = tmp / f"damaged-{which}-{kind}-{where}"
    shutil.rmtree(run_dir, ignore_errors=True)
    shutil.copytree(tmp / "stopped", run_dir)
    target = run_dir / files[which % len(files)]
    data = bytearray(target.read_bytes())
    if kind == "flip" and data:
        data[where % len(data)] ^= 0xFF
    elif kind == "truncate":
        data = data[: where % max(len(data), 1)]
    else:
        data += bytes([where % 256]) * (1 + where % 64)
    target.write_bytes(bytes(data))
    try:
        session = Session.open(run_dir)
    except (ValueError, OSError) as err:  # refused: the message names a file of the run directory
        assert str(run_dir) in str(err), (target, err)
        return
    metrics = session.run()
    assert metrics["totals"] == reference["totals"], target
    assert [e["successes"] for e in metrics["evaluations"]] == [e["successes"] for e in reference["evaluations"]], target


def test_a_checkpoint_cut_in_half_is_refused_naming_the_run_directory(tmp_path):
    """The property's refusal on one fixed damage, cheap enough for the fast tier: a created (never run) session's
    ``session.pt`` truncated to half."""
    Session.create(tiny_config(tmp_path, logger="")).close()
    target = tmp_path / "run" / "session.pt"
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with pytest.raises((ValueError, OSError)) as err:
        Session.open(tmp_path / "run")
    assert str(tmp_path / "run") in str(err.value) and "session.pt" in str(err.value), err.value
