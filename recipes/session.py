"""Work with a stored adaptation session (a run directory of the main job).

    python recipes/session.py resume RUN_DIR                 # continue a killed session (--progress false, --logger "")
    python recipes/session.py reinvert RUN_DIR --inverter anderson --inverter_kwargs.tol 1e-5
    python recipes/session.py export RUN_DIR OUT_DIR         # the raw corrections as a dataset
    python recipes/session.py export-lerobot RUN_DIR OUT_DIR # every step as a LeRobotDataset (Python >= 3.12, the lerobot extra)

A session started with ``--plugin MODULE`` resumes with the same ``--plugin MODULE`` (a run
directory names its plugins but never imports them itself).

A session started by ``recipes/console.py`` resumes with its console served again
(``--console.NAME VALUE`` sets the console's settings, e.g. ``--console.port 8766``).

``reinvert`` recomputes every stored intervention target from the raw
corrections with the given FlowDAgger settings (inverter, its options, the
filters) and checkpoints; a later ``resume`` trains on the new targets.
``python recipes/session.py reinvert --help`` lists those settings.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # the console renders offscreen, display or not (before mujoco is imported)

import logging
import sys
from dataclasses import dataclass
from typing import Annotated, Union

import tyro

from fdtorchrl import Session, format_summary
from fdtorchrl.algorithms import FlowDAggerConfig  # reinvert's settings: FlowDAgger stores inverted targets
from fdtorchrl.cli import Resume, RunDir, exit_on_error, exit_on_stop, finished_note, given_settings, parse, pop_dict_items, pop_plugins
from fdtorchrl.console.config import is_console_session, parse_console_args, split_console_args
from fdtorchrl.data import export_corrections
from fdtorchrl.logs import quiet_logs
from fdtorchrl.registry import load_plugins


@dataclass
class Reinvert:
    """Recompute every stored intervention target with new FlowDAgger settings, then checkpoint.

    Only the settings given are changed; the others stay as the session stored them.
    """

    run_dir: RunDir
    settings: Annotated[FlowDAggerConfig, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name="")]


@dataclass
class Export:
    """Write the session's raw corrections to OUT_DIR (a new directory) as a tensordict dataset."""

    run_dir: RunDir
    out_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="OUT_DIR", help="a new directory")]


@dataclass
class ExportLeRobot:
    """Write the session's every step to OUT_DIR (a new or empty directory) as a LeRobotDataset (v3.0, images, no hub)."""

    run_dir: RunDir
    out_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="OUT_DIR", help="a new or empty directory")]
    fps: int | None = None
    """the env's steps per second (default: the task's)"""
    task: str | None = None
    """the frames' task string (default: the session's task name)"""


Command = Union[
    Annotated[Resume, tyro.conf.subcommand("resume")],
    Annotated[Reinvert, tyro.conf.subcommand("reinvert")],
    Annotated[Export, tyro.conf.subcommand("export")],
    Annotated[ExportLeRobot, tyro.conf.subcommand("export-lerobot")],
]


def main(argv: list[str]) -> None:
    argv, console_args = split_console_args(argv)
    with exit_on_error(ImportError):
        argv, plugins = pop_plugins(argv)
        load_plugins(plugins)  # before the run directory's names are looked up
        rest, items = pop_dict_items(argv, "", ["inverter_kwargs"])
        command = parse(Command, rest, description=__doc__.split("\n\n")[0])
        console = parse_console_args(console_args, prog="recipes/session.py resume RUN_DIR --console.NAME VALUE")
    logging.basicConfig(level=logging.WARNING)
    quiet_logs()
    if isinstance(command, Export):
        with exit_on_error(OSError):  # no session there, or OUT_DIR exists
            print(f"wrote {export_corrections(command.run_dir, command.out_dir)}")
        return
    if isinstance(command, ExportLeRobot):
        from fdtorchrl.data.lerobot import export_lerobot

        with exit_on_error(OSError, ImportError):  # no session there, OUT_DIR not empty, no lerobot
            print(f"wrote {export_lerobot(command.run_dir, command.out_dir, fps=command.fps, task=command.task)}")
        return
    if isinstance(command, Resume) and is_console_session(command.run_dir):  # a person at the browser console: serve it again
        from fdtorchrl.console import app

        with exit_on_error(OSError, KeyError):
            console_, session = app.open_session(command.run_dir, console, announce=lambda url: print(f"console: open {url}", flush=True), **command.options())
        if note := finished_note(session):
            print(note)
        with exit_on_stop():  # a dead evaluation worker, a full buffer: one line, everything checkpointed is kept
            print(format_summary(app.run(console_, session)))
        return
    algo = given_settings(command.settings, rest, "", items) if isinstance(command, Reinvert) else None
    with exit_on_error(OSError, KeyError):  # no session there, one of another format, or an unknown algorithm in its config.json
        session = Session.open(command.run_dir, algo=algo, **(command.options() if isinstance(command, Resume) else {}))
    if isinstance(command, Resume):
        if note := finished_note(session):
            print(note)
        with exit_on_stop():  # a dead evaluation worker, a full buffer: one line, everything checkpointed is kept
            print(format_summary(session.run()))
    else:
        out = session.reinvert()
        session.close()
        print(f"re-inverted {out['kept'] + out['dropped']} corrections: {out['kept']} kept, {out['dropped']} dropped")


if __name__ == "__main__":
    main(sys.argv[1:])
