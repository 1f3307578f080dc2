"""A user's first hour on the command line: typed configs on both sides, errors that say what to do."""
import dataclasses
import json
import sys
from pathlib import Path

import pytest

from fdtorchrl.cli import CLIError, apply_overrides
from fdtorchrl.experiment import ExperimentConfig, task_env
from fdtorchrl.io import RunDirError, RunLock
from fdtorchrl.pretrain import PretrainConfig
from fdtorchrl.session import CHECKPOINT, Session, config_from_dict
from tiny import run_recipe, tiny_config



def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A tiny session that ran all its episodes (one), evaluated in this process."""
    tmp = tmp_path_factory.mktemp("finished")
    cfg = tiny_config(tmp, episodes=1, eval_every=1, eval_in_background=False)
    Session.create(cfg).run()
    return Path(cfg.run_dir)


# --- configs typed on both sides ---------------------------------------------------------
def test_base_takes_a_dict_of_its_settings_as_algo_does():
    cfg = ExperimentConfig(base={"num_demos": 3, "family": "ddim"}, algo={"lr": 3e-4})
    assert cfg.base == PretrainConfig(num_demos=3, family="ddim") and cfg.algo == {"lr": 3e-4}
    with pytest.raises(ValueError, match=r"^ExperimentConfig.base has no setting 'num_demo'; did you mean 'num_demos'\?") as err:
        ExperimentConfig(base={"num_demo": 3})
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="ExperimentConfig.base must be a PretrainConfig or a dict of its settings, got 3"):
        ExperimentConfig(base=3)


def test_base_task_follows_task_whatever_it_was_given_as():
    import dataclasses

    assert ExperimentConfig(task="drawer-close-v3").base.task == "drawer-close-v3"
    for base in PretrainConfig(task="hammer-v3"), {"task": "hammer-v3"}:
        assert ExperimentConfig(base=base).base.task == "assembly-v3"  # task wins
    generalist = ExperimentConfig(task="hammer-v3", base=PretrainConfig(tasks="mt17", task="soccer-v3"))
    assert generalist.base.task == "hammer-v3"
    cfg = ExperimentConfig(task="hammer-v3")
    assert dataclasses.replace(cfg, task="reach-v3").base.task == "reach-v3"
    assert task_env(cfg, "drawer-close-v3").task == "drawer-close-v3"
    assert apply_overrides(cfg, ["--task", "drawer-close-v3"]).base.task == "drawer-close-v3"
    assert apply_overrides(cfg, ["--base.task", "reach-v3"]).base.task == "hammer-v3"


def test_a_config_json_of_before_the_rule_still_loads(tmp_path):
    from fdtorchrl.experiment import load_config_json

    old = dataclasses.asdict(ExperimentConfig(task="hammer-v3"))
    for stored in ("assembly-v3", "drawer-open-v3"):  # what base.task said when task silently won
        (tmp_path / "config.json").write_text(json.dumps({**old, "base": {**old["base"], "task": stored}}))
        cfg = config_from_dict(load_config_json(tmp_path / "config.json"))
        assert cfg.task == cfg.base.task == "hammer-v3" and cfg.base_config().task == "hammer-v3"


# --- the command line's rough edges --------------------------------------------------------
def test_an_unknown_task_names_the_closest_and_a_count_not_every_task(monkeypatch, capsys, tmp_path):
    from fdtorchrl.envs.metaworld import MetaWorldTask
    from fdtorchrl.operators.scripted import scripted_expert

    for make in scripted_expert, MetaWorldTask:
        with pytest.raises(ValueError, match=r"did you mean 'drawer-close-v3'.*\(\d\d known; .*metaworld_task_names\(\) lists them\)") as err:
            make("drawer-clos-v3")
        assert len(str(err.value)) < 250 and "window-open-v3" not in str(err.value)
    assert run_recipe("flowdagger_metaworld.py", ["--task", "drawer-clos-v3", "--run_dir", str(tmp_path / "run")], monkeypatch) == 2
    line = one_error_line(capsys)
    assert "'drawer-clos-v3'" in line and "did you mean 'drawer-close-v3'" in line and len(line) < 320  # not the 1 kB of every name
    assert not (tmp_path / "run").exists()


def test_an_algo_setting_of_another_algorithm_names_its_algorithm():
    with pytest.raises(CLIError, match=r"^--algo.inverter is a setting of flowdagger, not of sft: pick --algorithm flowdagger"):
        apply_overrides(ExperimentConfig(), ["--algorithm", "sft", "--algo.inverter", "anderson"])
    with pytest.raises(CLIError, match=r"--algo.inverter_kwargs is a setting of flowdagger, not of dsrl"):
        apply_overrides(ExperimentConfig(), ["--algorithm", "dsrl", "--algo.inverter_kwargs.tol", "1e-5"])
    with pytest.raises(CLIError, match="Unrecognized options: --algo.no_such_setting"):  # no algorithm's: tyro's own error
        apply_overrides(ExperimentConfig(), ["--algorithm", "sft", "--algo.no_such_setting", "1"])
    assert apply_overrides(ExperimentConfig(), ["--algo.inverter", "anderson"]).algo == {"inverter": "anderson"}


@pytest.mark.slow
def test_resume_takes_progress_and_logger(monkeypatch, capsys, tmp_path, finished_run):
    opened = {}

    def fake_open(run_dir, **kwargs):
        opened.update(kwargs, run_dir=run_dir)
        raise FileNotFoundError("stop here")

    with monkeypatch.context() as m:
        m.setattr(Session, "open", staticmethod(fake_open))
        assert run_recipe("session.py", ["resume", "RUN", "--progress", "false", "--logger", ""], monkeypatch) == 2
    assert one_error_line(capsys) == "error: stop here"
    assert opened["run_dir"] == "RUN" and opened["progress"] is False and opened["logger"] == ""
    assert run_recipe("session.py", ["resume", str(finished_run), "--logger", "nope"], monkeypatch) == 2
    assert "logger must be one of" in one_error_line(capsys)
    # console.py resume takes them too (here: a directory without a session, refused as such)
    assert run_recipe("console.py", ["resume", str(tmp_path / "none"), "--progress", "false", "--console.port", "0"], monkeypatch) == 2
    assert "holds no session" in one_error_line(capsys)
    # and Session.open applies them without storing them
    stored = (finished_run / "config.json").read_text()
    session = Session.open(finished_run, progress=False, logger="")
    session.close()
    assert (session.cfg.progress, session.cfg.logger) == (False, "") and json.loads(stored)["logger"] == "csv"
    assert (finished_run / "config.json").read_text() == stored


def test_resuming_a_finished_run_says_so_and_exits_0_with_its_summary(monkeypatch, capsys, finished_run):
    metrics = json.loads((finished_run / "metrics.json").read_text())
    assert run_recipe("session.py", ["resume", str(finished_run), "--progress", "false"], monkeypatch) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{finished_run}: the session finished all 1 episodes; nothing to resume (its summary follows)"
    assert any(line.startswith("adapted SR") and f"{metrics['adapted_sr']:.2f}" in line for line in out[1:])


def test_console_help_lists_the_flags_as_spelt(monkeypatch, capsys):
    assert run_recipe("console.py", ["--console.help"], monkeypatch) == 0
    text = capsys.readouterr().out
    assert "--console.host STR" in text and "--console.port INT" in text and "--host" not in text.replace("--console.host", "")
    assert run_recipe("console.py", ["--console.prot", "1"], monkeypatch) == 2
    assert "--console.prot" in (line := one_error_line(capsys)) and "did you mean --console.port" in line


@pytest.mark.slow
def test_a_start_killed_before_its_first_episode_leaves_a_directory_a_new_start_reuses(tmp_path):
    cfg = tiny_config(tmp_path, episodes=1, eval_every=1, eval_in_background=False, logger="")
    run_dir = Path(cfg.run_dir)
    first = Session.create(cfg)  # checkpointed at episode 0, then (say) waiting for the console's page
    with pytest.raises(RunDirError, match="in use by process"):  # a live start is never taken over
        Session.create(cfg)
    first.close()
    (run_dir / RunLock.FILE).write_text("999999999\n")  # what kill -9 leaves: the dead process's pid, no lock held
    assert (run_dir / CHECKPOINT).exists()
    metrics = Session.create(dataclasses.replace(cfg, seed=1)).run()  # the same --run_dir, other settings: it starts over there
    assert metrics["seed"] == 1 and json.loads((run_dir / "config.json").read_text())["seed"] == 1
    assert [json.loads(line)["episode"] for line in (run_dir / "episodes.jsonl").read_text().splitlines()] == [1]
    with pytest.raises(FileExistsError, match="already holds a session"):  # a session that ran episodes is never overwritten
        Session.create(cfg)
