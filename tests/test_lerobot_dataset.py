"""LeRobotDatasets out and in (fdtorchrl.data.lerobot).

The ``lerobot`` tests need the ``lerobot[dataset]`` extra (Python >= 3.12): they skip without it,
except in CI's LeRobot environment (``FDTORCHRL_REQUIRE_LEROBOT=1``), where an import failure fails.
The checks of a dataset's ``meta/info.json`` read plain JSON and run everywhere.
"""
import dataclasses
import hashlib
import json
import os
from pathlib import Path

import pytest
import torch

from fdtorchrl import keys
from fdtorchrl.data.lerobot import check_dataset, expected_features, export_lerobot
from fdtorchrl.data.steps import FRAMES, IMAGES, StepRecorder
from fdtorchrl.experiment import ExperimentConfig
from fdtorchrl.pretrain import PretrainConfig
from test_steps import rollout
from tiny import tiny_config


def _require_lerobot_datasets() -> None:
    if os.environ.get("FDTORCHRL_REQUIRE_LEROBOT") == "1":
        import datasets  # noqa: F401  (an ImportError fails the test)
        import lerobot  # noqa: F401
    else:
        pytest.importorskip("lerobot", reason="LeRobotDatasets need the [lerobot] extra (Python >= 3.12)")
        pytest.importorskip("datasets", reason="LeRobotDatasets need the [lerobot] extra (Python >= 3.12)")


def digest(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*")) if p.is_file()}


def recorded(n_episodes=2, t=9, **kwargs):
    rec = StepRecorder(None)
    eps = [rollout(t + i, i, **kwargs) for i in range(n_episodes)]
    for i, ep in enumerate(eps, 1):
        rec.record(ep, episode=i)
    return (*rec.rows(), torch.cat([e.reshape(-1) for e in eps]))


def fake_info(root: Path, features: dict, fps: int = 80, version: str = "v3.0") -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": version, "fps": fps, "features": features}))
    return root


STATE39 = {"observation.state": {"dtype": "float32", "shape": [39], "names": None}, "action": {"dtype": "float32", "shape": [4], "names": None}}


@pytest.mark.parametrize(
    "features,fps,match",
    [
        ({"action": STATE39["action"]}, 80, r"feature 'observation.state' is missing; the env expects observation.state float32 \[39\]"),
        ({**STATE39, "observation.state": {"dtype": "float32", "shape": [18]}}, 80, r"feature 'observation.state' is float32 \[18\]; the env expects float32 \[39\]"),
        ({**STATE39, "action": {"dtype": "float64", "shape": [4]}}, 80, r"feature 'action' is float64 \[4\]; the env expects float32 \[4\]"),
        (STATE39, 10, r"records fps 10; the env steps at 80 fps"),
    ],
)
def test_a_dataset_without_what_the_env_gives_is_refused_in_one_line(tmp_path, features, fps, match):
    root = fake_info(tmp_path / "ds", features, fps)
    with pytest.raises(ValueError, match=match) as err:
        check_dataset(root, expected_features(state_dim=39, action_dim=4), fps=80)
    assert "\n" not in str(err.value)
    check_dataset(fake_info(tmp_path / "ok", STATE39), expected_features(state_dim=39, action_dim=4), fps=80)  # the same, complete
    cams = expected_features(state_dim=39, action_dim=4, cameras=("corner",), image_size=64)
    with pytest.raises(ValueError, match=r"'observation.images.corner' is missing; the env expects observation.images.corner image \[64, 64, 3\]"):
        check_dataset(tmp_path / "ok", cams, fps=80)
    with pytest.raises(ValueError, match="format 'v2.1'"):
        check_dataset(fake_info(tmp_path / "old", STATE39, version="v2.1"), expected_features(state_dim=39, action_dim=4), fps=80)


def test_pretraining_from_a_bad_dataset_is_refused_before_anything_is_written(tmp_path):
    root = fake_info(tmp_path / "ds", {**STATE39, "observation.state": {"dtype": "float32", "shape": [7]}})
    cfg = ExperimentConfig(**{**dataclasses.asdict(tiny_config(tmp_path)), "base": PretrainConfig(num_demos=2, train_steps=5, hidden=16, depth=1, demos_from=str(root))})
    with pytest.raises(ValueError, match=r"feature 'observation.state' is float32 \[7\]; the base for 'assembly-v3' expects float32 \[39\]"):
        from fdtorchrl.session import Session

        Session.create(cfg)
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()
    with pytest.raises(ValueError, match="a dataset's demos are for one task"):
        PretrainConfig(demos_from=str(root), tasks="mt17")
    assert PretrainConfig(demos_from=str(root)).digest() != PretrainConfig().digest()


def test_an_sft_session_with_a_bad_dataset_is_refused_before_anything_is_written(tmp_path, metaworld_base):
    from fdtorchrl.session import Session

    root = fake_info(tmp_path / "ds", STATE39, fps=20)
    cfg = tiny_config(tmp_path, algorithm="sft", algo={"demos_from": str(root), "updates_per_episode": 2, "batch_size": 8})
    with pytest.raises(ValueError, match=r"records fps 20; the env of task 'assembly-v3' \(algo.demos_from\) steps at 80 fps"):
        Session.create(cfg, base=metaworld_base)
    assert not (tmp_path / "run").exists()


def test_an_export_into_a_non_empty_directory_is_refused_and_writes_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    before = digest(tmp_path)
    with pytest.raises(FileExistsError, match="is not an empty directory"):
        export_lerobot(tmp_path / "no-session", out)
    assert digest(tmp_path) == before and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# --- with LeRobot ------------------------------------------------------------------------
def test_lerobot_dataset_round_trip_is_bit_identical(tmp_path):
    _require_lerobot_datasets()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from fdtorchrl.data.lerobot import read_demos, write_lerobot

    frames, images, steps = recorded()
    out = write_lerobot(frames, images, tmp_path / "ds", fps=10, task="hammer the nail")
    ds = LeRobotDataset("local/fdtorchrl", root=out)
    assert len(ds) == steps.batch_size[0] == 19 and ds.meta.total_episodes == 2 and ds.fps == 10
    items = [ds[i] for i in range(len(ds))]
    got = {k: torch.stack([it[k] for it in items]) for k in ("action", "observation.state", "is_intervention", "observation.images.front", "episode_index")}
    assert torch.equal(got["action"], steps.get(keys.ACTION)) and torch.equal(got["observation.state"], steps.get((keys.OBS, keys.STATE)))
    assert torch.equal(got["is_intervention"], steps.get(keys.INTERVENED).reshape(-1)) and got["episode_index"].tolist() == [0] * 9 + [1] * 10
    assert {it["task"] for it in items} == {"hammer the nail"}
    pixels = steps.get((keys.OBS, keys.IMAGES, "front"))
    assert torch.equal(got["observation.images.front"], pixels.float() / 255)  # LeRobot's float [0, 1]: exactly the uint8 / 255
    expected = expected_features(state_dim=4, action_dim=4, cameras=("front",))
    expected["observation.images.front"] = ("image", (8, 6, 3))
    demos = read_demos(out, expected, fps=10)
    assert torch.equal(demos[0, :9].get((keys.OBS, keys.IMAGES, "front")), pixels[:9]) and torch.equal(demos[1, :10].get(keys.ACTION), steps.get(keys.ACTION)[9:])
    assert demos.get((keys.NEXT, keys.DONE))[:, :, 0].sum(1).tolist() == [1, 1]
    with pytest.raises(FileExistsError):
        write_lerobot(frames, images, out, fps=10, task="again")


@pytest.mark.slow
def test_lerobot_export_of_a_session_and_its_command(tmp_path, monkeypatch, capsys):
    _require_lerobot_datasets()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from fdtorchrl.data.lerobot import session_steps
    from fdtorchrl.session import Session
    from tiny import run_recipe

    cfg = tiny_config(tmp_path, episodes=2, eval_every=2, eval_in_background=False)
    Session.create(cfg).run()
    before = digest(tmp_path / "run")
    assert run_recipe("session.py", ["export-lerobot", str(tmp_path / "run"), str(tmp_path / "ds")], monkeypatch) == 0
    assert digest(tmp_path / "run") == before  # nothing of the run directory is written
    frames, images, _ = session_steps(tmp_path / "run")
    ds = LeRobotDataset("local/fdtorchrl", root=tmp_path / "ds")
    assert len(ds) == 2 * cfg.max_episode_steps and ds.fps == 80 and images is None
    items = [ds[i] for i in range(len(ds))]
    assert torch.equal(torch.stack([it["action"] for it in items]), frames.get(keys.ACTION))
    assert torch.equal(torch.stack([it["observation.state"] for it in items]), frames.get(keys.OBS))
    assert torch.equal(torch.stack([it["is_intervention"] for it in items]), frames.get(keys.INTERVENED).reshape(-1)) and bool(frames.get(keys.INTERVENED).any())
    capsys.readouterr()
    assert run_recipe("session.py", ["export-lerobot", str(tmp_path / "run"), str(tmp_path / "ds")], monkeypatch) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "is not an empty directory" in err


@pytest.mark.slow
def test_lerobot_pretraining_from_a_dataset_of_the_scripted_demos_gives_the_same_base(tmp_path):
    _require_lerobot_datasets()
    from fdtorchrl.data.lerobot import rollout_frames, write_lerobot
    from fdtorchrl.envs import make_env
    from fdtorchrl.operators.scripted import scripted_expert
    from fdtorchrl.pretrain import collect_demos, pretrain_base

    direct = PretrainConfig(task="hammer-v3", num_demos=3, train_steps=20, hidden=16, depth=1, batch_size=16, max_episode_steps=150)
    env = make_env(direct.task, num_envs=direct.num_demos, max_episode_steps=direct.max_episode_steps)
    demos = collect_demos(scripted_expert(direct.task), env, max_steps=direct.max_episode_steps, noise_std=direct.action_noise, seed=direct.seed)
    env.close()
    frames, images = rollout_frames(demos)
    write_lerobot(frames, images, tmp_path / "ds", fps=80, task=direct.task)
    a = pretrain_base(direct, progress=False)
    b = pretrain_base(dataclasses.replace(direct, demos_from=str(tmp_path / "ds")), progress=False)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)  # the same demos, the same base, bit for bit


@pytest.mark.slow
def test_lerobot_sft_trains_on_a_datasets_episodes_one_per_adaptation_episode(tmp_path, metaworld_base):
    _require_lerobot_datasets()
    from fdtorchrl.data.lerobot import write_lerobot
    from fdtorchrl.session import Session

    frames, images, steps = recorded(n_episodes=3, t=9)
    frames.set(keys.OBS, torch.randn(frames.batch_size[0], 39))
    frames.set(keys.SUCCESS, frames.get(keys.DONE).clone())  # each a successful demo
    write_lerobot(frames, None, tmp_path / "ds", fps=80, task="assembly-v3")
    cfg = tiny_config(tmp_path, algorithm="sft", episodes=2, eval_every=2, eval_in_background=False, algo={"demos_from": str(tmp_path / "ds"), "updates_per_episode": 2, "batch_size": 8})
    session = Session.create(cfg, base=metaworld_base)
    assert session.adapter.collects == "autonomous"
    session.run()
    assert session.adapter.demos_used == 2 and len(session.adapter.buffer) == (9 - 3) + (10 - 3)  # H = 4: T - 3 chunks per episode
    assert torch.equal(session.adapter.buffer.storage.get(slice(0, 6)).get(keys.OBS), frames.get(keys.OBS)[:6])
