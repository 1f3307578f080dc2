"""Plugins: the docs' one-file plugin (docs/how-to/extend.md) (an env, a loss, an algorithm) seen by the shipped recipe's CLI,
through ``--plugin`` and through the ``fdtorchrl.plugins`` entry-point group; one registry pattern."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from docs_blocks import doc_block
from fdtorchrl.registry import Registry, UnknownName

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "flowdagger_metaworld.py"
TINY = ["--episodes", "2", "--eval_every", "2", "--eval_episodes", "2", "--max_episode_steps", "30", "--base.num_demos", "4",
        "--base.train_steps", "20", "--base.hidden", "16", "--base.depth", "1", "--progress", "False", "--logger", "", "--eval_in_background", "False"]


def readme_plugin() -> str:
    return doc_block("how-to/extend.md", "plugin-recipe")


@pytest.fixture
def plugin_dir(tmp_path):
    (tmp_path / "my_plugin.py").write_text(readme_plugin())
    return tmp_path


def run(args, cwd: Path, **env) -> subprocess.CompletedProcess:
    environ = {**os.environ, "PYTHONPATH": str(cwd), "FDTORCHRL_CACHE": str(cwd / "cache"), **env}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=environ, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_the_recipe_runs_a_plugins_env_and_loss_from_the_plugin_flag(plugin_dir):
    done = run([str(RECIPE), "--plugin", "my_plugin", "--task", "reach-v0", "--algo.loss", "logged_loss", "--algo.updates_per_episode", "2",
                "--algo.batch_size", "8", "--run_dir", "run", *TINY], plugin_dir)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [json.loads(line) for line in (plugin_dir / "run" / "episodes.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [1, 2]
    assert all("loss_zero" in r and r["updates"] == 2 for r in rows)  # the plugin's loss trained: its term is logged
    config = json.loads((plugin_dir / "run" / "config.json").read_text())
    assert config["plugins"] == ["my_plugin"] and config["task"] == "reach-v0" and config["algo"]["loss"] == "logged_loss"


@pytest.mark.slow
def test_the_recipe_sees_a_plugins_algorithm_through_its_entry_point(plugin_dir):
    dist = plugin_dir / "my_plugin-0.1.dist-info"  # what pip install writes for a package declaring the entry point
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[fdtorchrl.plugins]\nmine = my_plugin\n")
    done = run([str(RECIPE), "--task", "reach-v0", "--algorithm", "watch", "--algo.note", "hello", "--run_dir", "run", *TINY], plugin_dir)
    assert done.returncode == 0, done.stderr[-2000:]
    metrics = json.loads((plugin_dir / "run" / "metrics.json").read_text())
    assert metrics["settings"]["algorithm"] == "watch" and metrics["algo_config"] == {"note": "hello"}


@pytest.mark.slow
def test_without_the_plugin_its_names_are_one_line_each(plugin_dir):
    done = run([str(RECIPE), "--algorithm", "watch"], plugin_dir)
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "unknown algorithm 'watch'" in done.stderr and "--plugin module.path" in done.stderr
    done = run([str(RECIPE), "--plugin", "not_a_module_here"], plugin_dir)
    assert done.returncode == 2 and "plugin 'not_a_module_here' (--plugin) does not import" in done.stderr


@pytest.mark.slow
def test_a_resumed_session_asks_for_its_plugin_and_never_imports_it_from_the_run_directory(plugin_dir):
    assert run([str(RECIPE), "--plugin", "my_plugin", "--task", "reach-v0", "--algorithm", "watch", "--run_dir", "run", *TINY], plugin_dir).returncode == 0
    (plugin_dir / "my_plugin.py").write_text((plugin_dir / "my_plugin.py").read_text() + "\nopen('imported', 'w').close()\n")
    session = ROOT / "recipes" / "session.py"
    done = run([str(session), "resume", "run"], plugin_dir)
    assert done.returncode == 2 and "names plugin(s) ['my_plugin'] that are not loaded: pass --plugin 'my_plugin'" in done.stderr
    assert not (plugin_dir / "imported").exists()
    done = run([str(session), "resume", "run", "--plugin", "my_plugin"], plugin_dir)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (plugin_dir / "imported").exists() and "nothing to resume" in done.stdout


def test_one_registry_pattern_for_every_kind():
    from fdtorchrl.algorithms import ALGORITHMS
    from fdtorchrl.envs import ENVS
    from fdtorchrl.experiment import GATES, OPERATORS
    from fdtorchrl.inversion import INVERTERS
    from fdtorchrl.objectives import LOSSES
    from fdtorchrl.policies import FAMILIES

    registries = {"algorithm": ALGORITHMS, "loss": LOSSES, "inverter": INVERTERS, "base-policy family": FAMILIES, "env": ENVS, "operator": OPERATORS, "gate": GATES}
    for kind, registry in registries.items():
        assert isinstance(registry, Registry) and registry.kind == kind and len(registry) > 0
        with pytest.raises(UnknownName, match=f"unknown {kind} 'no-such-name'"):
            registry["no-such-name"]
    assert {"lerobot_pi0", "lerobot_smolvla", "lerobot_diffusion"} <= set(FAMILIES)  # the LeRobot adapters are families too
    assert {"scripted", "replay", "keyboard", "console"} <= set(OPERATORS) and {"disagreement", "random", "both"} <= set(GATES)


def test_a_registry_refuses_a_taken_name_and_a_wrong_entry():
    reg = Registry("widget", check=lambda name, obj: None if callable(obj) else (_ for _ in ()).throw(TypeError(f"{name} is not callable")))
    reg.register("a", len)
    reg.register("a", len)  # the same object again (a module imported twice): fine
    with pytest.raises(ValueError, match="widget 'a' is already registered"):
        reg.register("a", max)
    with pytest.raises(TypeError, match="b is not callable"):
        reg.register("b", 3)
    assert list(reg) == ["a"]
    reg.register("lazy", "os.path:join")
    assert reg["lazy"] is os.path.join  # a "module:attribute" entry is imported at its first lookup
    reg.register("broken", "no_such_module_x:thing")
    with pytest.raises(ImportError, match="widget 'broken' needs no_such_module_x"):
        reg["broken"]
