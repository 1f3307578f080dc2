"""FlowDAgger on robosuite's Lift with a DDIM base, on CPU, in one command (needs the ``[robosuite]`` extra).

    python recipes/flowdagger_lift.py                          # 50 episodes, ~4 minutes on 2 cores
    python recipes/flowdagger_lift.py --algorithm dsrl         # the same base, DSRL instead
    python recipes/flowdagger_lift.py --episodes 20 --disagreement_threshold 1.5

The settings are :func:`fdtorchrl.experiment.lift_config`'s; any field can be overridden.
"""
import logging
import sys

from fdtorchrl import format_summary, from_cli, lift_config, Session
from fdtorchrl.cli import exit_on_error, exit_on_stop
from fdtorchrl.logs import quiet_logs


def main(argv: list[str]) -> None:
    config = from_cli(lift_config(), argv, description=__doc__.split("\n\n")[0])  # --help lists every setting
    logging.basicConfig(level=logging.WARNING)
    quiet_logs()
    with exit_on_error(OSError, KeyError):  # a setting Session.create refuses: one line, exit code 2
        session = Session.create(config)
    with exit_on_stop():  # a dead evaluation worker, a full buffer: one line, everything checkpointed is kept
        print(format_summary(session.run()))


if __name__ == "__main__":
    main(sys.argv[1:])
