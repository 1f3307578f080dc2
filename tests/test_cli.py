"""The typed command line: --help lists every setting, every error is one line and exit code 2."""
import dataclasses
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

import fdtorchrl
from fdtorchrl.algorithms import DSRLConfig, FlowDAggerConfig, make_config
from fdtorchrl.cli import CLIError, apply_overrides, from_cli
from fdtorchrl.experiment import ExperimentConfig, lift_config
from fdtorchrl.pretrain import PretrainConfig
from tiny import run_recipe

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


def help_text(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        from_cli(ExperimentConfig(), [*argv, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def test_help_lists_settings_with_type_and_default_per_algorithm(capsys):
    text = help_text([], capsys)
    assert "--episodes INT" in text and f"(default: {ExperimentConfig().episodes})" in text
    assert "--base.num_demos INT" in text and "--progress {true,false}" in text
    assert "--updates_per_episode INT" in text and f"(default: {ExperimentConfig().updates_per_episode})" in text
    assert "--algo.updates_per_episode" not in text and "--algo.lr FLOAT" in text  # the budget is the experiment's; --algo.* the algorithm's own
    assert "--algorithm {dsrl,flowdagger,frozen,lora_dagger,residual_dagger,sft}" in text
    dsrl = help_text(["--algorithm", "dsrl"], capsys)
    assert "--algo.gamma FLOAT" in dsrl and f"(default: {DSRLConfig().gamma})" in dsrl
    assert "--algo.inverter " not in dsrl and "--algo.inverter " in text


@pytest.mark.parametrize(
    "argv, value",
    [
        (["--episodes", "abc"], "'abc'"),
        (["--episodes", "runs/" * 30], repr("runs/" * 30)),  # a long value is not wrapped
        (["--algo.lr", "abc"], "'abc'"),
        (["--algorithm", "nope"], "'nope'"),
        (["--gate", "nope"], "'nope'"),
        (["--progress", "maybe"], "'maybe'"),
        (["--takeover_steps", "soon"], "'soon'"),
        (["--random_takeover", "5,x"], "'5,x'"),
        (["--episode", "3"], "--episode"),
        (["--algo.lr", "-1"], "-1"),
        (["--base.num_demos", "0"], "num_demos"),
        (["--algorithm", "dsrl", "--algo.inverter", "anderson"], "--algo.inverter"),
    ],
)
def test_a_bad_value_is_one_line_and_exit_code_2(argv, value, capsys):
    with pytest.raises(SystemExit) as exit_:
        from_cli(ExperimentConfig(), argv)
    out = capsys.readouterr()
    assert exit_.value.code == 2 and out.out == ""
    lines = out.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and value in lines[0], out.err


def test_readme_overrides_parse_to_the_expected_config():
    argv = "--task hammer-v3 --episodes 20 --seed 1 --updates_per_episode 200 --base.num_demos 30 --gate both".split()
    expected = ExperimentConfig(task="hammer-v3", episodes=20, seed=1, algo={"updates_per_episode": 200}, base=PretrainConfig(num_demos=30), gate="both")
    assert apply_overrides(ExperimentConfig(), argv) == expected
    assert apply_overrides(ExperimentConfig(), [a.replace("--updates", "--algo.updates") for a in argv]) == expected  # the old spelling, lifted
    assert apply_overrides(ExperimentConfig(), ["--algorithm", "frozen"]) == ExperimentConfig(algorithm="frozen")
    cfg = apply_overrides(ExperimentConfig(), ["--algo.inverter", "anderson", "--algo.inverter_kwargs.tol", "1e-5", "--algo.inverter-kwargs.safeguard", "true"])
    assert cfg.algo == {"inverter": "anderson", "inverter_kwargs": {"tol": 1e-5, "safeguard": True}}
    assert make_config(cfg.algorithm, **cfg.algo).inverter_kwargs == {"tol": 1e-5, "safeguard": True}
    cfg = apply_overrides(ExperimentConfig(), ["--algo.inverter_kwargs", "num_iters", "3", "tol", "1e-4"])
    assert cfg.algo == {"inverter_kwargs": {"num_iters": 3, "tol": 1e-4}}


def test_plain_value_spellings():
    argv = ["--logger", "", "--takeover_steps", "None", "--base_seed", "none", "--progress", "false", "--persist", "False", "--random_takeover", "5,50"]
    cfg = apply_overrides(ExperimentConfig(), argv)
    assert (cfg.logger, cfg.takeover_steps, cfg.base_seed, cfg.progress, cfg.persist, cfg.random_takeover) == ("", None, None, False, False, (5, 50))
    assert apply_overrides(ExperimentConfig(), ["--random_takeover", "7", "70"]).random_takeover == (7, 70)
    assert apply_overrides(ExperimentConfig(), ["--disagreement_threshold", "1"]).disagreement_threshold == 1.0


def test_only_given_algorithm_settings_are_stored_over_the_preset():
    preset = ExperimentConfig(algo={"lr": 3e-4})
    assert apply_overrides(preset, ["--algo.ema_decay", "0.9"]).algo == {"lr": 3e-4, "ema_decay": 0.9}
    assert apply_overrides(ExperimentConfig(), ["--algo.lr", "0.001"]).algo == {"lr": 0.001}  # given, though the default
    assert apply_overrides(ExperimentConfig(), ["--episodes", "3"]).algo == {}
    # a preset of flowdagger's own settings is neither dropped nor carried to another algorithm: one line
    with pytest.raises(CLIError, match=r"the defaults set flowdagger's settings algo.lr, which --algorithm dsrl would drop"):
        apply_overrides(preset, ["--algorithm", "dsrl", "--algo.gamma", "0.9"])
    switched = apply_overrides(ExperimentConfig(), ["--algorithm", "dsrl", "--algo.gamma", "0.9"])
    assert switched.algorithm == "dsrl" and switched.algo == {"gamma": 0.9}


def test_swapping_the_algorithm_keeps_the_budget():
    """The budget (updates per episode, batch size) is the experiment's: an --algorithm swap keeps it, in the CLI and in Python."""
    preset = ExperimentConfig(algo={"updates_per_episode": 7})  # the budget given as an algorithm setting moves up
    assert (preset.updates_per_episode, preset.algo) == (7, {})
    for name in ("residual_dagger", "dsrl", "sft", "lora_dagger", "flowdagger"):
        swapped = apply_overrides(preset, ["--algorithm", name, "--batch_size", "32"])
        assert (swapped.algo_config().updates_per_episode, swapped.algo_config().batch_size) == (7, 32), name
        assert dataclasses.replace(preset, algorithm=name).algo_config().updates_per_episode == 7, name
    assert apply_overrides(preset, ["--algorithm", "frozen"]).algo_config() == make_config("frozen")  # nothing to train: no budget field
    with pytest.raises(ValueError, match=r"updates_per_episode is given twice, 5 and algo.updates_per_episode=7"):
        ExperimentConfig(updates_per_episode=5, algo={"updates_per_episode": 7})


def test_a_setting_of_another_algorithm_is_one_error_line():
    cfg = ExperimentConfig(algo={"inverter": "anderson"})
    with pytest.raises(ValueError, match=r"^algo.inverter is a setting of flowdagger, not of dsrl \(its settings: \[.*'gamma'.*\]\)$"):
        dataclasses.replace(cfg, algorithm="dsrl")
    with pytest.raises(ValueError, match=r"^algo.nope is no algorithm's setting, not of flowdagger"):
        ExperimentConfig(algo={"nope": 1})
    with pytest.raises(CLIError, match=r"--algo.inverter is a setting of flowdagger, not of sft"):
        apply_overrides(ExperimentConfig(), ["--algorithm", "sft", "--algo.inverter", "anderson"])


def test_algo_takes_the_algorithms_config_dataclass():
    from fdtorchrl.algorithms import DSRLConfig, FlowDAggerConfig

    cfg = ExperimentConfig(algo=FlowDAggerConfig(lr=3e-4, batch_size=64))
    assert cfg.batch_size == 64 and cfg.algo["lr"] == 3e-4 and "batch_size" not in cfg.algo
    assert cfg.algo_config() == FlowDAggerConfig(lr=3e-4, batch_size=64, steer_gate="always")  # "auto" resolved: a single-task base
    with pytest.raises(ValueError, match="ExperimentConfig.algo is a DSRLConfig, but algorithm 'flowdagger' takes a FlowDAggerConfig"):
        ExperimentConfig(algo=DSRLConfig())


def test_a_preset_keeps_its_defaults_and_other_configs_parse():
    cfg = apply_overrides(lift_config(), ["--episodes", "3"])
    assert cfg == lift_config(episodes=3)
    assert apply_overrides(PretrainConfig(), ["--num_demos", "3", "--family", "ddim"]) == PretrainConfig(num_demos=3, family="ddim")
    with pytest.raises(CLIError, match=r"PretrainConfig.num_demos must be an integer in \[1, 100000\], got 0"):
        apply_overrides(PretrainConfig(), ["--num_demos", "0"])


def test_recipes_help_and_errors(monkeypatch, capsys):
    for recipe in ("flowdagger_lift.py", "pretrain_base.py"):
        assert run_recipe(recipe, ["--help"], monkeypatch) == 0
        assert "--task STR" in capsys.readouterr().out
    assert run_recipe("pretrain_base.py", ["--num_demos", "many"], monkeypatch) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "'many'" in err[0]


def test_session_recipe_parses_its_commands(monkeypatch, capsys, tmp_path):
    from fdtorchrl.session import Session

    assert run_recipe("session.py", ["--help"], monkeypatch) == 0
    text = capsys.readouterr().out
    assert all(command in text for command in ("resume", "reinvert", "export"))
    assert run_recipe("session.py", ["reinvert", "--help"], monkeypatch) == 0
    assert "--inverter {None}|STR" in capsys.readouterr().out
    for argv, value in ([], "resume"), (["reinvert", "RUN", "--lr", "abc"], "'abc'"), (["resume", str(tmp_path / "none")], "none"):
        assert run_recipe("session.py", argv, monkeypatch) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and value in err[0], err

    opened = {}

    class FakeSession:
        def reinvert(self):
            return {"kept": 2, "dropped": 1}

        def close(self):
            opened["closed"] = True

    def fake_open(run_dir, *, algo=None, progress=None):
        opened.update(run_dir=run_dir, algo=algo)
        return FakeSession()

    monkeypatch.setattr(Session, "open", staticmethod(fake_open))
    argv = ["reinvert", "RUN", "--inverter", "anderson", "--inverter_kwargs.tol", "1e-5", "--max_recon_error", "None"]
    assert run_recipe("session.py", argv, monkeypatch) == 0
    assert opened == {"run_dir": "RUN", "algo": {"inverter": "anderson", "inverter_kwargs": {"tol": 1e-5}, "max_recon_error": None}, "closed": True}
    assert "3 corrections: 2 kept, 1 dropped" in capsys.readouterr().out


@pytest.mark.slow
def test_a_recipe_process_exits_2_with_one_line():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, str(RECIPES / "flowdagger_metaworld.py"), "--algo.lr", "abc"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == ["error: Error parsing --algo.lr: expected float, got 'abc'"]


def test_public_api_resolves_and_import_stays_light():
    assert all(getattr(fdtorchrl, name) is not None for name in fdtorchrl.__all__)
    for package in ("algorithms", "data", "envs", "inversion", "modules", "objectives", "operators", "policies"):
        module = importlib.import_module(f"fdtorchrl.{package}")
        assert all(hasattr(module, name) for name in module.__all__), package
    proc = subprocess.run([sys.executable, "-c", "import sys, fdtorchrl; print(sorted(m for m in ('torch', 'torchrl', 'robosuite') if m in sys.modules))"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.stdout.strip() == "[]", proc.stderr


def test_an_operator_model_takes_a_per_dim_list_from_the_command_line():
    from fdtorchrl.experiment import ExperimentConfig

    cfg = apply_overrides(ExperimentConfig(), ["--operator_model", "bias", "[0.1,0,0,-0.2]", "noise", "0.2"])
    assert cfg.operator_model == {"bias": [0.1, 0, 0, -0.2], "noise": 0.2}
    with pytest.raises(CLIError, match=r"operator_model\['bias'\] = '\[0.1,x\]': expected"):
        apply_overrides(ExperimentConfig(), ["--operator_model", "bias", "[0.1,x]"])  # not a list of numbers: the string, refused by name
