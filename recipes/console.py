"""The main job with a person at a browser console: watch the policy, take over, hand back.

    python recipes/console.py                                   # assembly-v3, the page on 127.0.0.1:8765
    python recipes/console.py --task hammer-v3 --episodes 20 --console.control_hz 10 --console.render_size 256
    python recipes/console.py resume RUN_DIR [--console.port 8765]   # continue a console session (--progress, --logger, --restart)

Takes every setting of recipes/flowdagger_metaworld.py (``--help`` lists them) and the console's
as ``--console.NAME VALUE`` (``--console.help`` lists them). Prints the page's URL with the
session's token; the first episode starts once a page has connected. Reach the page from
another machine over an SSH tunnel: ``ssh -L 8765:127.0.0.1:8765 HOST``, then open the URL.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # the console renders offscreen, display or not (before mujoco is imported)

import logging
import sys

from fdtorchrl import ExperimentConfig, format_summary, from_cli
from fdtorchrl.cli import Resume, exit_on_error, exit_on_stop, finished_note, parse
from fdtorchrl.console.config import parse_console_args, split_console_args
from fdtorchrl.logs import quiet_logs


def announce(url: str) -> None:
    print(f"console: open {url}", flush=True)


def main(argv: list[str]) -> None:
    rest, console_args = split_console_args(argv)
    with exit_on_error():
        console_cfg = parse_console_args(console_args, prog="recipes/console.py --console.NAME VALUE")
    logging.basicConfig(level=logging.WARNING)
    quiet_logs()
    from fdtorchrl.console import app

    if rest[:1] == ["resume"]:
        with exit_on_error():
            if len(rest) == 1:
                raise ValueError("usage: recipes/console.py resume RUN_DIR [--progress BOOL] [--logger NAME] [--console.NAME VALUE], got no RUN_DIR")
            command = parse(Resume, rest[1:], prog="recipes/console.py resume")
        with exit_on_error(OSError, KeyError):
            console, session = app.open_session(command.run_dir, console_cfg, announce=announce, **command.options())
        if note := finished_note(session):
            print(note)
    else:
        config = from_cli(ExperimentConfig(operator="console"), rest, description=__doc__.split("\n\n")[0])
        with exit_on_error(OSError, KeyError):  # a setting Session.create refuses, or a port in use: one line, exit code 2
            console, session = app.create_session(config, console_cfg, announce=announce)
    with exit_on_stop():  # a dead evaluation worker, a full buffer: one line, everything checkpointed is kept
        print(format_summary(app.run(console, session)))


if __name__ == "__main__":
    main(sys.argv[1:])
