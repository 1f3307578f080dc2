"""FlowDAgger on robosuite's Lift with a DDIM base, on CPU, in one command (needs the ``[robosuite]`` extra).

    python recipes/flowdagger_lift.py                          # 50 episodes, ~4 minutes on 2 cores
    python recipes/flowdagger_lift.py --algorithm dsrl         # the same base, DSRL instead
    python recipes/flowdagger_lift.py --episodes 20 --disagreement_threshold 1.5

The settings are :func:`fdtorchrl.experiment.lift_config`'s; any field can be overridden.
"""
import logging
import sys

from fdtorchrl.config import apply_overrides
from fdtorchrl.experiment import format_summary, lift_config, run
from fdtorchrl.logs import quiet_logs


def main(argv: list[str]) -> None:
    logging.basicConfig(level=logging.WARNING)
    quiet_logs()
    print(format_summary(run(apply_overrides(lift_config(), argv))))


if __name__ == "__main__":
    main(sys.argv[1:])
