"""ExperimentConfig.update_every: fewer, longer updates with the same optimiser steps per episode."""
from fdtorchrl.session import Session
from tiny import tiny_config


def _run(tmp_path, name: str, **overrides) -> tuple[dict, list[int]]:
    cfg = tiny_config(tmp_path, run_dir=str(tmp_path / name), cache_dir=str(tmp_path / "cache"), persist=False, logger="",
                      eval_in_background=False, eval_episodes=1, **overrides)
    session = Session.create(cfg)
    update, calls = session.adapter.update, []

    def counted(*args, **kwargs):
        out = update(*args, **kwargs)
        calls.append(out["updates"])
        return out

    session.adapter.update = counted
    return session.run(), calls


def test_updating_every_two_episodes_takes_the_same_optimiser_steps_in_half_the_calls(tmp_path):
    every, every_episode = _run(tmp_path, "k1", episodes=4)
    two, every_second = _run(tmp_path, "k2", episodes=4, update_every=2)
    assert len(every_episode) == 4 and len(every_second) == 2
    assert sum(every_second) == sum(every_episode) == every["totals"]["updates"] == two["totals"]["updates"] > 0
    assert every_second == [8, 8]  # 2 episodes x updates_per_episode 4 each time


def test_the_last_episode_trains_on_what_is_left(tmp_path):
    _, calls = _run(tmp_path, "k2odd", episodes=3, update_every=2)
    assert calls == [8, 4]
