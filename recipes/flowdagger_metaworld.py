"""FlowDAgger on a MetaWorld task, on CPU, in one command.

    python recipes/flowdagger_metaworld.py                       # assembly-v3, 50 episodes
    python recipes/flowdagger_metaworld.py --algorithm frozen    # any registered algorithm
    python recipes/flowdagger_metaworld.py --task hammer-v3 --episodes 20 --algo.lr 3e-4

Pretrains (or loads from cache) the base, evaluates it, adapts with the
scripted operator in the loop, evaluates, prints a summary and writes a run
directory (metrics.json, success_rate.png, checkpoints).
"""
import logging
import sys

from fdtorchrl import ExperimentConfig, format_summary, from_cli, Session
from fdtorchrl.cli import exit_on_error, exit_on_stop
from fdtorchrl.logs import quiet_logs


def main(argv: list[str]) -> None:
    config = from_cli(ExperimentConfig(), argv, description=__doc__.split("\n\n")[0])  # --help lists every setting
    logging.basicConfig(level=logging.WARNING)
    quiet_logs()
    with exit_on_error(OSError, KeyError):  # a setting Session.create refuses: one line, exit code 2
        session = Session.create(config)
    with exit_on_stop():  # a dead evaluation worker, a full buffer: one line, everything checkpointed is kept
        print(format_summary(session.run()))


if __name__ == "__main__":
    main(sys.argv[1:])
