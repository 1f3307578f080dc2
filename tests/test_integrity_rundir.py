"""An untrusted run directory: links, config.json's paths and values, a kill before the first checkpoint, a planted pickle."""
import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
import torch

from fdtorchrl.data import export_corrections, load_corrections
from fdtorchrl.io import RunDirError, read_json, safe_torch_load
from fdtorchrl.session import CHECKPOINT, Session
from fdtorchrl.testing import PayloadMarker
from tiny import crash_on_update, tiny_config


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny session (2 episodes) and its metrics; each test works on a copy."""
    root = tmp_path_factory.mktemp("finished")
    cfg = tiny_config(root, episodes=2, run_dir=str(root / "run"))
    return cfg, Session.create(cfg).run()


def _copy(finished, tmp_path) -> Path:
    shutil.copytree(finished[0].run_dir, tmp_path / "run")
    return tmp_path / "run"


def _hashes(*dirs: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for d in dirs for p in sorted(d.rglob("*")) if p.is_file() and not p.is_symlink()}


def _edit_config(run: Path, **changes) -> None:
    d = json.loads((run / "config.json").read_text())
    d.update(changes)
    (run / "config.json").write_text(json.dumps(d))


@pytest.mark.slow
def test_a_link_anywhere_inside_a_run_directory_or_an_export_is_refused_and_its_target_left_unchanged(finished, tmp_path):
    run = _copy(finished, tmp_path)
    export_corrections(run, tmp_path / "export")
    _edit_config(run, episodes=3)  # a resume that would write the buffers
    outside = tmp_path / "outside"
    for level in ["buffers", "buffers/corrections", "episodes.jsonl", "session.pt", "base.pt"]:  # moved out, a link left in its place
        (outside / level).parent.mkdir(parents=True, exist_ok=True)
        shutil.move(run / level, outside / level)
        (run / level).symlink_to(outside / level)
        before = _hashes(outside, run)
        with pytest.raises(RunDirError, match="is a symbolic link"):
            Session.open(run)
        with pytest.raises(RunDirError, match="is a symbolic link"):
            load_corrections(run)
        with pytest.raises(RunDirError, match="is a symbolic link"):
            export_corrections(run, tmp_path / f"out-{level.replace('/', '-')}")
        assert _hashes(outside, run) == before  # 0 bytes changed, in the run directory and in the link's target
        (run / level).unlink()
        shutil.move(outside / level, run / level)
    shutil.move(tmp_path / "export" / "data", outside / "data")
    (tmp_path / "export" / "data").symlink_to(outside / "data")
    with pytest.raises(RunDirError, match="data: is a symbolic link"):
        load_corrections(tmp_path / "export")


def test_config_json_cannot_make_a_resume_read_or_write_outside_the_run_directory(finished, tmp_path, monkeypatch):
    import fdtorchrl.session as session_module

    opened = []
    monkeypatch.setattr(session_module, "load_policy", lambda path: opened.append(Path(path)) or pytest.fail(f"opened {path}"))
    run = _copy(finished, tmp_path / "a" / "b")
    monkeypatch.chdir(tmp_path / "a" / "b")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.copy(run / "base.pt", elsewhere / "base.pt")  # the very same base, outside the run directory
    for base_path, cache_dir in [(None, "../../x"), ("../../etc/passwd", None), (str(elsewhere / "base.pt"), None), ("nope.pt", None)]:
        _edit_config(run, base_path=base_path, cache_dir=cache_dir, episodes=3)
        before = _hashes(run)
        with pytest.raises(RunDirError, match="base_path|base=") as err:
            Session.open(run)
        assert "\n" not in str(err.value) and "Session.open(run_dir, base=...)" in str(err.value)
        assert _hashes(run) == before and not (tmp_path / "x").exists()  # no base pretrained into config.json's cache_dir
    assert opened == []  # no base file read at all: refused before


def test_out_of_range_settings_are_one_line_errors_before_anything_is_written(finished, tmp_path, capsys):
    from fdtorchrl.algorithms import make_config
    from fdtorchrl.cli import from_cli
    from fdtorchrl.experiment import ExperimentConfig

    for make, field in [(lambda: ExperimentConfig(eval_episodes=10**9), "eval_episodes"), (lambda: ExperimentConfig(torch_threads=-3), "torch_threads"),
                        (lambda: make_config("flowdagger", batch_size=10**12), "batch_size"), (lambda: make_config("dsrl", lr=float("nan")), "lr"),
                        (lambda: ExperimentConfig(episodes=10**18), "episodes")]:
        with pytest.raises(ValueError, match=rf"\.{field} must be .* in [\[(].*\], got ") as err:
            make()
        assert "\n" not in str(err.value)
    with pytest.raises(SystemExit) as exit_:
        from_cli(ExperimentConfig(), ["--episodes", "1000000000"])
    assert exit_.value.code == 2 and "ExperimentConfig.episodes must be an integer in [0, 1000000]" in capsys.readouterr().err
    run = _copy(finished, tmp_path)
    for changes in [{"torch_threads": -3}, {"episodes": 10**18}, {"batch_size": 10**12}, {"algo": {**finished[0].algo, "capacity": 10**12}}]:
        saved = (run / "config.json").read_text()
        _edit_config(run, **changes)
        before = _hashes(run)
        with pytest.raises(ValueError, match="must be an integer in"):
            Session.open(run)  # config.json is checked as a command line is
        assert _hashes(run) == before
        (run / "config.json").write_text(saved)


def test_deep_or_huge_json_is_refused_and_a_long_task_name_is_cut(finished, tmp_path):
    run = _copy(finished, tmp_path)
    (run / "config.json").write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(RunDirError, match="too deeply"):
        read_json(run / "config.json")
    with pytest.raises(RunDirError, match="too deeply"):
        Session.open(run)
    with open(run / "config.json", "wb") as f:
        f.truncate(17 * 2**20)
    with pytest.raises(RunDirError, match="more than the"):
        read_json(run / "config.json")
    with pytest.raises(ValueError) as err:
        Session.create(tiny_config(tmp_path, task="x" * 10**6 + "-v3", run_dir=str(tmp_path / "new")))
    assert len(str(err.value)) < 300 and "1000003 characters" in str(err.value)
    assert not (tmp_path / "new").exists()


@pytest.mark.slow
def test_a_kill_before_the_first_checkpoint_resumes_plainly_to_the_same_numbers(finished, tmp_path):
    cfg, expected = finished
    cfg = dataclasses.replace(cfg, run_dir=str(tmp_path / "killed"))
    session = Session.create(cfg)
    crash_on_update(session, 1)  # episode 1's data is in the buffers; no checkpoint was written after it
    with pytest.raises(KeyboardInterrupt):
        session.run()
    resumed = Session.open(tmp_path / "killed").run()  # no --restart
    assert resumed["totals"] == expected["totals"]
    assert [e["success_rate"] for e in resumed["evaluations"]] == [e["success_rate"] for e in expected["evaluations"]]
    a, b = (safe_torch_load(Path(d) / "noise_policy.pt")["state_dict"] for d in (finished[0].run_dir, cfg.run_dir))
    assert all(torch.equal(a[k], b[k]) for k in a)
    lines = (tmp_path / "killed" / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(ln)["episode"] for ln in lines] == [1, 2]


def test_a_planted_pickle_is_refused_as_untrusted_without_torchs_advice_to_load_it_anyway(finished, tmp_path):
    run = _copy(finished, tmp_path)
    marker = tmp_path / "code-ran"
    torch.save({"format": PayloadMarker(marker)}, run / CHECKPOINT)
    with pytest.raises(RunDirError) as err:
        Session.open(run)
    message = str(err.value)
    assert "weights_only" not in message and "will likely succeed" not in message and "\n" not in message
    assert "not trusted and will not be loaded" in message and not marker.exists()
    assert os.path.getsize(run / CHECKPOINT) > 0
